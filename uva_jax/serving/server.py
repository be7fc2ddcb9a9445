"""Batching websocket policy server speaking openpi's wire protocol.

Protocol (the same as openpi's ``WebsocketPolicyServer``, so openpi clients work unchanged):

1. the client opens ``ws://host:port`` (no compression; an ``Authorization: Api-Key KEY`` header when the server
   has an ``api_key``); the server first sends the msgpack-packed metadata dict;
2. each client message is a msgpack-packed observation dict (numpy arrays encoded by
   :mod:`uva_jax.serving.msgpack_numpy`); the server replies with the packed action dict, to which it adds
   ``server_timing`` = ``{"infer_ms", "queue_ms", "batch_size", "total_ms", "prev_total_ms"}``;
3. ``GET /healthz`` answers 200 ``OK``.

Differences from openpi:

* requests of concurrent clients are **batched**: a batching task collects up to ``max_batch`` requests with the same
  shape signature (waiting at most ``max_wait_ms`` after the oldest one, and not at all once every open connection
  has a request queued) and runs one ``policy.infer_batch`` call in a
  worker thread, so the event loop never blocks on inference; each reply goes back to its own client;
* an invalid request (text frame, malformed msgpack, not a map, missing key, wrong shape/dtype, NaN/inf, object
  dtype, ...) or a failed inference gets an **error reply** -- a text frame ``"ErrorType: message"``, which
  openpi's stock client raises on (``text_errors=False``: a packed ``{"error": message, "error_type": kind}`` map
  instead) -- and the connection stays open (openpi's server sends a traceback text frame and closes). A frame over
  ``max_frame_bytes`` is refused by websockets itself, which closes that connection with code 1009 and a reason
  naming the sizes; other clients are unaffected;
* a policy may publish ``input_spec`` (name -> (shape without batch, dtype)); requests are then checked against it
  (accepted dtypes: :mod:`uva_jax.serving.validation`) and extra keys are dropped.

Hostile input (issue 26): a frame is decoded in a worker thread under :class:`~uva_jax.serving.limits.FrameLimits`
derived from the spec (map / list / string sizes, total elements, nesting depth), so no frame can stall other
clients; a client that stops reading its replies is disconnected (:mod:`uva_jax.serving.flow`); error messages are
capped at ``MAX_ERROR_CHARS``; duplicate ``Authorization`` headers are refused with 401.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import hmac
import http
import logging
import math
import threading
import time
import traceback
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import websockets
import websockets.asyncio.server as ws_server

from uva_jax.serving import msgpack_numpy
from uva_jax.serving.flow import ConnectionGuard, SlowClient
from uva_jax.serving.limits import FrameLimits, clip, limits_for_spec
from uva_jax.serving.validation import (
    Dim,
    InvalidRequest,
    Spec,
    decode_request,
    normalize_spec,
    validate_observation,
)

__all__ = [
    "BatchPolicy",
    "DEFAULT_MAX_FRAME_BYTES",
    "DEFAULT_MAX_UNSENT_BYTES",
    "DEFAULT_SEND_TIMEOUT_S",
    "FrameLimits",
    "InvalidRequest",
    "PolicyServer",
    "decode_request",
    "power_of_two_sizes",
    "spec_from_metadata",
    "validate_observation",
]

logger = logging.getLogger(__name__)

DEFAULT_MAX_FRAME_BYTES = 64 * 2**20
DEFAULT_MAX_UNSENT_BYTES = 4 * 2**20  # per connection, beyond the reply being sent
DEFAULT_SEND_TIMEOUT_S = 10.0  # a reply the client does not take within this closes the connection
MAX_QUEUED_FRAMES = 2  # received frames websockets buffers per connection before it stops reading the socket
MAX_ERROR_CHARS = 1000  # longest error message sent or logged


def check_api_key(api_key: str | None) -> str | None:
    """``api_key`` itself, or ValueError for a key that could not be matched reliably: empty, or with leading /
    trailing whitespace or control characters (HTTP drops whitespace around header values, see the README)."""
    if api_key is None:
        return None
    if not api_key or api_key != api_key.strip() or not api_key.isprintable():
        raise ValueError("api_key must be a non-empty string without leading/trailing whitespace or control characters")
    return api_key


class BatchPolicy(Protocol):
    def infer_batch(self, obs: dict[str, np.ndarray], seed: int | None = None) -> dict[str, Any]: ...


@dataclasses.dataclass
class _Request:
    obs: dict[str, np.ndarray]
    signature: tuple
    future: asyncio.Future
    t_recv: float
    prev_total_ms: float | None


def _error_reply(message: str, error_type: str, text: bool = False) -> bytes | str:
    message = clip(message, MAX_ERROR_CHARS)
    if text:  # openpi's error frame type: its stock client raises on a text frame
        return f"{error_type}: {message}"
    return msgpack_numpy.packb({"error": message, "error_type": error_type})


def _signature(obs: Mapping[str, np.ndarray]) -> tuple:
    return tuple(sorted((k, v.shape, v.dtype.str) for k, v in obs.items()))


def _split_outputs(out: Any, n: int, real: int, path: str = "output") -> list[Any]:
    """Slice the leading batch dim (size ``n``) of every array in ``out``; return the first ``real`` slices."""
    if isinstance(out, Mapping):
        parts = {k: _split_outputs(v, n, real, f"{path}[{k!r}]") for k, v in out.items()}
        return [{k: parts[k][i] for k in parts} for i in range(real)]
    if hasattr(out, "shape") and hasattr(out, "__array__"):
        arr = np.asarray(out)
        if arr.ndim == 0:
            return [arr] * real
        if arr.shape[0] != n:
            raise ValueError(f"policy {path} has leading dim {arr.shape[0]}, expected the batch size {n}")
        return [arr[i] for i in range(real)]
    return [out] * real


class PolicyServer:
    """Serve ``policy.infer_batch`` over websockets with cross-client batching.

    Args:
        policy: object with ``infer_batch(obs, seed=None) -> dict`` (arrays with a leading batch dim), optionally
            ``metadata`` (dict sent to clients on connect) and ``input_spec`` (name -> (shape, dtype)).
        host, port: where to listen; ``port=0`` picks a free port (see :attr:`port` once started).
        metadata: dict sent first on every connection; defaults to ``policy.metadata`` (or ``{}``).
        max_batch: most requests per ``infer_batch`` call.
        max_wait_ms: how long a request may wait for others to join its batch.
        max_frame_bytes: largest accepted websocket message (websockets' ``max_size``).
        batch_sizes: optional allowed batch sizes (e.g. ``(1, 2, 4, 8, 16)``): a batch is padded (repeating its last
            request) up to the next allowed size and the padding is dropped from the outputs. This bounds the number of
            distinct shapes a jitted policy compiles for.
        api_key: when set, connections must send ``Authorization: Api-Key <api_key>`` (as openpi's client does).
        seed: when an int, batch ``k`` is run with ``seed=seed + k`` (reproducible); ``None`` lets the policy choose.
        input_spec: overrides ``policy.input_spec``: name -> (shape without batch, dtype) or an object with
            ``.shape``/``.dtype``; ``None`` entries in a shape match any size. Without a spec, any dict of arrays
            (numbers, strings) is accepted and batched by shape signature; the policy's own checks then apply.
        text_errors: send error replies as a text frame ``"ErrorType: message"`` (default; openpi's stock client
            raises on a text frame) or, when False, as a msgpack ``{"error", "error_type"}`` map (openpi's client
            would hand that back as if it were an action dict). The connection stays open either way.
        frame_limits: structure limits of a request frame; default derived from the input spec
            (:func:`~uva_jax.serving.limits.limits_for_spec`).
        max_unsent_bytes: a connection with more reply bytes buffered (beyond the reply being sent) is closed.
        send_timeout_s: a connection whose client does not take a reply within this is closed (None: never).
    """

    def __init__(
        self,
        policy: BatchPolicy,
        *,
        host: str = "0.0.0.0",
        port: int = 8000,
        metadata: Mapping[str, Any] | None = None,
        max_batch: int = 16,
        max_wait_ms: float = 5.0,
        max_frame_bytes: int | None = DEFAULT_MAX_FRAME_BYTES,
        batch_sizes: Sequence[int] | None = None,
        api_key: str | None = None,
        seed: int | None = None,
        input_spec: Mapping[str, Any] | None = None,
        text_errors: bool = True,
        frame_limits: FrameLimits | None = None,
        max_unsent_bytes: int = DEFAULT_MAX_UNSENT_BYTES,
        send_timeout_s: float | None = DEFAULT_SEND_TIMEOUT_S,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if max_wait_ms < 0:
            raise ValueError(f"max_wait_ms must be >= 0, got {max_wait_ms}")
        self._policy = policy
        self._host = host
        self._requested_port = port
        self._max_batch = int(max_batch)
        self._max_wait_s = float(max_wait_ms) / 1000.0
        self._max_frame_bytes = max_frame_bytes
        self._api_key = check_api_key(api_key)
        self._seed = seed
        self._text_errors = bool(text_errors)
        if batch_sizes is not None:
            sizes = sorted({int(s) for s in batch_sizes})
            if not sizes or sizes[0] < 1:
                raise ValueError(f"batch_sizes must be positive, got {batch_sizes}")
            if sizes[-1] < self._max_batch:
                sizes.append(self._max_batch)
            self._batch_sizes: list[int] | None = sizes
        else:
            self._batch_sizes = None
        if metadata is None:
            metadata = getattr(policy, "metadata", None) or {}
        self._metadata = dict(metadata)
        self._metadata_bytes = msgpack_numpy.packb(self._metadata)  # fail early when not serializable
        self._spec = normalize_spec(input_spec if input_spec is not None else getattr(policy, "input_spec", None))
        self._limits = frame_limits or limits_for_spec(self._spec, max_frame_bytes)
        self._guard = ConnectionGuard(max_unsent_bytes, send_timeout_s)

        self._pending: dict[tuple, collections.deque[_Request]] = {}
        self._stats_lock = threading.Lock()
        self._stats = {"connections": 0, "requests": 0, "replies": 0, "errors": 0, "batches": 0}
        self._batch_hist: collections.Counter[int] = collections.Counter()
        self._n_batches_run = 0
        self._n_open = 0
        self._closing = False
        self._port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._decoder: concurrent.futures.ThreadPoolExecutor | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._startup_error: BaseException | None = None

    # ------------------------------------------------------------------ properties
    @property
    def metadata(self) -> dict:
        return dict(self._metadata)

    @property
    def input_spec(self) -> Spec | None:
        """The normalized spec requests are checked against (name -> (shape, dtype)), or None."""
        return None if self._spec is None else dict(self._spec)

    @property
    def port(self) -> int:
        """The bound port (differs from the requested one when that was 0); only valid once started."""
        if self._port is None:
            raise RuntimeError("server is not running")
        return self._port

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self._host in ("0.0.0.0", "", None) else self._host
        return f"ws://{host}:{self.port}"

    @property
    def frame_limits(self) -> FrameLimits:
        return self._limits

    def stats(self) -> dict:
        """Counters: connections, requests, replies, errors, batches, ``batch_sizes`` (size -> count), and the
        flow-control ones: ``unsent_bytes`` (now, all connections), ``peak_unsent_bytes`` (one connection, ever),
        ``closed_slow`` (connections closed for not reading)."""
        with self._stats_lock:
            out = {**self._stats, "batch_sizes": dict(self._batch_hist)}
        out["unsent_bytes"] = self._guard.total_unsent()
        out["peak_unsent_bytes"] = self._guard.peak_unsent_bytes
        out["closed_slow"] = self._guard.closed_slow
        return out

    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[key] += n

    # ------------------------------------------------------------------ lifecycle
    def serve_forever(self) -> None:
        """Run until :meth:`stop` (from another thread) or Ctrl-C."""
        asyncio.run(self.run())

    def _thread_main(self) -> None:
        try:
            self.serve_forever()
        except BaseException:
            if self._startup_error is None:  # a startup error is re-raised by start() instead
                logger.exception("policy server crashed")

    def start(self, timeout: float = 30.0) -> PolicyServer:
        """Serve from a background thread; return once listening (raises if startup failed)."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._ready.clear()
        self._startup_error = None
        self._thread = threading.Thread(target=self._thread_main, name="uva-policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"policy server did not start within {timeout} s")
        if self._startup_error is not None:
            self._thread.join(timeout)
            self._thread = None
            raise self._startup_error
        return self

    def stop(self, timeout: float = 30.0) -> None:
        """Request shutdown (thread-safe) and, when started with :meth:`start`, wait for it."""
        loop, event = self._loop, self._stop_event
        if loop is not None and event is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(event.set)
            except RuntimeError:  # loop already closed
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"policy server did not stop within {timeout} s")
            self._thread = None

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    async def run(self) -> None:
        """Serve on the running event loop until :meth:`stop` is called (or the task is cancelled)."""
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        self._wake = asyncio.Event()
        self._closing = False
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="uva-infer")
        self._decoder = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="uva-decode")
        batch_task = watch_task = None
        try:
            try:
                server = await ws_server.serve(
                    self._handler,
                    self._host,
                    self._requested_port,
                    compression=None,
                    max_size=self._max_frame_bytes,
                    max_queue=MAX_QUEUED_FRAMES,
                    create_connection=self._guard.connection_class(),
                    process_request=self._process_request,
                )
            except BaseException as e:
                self._startup_error = e
                raise
            async with server:
                self._port = server.sockets[0].getsockname()[1]
                batch_task = asyncio.create_task(self._batch_loop(), name="uva-batcher")
                watch_task = asyncio.create_task(self._guard.watch(), name="uva-send-watchdog")
                logger.info(
                    "policy server listening on %s:%d (max_batch=%d, max_wait_ms=%.1f)",
                    self._host,
                    self._port,
                    self._max_batch,
                    self._max_wait_s * 1e3,
                )
                self._ready.set()
                await self._stop_event.wait()
                logger.info("policy server shutting down")
                self._closing = True
                self._wake.set()
                await batch_task  # finishes the batch in flight, then fails the queued requests
                server.close(close_connections=True)
                await server.wait_closed()
        finally:
            self._closing = True
            if batch_task is not None and not batch_task.done():
                batch_task.cancel()
            if watch_task is not None:
                watch_task.cancel()
            self._fail_pending("server is shutting down", "ServerShuttingDown")
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._decoder.shutdown(wait=True, cancel_futures=True)
            self._port = None
            self._ready.set()

    # ------------------------------------------------------------------ websocket side
    def _process_request(self, connection: ws_server.ServerConnection, request: ws_server.Request):
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._api_key is None:
            return None
        values = request.headers.get_all("Authorization")
        if len(values) != 1:  # none, or several (which one would count?)
            why = "missing" if not values else f"{len(values)} Authorization headers"
            logger.info("refused connection from %s: %s", connection.remote_address, why)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong Api-Key\n")
        if not hmac.compare_digest(values[0].encode("utf-8", "replace"), f"Api-Key {self._api_key}".encode()):
            logger.info("refused connection from %s: wrong Api-Key", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong Api-Key\n")
        return None

    async def _handler(self, websocket: ws_server.ServerConnection) -> None:
        self._count("connections")
        self._n_open += 1
        peer = websocket.remote_address
        logger.info("connection from %s opened", peer)
        prev_total_ms: float | None = None
        self._guard.add(websocket)
        try:
            await self._guard.send(websocket, self._metadata_bytes)
            while True:
                message = await websocket.recv()
                t_recv = time.perf_counter()
                self._count("requests")
                try:
                    if self._closing:
                        raise InvalidRequest("server is shutting down", "ServerShuttingDown")
                    # in a worker thread: even a bounded decode must not hold up the other connections
                    obs = await self._loop.run_in_executor(
                        self._decoder, decode_request, message, self._spec, self._limits
                    )
                except InvalidRequest as e:
                    self._count("errors")
                    logger.info("refused request from %s: %s: %s", peer, e.error_type, clip(e, MAX_ERROR_CHARS))
                    await self._guard.send(websocket, _error_reply(str(e), e.error_type, self._text_errors))
                    continue
                req = _Request(obs, _signature(obs), self._loop.create_future(), t_recv, prev_total_ms)
                self._pending.setdefault(req.signature, collections.deque()).append(req)
                self._wake.set()
                reply = await req.future
                await self._guard.send(websocket, reply)
                prev_total_ms = (time.perf_counter() - t_recv) * 1e3
        except websockets.ConnectionClosed as e:
            logger.info("connection from %s closed (%s)", peer, e)
        except SlowClient:
            pass  # logged by the guard
        except Exception:  # never let one connection's failure escape into websockets' logs as a crash
            logger.exception("connection from %s failed", peer)
        finally:
            self._guard.discard(websocket)
            self._n_open -= 1

    # ------------------------------------------------------------------ batching side
    def _fail_pending(self, message: str, error_type: str) -> None:
        reply = _error_reply(message, error_type, self._text_errors)
        for dq in self._pending.values():
            for req in dq:
                if not req.future.done():
                    req.future.set_result(reply)
                    self._count("errors")
        self._pending.clear()

    async def _batch_loop(self) -> None:
        wake = self._wake
        while not self._closing:
            if not self._pending:
                wake.clear()
                await wake.wait()
                continue
            # serve the signature whose oldest request has waited longest
            sig, dq = min(self._pending.items(), key=lambda kv: kv[1][0].t_recv)
            deadline = dq[0].t_recv + self._max_wait_s
            while len(dq) < self._max_batch and not self._closing:
                # every open connection already has a request queued: waiting cannot grow the batch
                if sum(len(d) for d in self._pending.values()) >= self._n_open:
                    break
                timeout = deadline - time.perf_counter()
                if timeout <= 0:
                    break
                wake.clear()
                try:
                    await asyncio.wait_for(wake.wait(), timeout)
                except TimeoutError:
                    break
            if self._closing:
                break
            group = [dq.popleft() for _ in range(min(len(dq), self._max_batch))]
            if not dq:
                del self._pending[sig]
            group = [r for r in group if not r.future.done()]
            if group:
                await self._run_group(group)
        self._fail_pending("server is shutting down", "ServerShuttingDown")

    async def _run_group(self, group: list[_Request]) -> None:
        seed = None if self._seed is None else self._seed + self._n_batches_run
        self._n_batches_run += 1
        t_start = time.perf_counter()
        try:
            replies = await self._loop.run_in_executor(self._executor, self._infer_group, group, seed, t_start)
        except Exception as e:
            if isinstance(e, ValueError):
                logger.warning("infer_batch refused a batch of %d: %s", len(group), clip(e, MAX_ERROR_CHARS))
            else:
                logger.error("infer_batch failed for a batch of %d:\n%s", len(group), traceback.format_exc())
            # policies raise ValueError for observations they refuse (e.g. a history length they do not take)
            kind = "InvalidObservation" if isinstance(e, ValueError) else "InferenceError"
            msg = f"policy inference failed: {type(e).__name__}: {clip(e, MAX_ERROR_CHARS)}"
            replies = [_error_reply(msg, kind, self._text_errors)] * len(group)
            self._count("errors", len(group))
        for req, reply in zip(group, replies, strict=True):
            if not req.future.done():
                req.future.set_result(reply)

    def _padded_size(self, n: int) -> int:
        if self._batch_sizes is None:
            return n
        return next(s for s in self._batch_sizes if s >= n)

    def _infer_group(self, group: list[_Request], seed: int | None, t_start: float) -> list[bytes]:
        """Worker thread: stack, run the policy, split, pack one reply per request."""
        n = len(group)
        size = self._padded_size(n)
        rows = [r.obs for r in group] + [group[-1].obs] * (size - n)
        batch = {k: np.stack([o[k] for o in rows]) for k in group[0].obs}
        t0 = time.perf_counter()
        out = self._policy.infer_batch(batch) if seed is None else self._policy.infer_batch(batch, seed=seed)
        if not isinstance(out, Mapping):
            raise TypeError(f"infer_batch returned {type(out).__name__}, expected a dict")
        parts = _split_outputs(out, size, n)  # np.asarray here also waits for device results
        infer_ms = (time.perf_counter() - t0) * 1e3
        with self._stats_lock:
            self._stats["batches"] += 1
            self._batch_hist[n] += 1
        replies = []
        for req, action in zip(group, parts, strict=True):
            now = time.perf_counter()
            timing = {
                "infer_ms": infer_ms,
                "queue_ms": (t_start - req.t_recv) * 1e3,
                "batch_size": n,
                "total_ms": (now - req.t_recv) * 1e3,
            }
            if size != n:
                timing["padded_batch_size"] = size
            if req.prev_total_ms is not None:
                timing["prev_total_ms"] = req.prev_total_ms
            action = dict(action)
            action["server_timing"] = timing
            try:
                replies.append(msgpack_numpy.packb(action))
            except Exception as e:
                replies.append(
                    _error_reply(f"cannot encode the policy output: {e}", "InferenceError", self._text_errors)
                )
                self._count("errors")
                continue
            self._count("replies")
        return replies

    # ------------------------------------------------------------------ helpers
    def warmup(self, batch_sizes: Sequence[int] | None = None, example: Mapping[str, Any] | None = None) -> list[int]:
        """Run ``infer_batch`` once per batch size (default: the allowed ``batch_sizes``, else ``[1]``), e.g. to
        compile a jitted policy up front. The batch repeats ``example`` (one observation), by default zeros built
        from the input spec (which then must not have wildcard dims)."""
        if example is None:
            if self._spec is None:
                raise ValueError("warmup needs an example observation or an input spec")
            if any(d is None for shape, _ in self._spec.values() for d in shape):
                raise ValueError("warmup needs an example observation when the input spec has wildcard dims")
            example = {
                k: np.zeros(tuple(d[0] if isinstance(d, tuple) else d for d in shape), dtype)
                for k, (shape, dtype) in self._spec.items()
            }
        obs1 = decode_request(msgpack_numpy.packb(dict(example)), self._spec, self._limits)
        sizes = list(batch_sizes or self._batch_sizes or [1])
        for b in sizes:
            t0 = time.perf_counter()
            batch = {k: np.stack([v] * b) for k, v in obs1.items()}
            _split_outputs(self._policy.infer_batch(batch), b, b)
            logger.info("warm-up batch %d: %.1f ms", b, (time.perf_counter() - t0) * 1e3)
        return sizes


def spec_from_metadata(metadata: Mapping[str, Any]) -> Spec | None:
    """An input spec from an export's ``metadata["inputs"]`` (``{"name": {"shape": ["B", "T", ...], "dtype": ...,
    "T": [allowed sizes]}}``): a named dim takes the entry's list of allowed sizes under that name, else any size.
    ``None`` when the metadata has no usable ``inputs`` section."""
    inputs = metadata.get("inputs") if isinstance(metadata, Mapping) else None
    if not isinstance(inputs, Mapping) or not inputs:
        return None
    spec: Spec = {}
    try:
        for name, entry in inputs.items():
            shape = list(entry["shape"])
            if shape and shape[0] == "B":
                shape = shape[1:]
            dims: list[Dim] = []
            for d in shape:
                if isinstance(d, int):
                    dims.append(d)
                elif isinstance(entry.get(d), list) and entry[d]:
                    dims.append(tuple(int(x) for x in entry[d]))
                elif isinstance(entry.get(d), int):
                    dims.append(int(entry[d]))
                else:
                    dims.append(None)
            spec[str(name)] = (tuple(dims), np.dtype(entry["dtype"]))
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    return spec


def power_of_two_sizes(max_batch: int) -> list[int]:
    """``[1, 2, 4, ..., max_batch]`` (``max_batch`` included even when not a power of two)."""
    sizes = [2**i for i in range(int(math.log2(max_batch)) + 1) if 2**i <= max_batch]
    if sizes[-1] != max_batch:
        sizes.append(max_batch)
    return sizes

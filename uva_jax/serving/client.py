"""Synchronous websocket client for :class:`uva_jax.serving.server.PolicyServer` (and openpi servers).

Depends only on numpy, msgpack, websockets and the standard library (plus :mod:`uva_jax.serving.msgpack_numpy`), so a
robot or simulator process can use it without JAX installed::

    from uva_jax.serving.client import ActionChunkBroker, WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", 8000)
    print(policy.get_server_metadata())
    actions = policy.infer({"image": img_uint8, "agent_pos": pos_f32})["actions"]  # (horizon, action_dim)
    broker = ActionChunkBroker(policy, action_horizon=8)  # one action per call, re-query every 8 steps
"""

from __future__ import annotations

import inspect
import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import websockets
import websockets.sync.client

from uva_jax.serving import msgpack_numpy

__all__ = ["ActionChunkBroker", "ServerError", "WebsocketClientPolicy"]

logger = logging.getLogger(__name__)

# websockets >= 17 warns unless a directly-returned connection opts in with legacy=True (older versions lack the flag)
_CONNECT_KW = {"legacy": True} if "legacy" in inspect.signature(websockets.sync.client.connect).parameters else {}
_RETRYABLE = (OSError, TimeoutError, websockets.exceptions.InvalidHandshake)


class ServerError(RuntimeError):
    """The server refused a request or failed on it; ``error_type`` is the server's error kind."""

    def __init__(self, message: str, error_type: str = "ServerError", close_code: int | None = None) -> None:
        super().__init__(f"{error_type}: {message}")
        self.message = message
        self.error_type = error_type
        self.close_code = close_code


def _is_error_reply(reply: Any) -> bool:
    return isinstance(reply, dict) and isinstance(reply.get("error"), str) and "error_type" in reply


class WebsocketClientPolicy:
    """openpi-style ``infer(obs) -> action`` over a websocket (sync API).

    Args:
        host: host name, or a full ``ws://...`` / ``wss://...`` URI.
        port: port (appended unless ``host`` is a URI that already has one and ``port`` is None).
        api_key: sent as ``Authorization: Api-Key <key>`` (openpi's convention).
        connect_retries: retries after the first failed connection attempt, ``retry_delay_s`` apart; then
            :class:`ConnectionError`.
        open_timeout: seconds for each websocket handshake.
        timeout: seconds to wait for each reply (``None``: forever).
        reconnect: reconnect (with the same bounded retries) on the next :meth:`infer` after the server closed the
            connection.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        *,
        api_key: str | None = None,
        connect_retries: int = 10,
        retry_delay_s: float = 1.0,
        open_timeout: float = 10.0,
        timeout: float | None = None,
        reconnect: bool = True,
    ) -> None:
        if host.startswith(("ws://", "wss://")):
            self._uri = host if port is None else f"{host.rstrip('/')}:{port}"
        else:
            self._uri = f"ws://{host}" + ("" if port is None else f":{port}")
        self._api_key = api_key
        self._connect_retries = max(0, int(connect_retries))
        self._retry_delay_s = float(retry_delay_s)
        self._open_timeout = open_timeout
        self._timeout = timeout
        self._reconnect = reconnect
        self._packer = msgpack_numpy.Packer()
        self._lock = threading.Lock()
        self._ws: websockets.sync.client.ClientConnection | None = None
        self._server_metadata: dict = {}
        self._connect()

    @property
    def uri(self) -> str:
        return self._uri

    def _connect(self) -> None:
        headers = {"Authorization": f"Api-Key {self._api_key}"} if self._api_key else None
        attempts = self._connect_retries + 1
        last: BaseException | None = None
        for attempt in range(1, attempts + 1):
            try:
                ws = websockets.sync.client.connect(
                    self._uri,
                    compression=None,
                    max_size=None,
                    additional_headers=headers,
                    open_timeout=self._open_timeout,
                    **_CONNECT_KW,
                )
            except websockets.exceptions.InvalidStatus as e:
                status = e.response.status_code
                if status in (401, 403):
                    raise ConnectionError(f"policy server at {self._uri} refused the connection (HTTP {status})") from e
                last = e
            except _RETRYABLE as e:
                last = e
            else:
                try:
                    first = ws.recv(timeout=self._open_timeout)
                    meta = msgpack_numpy.unpackb(first) if isinstance(first, bytes) else None
                except Exception as e:
                    ws.close()
                    last = e
                else:
                    if not isinstance(meta, dict):
                        ws.close()
                        raise ConnectionError(f"{self._uri} did not send a metadata map first (got {first[:80]!r})")
                    self._ws, self._server_metadata = ws, meta
                    return
            if attempt < attempts:
                logger.info(
                    "policy server at %s not reachable (%s); retry %d/%d", self._uri, last, attempt, attempts - 1
                )
                time.sleep(self._retry_delay_s)
        raise ConnectionError(
            f"could not connect to the policy server at {self._uri} after {attempts} attempt(s): "
            f"{type(last).__name__}: {last}"
        ) from last

    def get_server_metadata(self) -> dict:
        return self._server_metadata

    def infer(self, obs: Mapping[str, Any]) -> dict:
        """Send one observation (no batch dim), return the server's action dict.

        Raises :class:`ServerError` when the server answers with an error (the connection stays usable) or closes
        the connection (e.g. a frame over its size limit: ``close_code`` 1009); :class:`ConnectionError` when it cannot
        reconnect; :class:`TimeoutError` after ``timeout`` seconds without a reply (the connection is then dropped and
        re-opened by the next call).
        """
        data = self._packer.pack(dict(obs))
        with self._lock:
            if self._ws is None:
                if not self._reconnect:
                    raise ConnectionError(f"not connected to {self._uri}")
                self._connect()
            try:
                self._ws.send(data)
                reply = self._ws.recv(timeout=self._timeout)
            except TimeoutError:
                # the late reply would be taken for the next request's: drop this connection
                self._ws.close()
                self._ws = None
                raise TimeoutError(f"no reply from {self._uri} within {self._timeout} s (connection dropped)") from None
            except websockets.ConnectionClosed as e:
                self._ws = None
                code = e.rcvd.code if e.rcvd is not None else None
                reason = e.rcvd.reason if e.rcvd is not None else ""
                kind = "MessageTooBig" if code == 1009 else "ConnectionClosed"
                raise ServerError(
                    f"server closed the connection (code {code}): {reason or 'no reason'}", kind, code
                ) from e
        if isinstance(reply, str):  # openpi servers send a traceback text frame on errors (text_errors: "Kind: msg")
            kind, sep, msg = reply.partition(": ")
            if sep and kind.isidentifier():
                raise ServerError(msg, kind)
            raise ServerError(reply, "ServerError")
        out = msgpack_numpy.unpackb(reply)
        if _is_error_reply(out):
            raise ServerError(out["error"], str(out["error_type"]))
        return out

    def reset(self) -> None:
        pass

    def close(self) -> None:
        with self._lock:
            if self._ws is not None:
                self._ws.close()
                self._ws = None

    def __enter__(self) -> WebsocketClientPolicy:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _slice_step(x: Any, step: int) -> Any:
    if isinstance(x, np.ndarray) and x.ndim >= 1:
        return x[step]
    if isinstance(x, Mapping):
        return {k: _slice_step(v, step) for k, v in x.items()}
    return x


def _chunk_length(x: Any) -> int | None:
    if isinstance(x, np.ndarray) and x.ndim >= 1:
        return x.shape[0]
    if isinstance(x, Mapping):
        lengths = [n for n in (_chunk_length(v) for v in x.values()) if n is not None]
        return min(lengths) if lengths else None
    return None


class ActionChunkBroker:
    """Serve a policy's action chunks one step at a time (openpi's ``ActionChunkBroker``).

    ``policy.infer`` is called on the first step and then every ``action_horizon`` steps; in between, each call returns
    the next row (leading axis) of every array in the cached result. Non-array values and 0-d arrays (for example
    ``server_timing``) are returned as they are.
    """

    def __init__(self, policy: Any, action_horizon: int) -> None:
        if action_horizon < 1:
            raise ValueError(f"action_horizon must be >= 1, got {action_horizon}")
        self._policy = policy
        self._action_horizon = int(action_horizon)
        self._cur_step = 0
        self._last: dict | None = None

    def infer(self, obs: Mapping[str, Any]) -> dict:
        if self._last is None:
            result = self._policy.infer(obs)
            length = _chunk_length(result)
            if length is not None and length < self._action_horizon:
                raise ValueError(
                    f"policy returned chunks of {length} steps, fewer than action_horizon={self._action_horizon}"
                )
            self._last, self._cur_step = result, 0
        out = _slice_step(self._last, self._cur_step)
        self._cur_step += 1
        if self._cur_step >= self._action_horizon:
            self._last = None
        return out

    def reset(self) -> None:
        reset = getattr(self._policy, "reset", None)
        if callable(reset):
            reset()
        self._last = None
        self._cur_step = 0

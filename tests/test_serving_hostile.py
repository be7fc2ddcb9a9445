"""The policy server under hostile input (issue 26): frames that would stall the event loop, clients that never read,
unbounded echoes in errors, auth probes and pixel dtypes that wrap. Each test runs the attack beside a well-behaved
client (or checks the refusal directly) and asserts the fix; no JAX involved."""

from __future__ import annotations

import base64
import http.client
import logging
import os
import socket
import statistics
import struct
import threading
import time

import msgpack
import numpy as np
import pytest
import websockets.sync.client

from tests.test_serving_server import FakePolicy, expected_actions, make_obs
from uva_jax.cli.serve import build_parser
from uva_jax.serving import msgpack_numpy
from uva_jax.serving.client import WebsocketClientPolicy
from uva_jax.serving.limits import FrameLimits, clip, limits_for_spec, unpack_limited
from uva_jax.serving.server import MAX_ERROR_CHARS, PolicyServer
from uva_jax.serving.validation import InvalidRequest, decode_request, normalize_spec, validate_observation

SPEC = normalize_spec(FakePolicy.input_spec)


@pytest.fixture
def serve():
    servers = []

    def _serve(policy, **kw) -> PolicyServer:
        srv = PolicyServer(policy, host="127.0.0.1", port=0, **kw).start()
        servers.append(srv)
        return srv

    yield _serve
    for srv in servers:
        srv.stop()


# ----------------------------------------------------------------------------------------------- a raw client


def ws_frame(payload: bytes, opcode: int = 0x2) -> bytes:
    """One masked client frame (RFC 6455)."""
    n = len(payload)
    head = bytes([0x80 | opcode])
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 2**16:
        head += bytes([0x80 | 126]) + struct.pack("!H", n)
    else:
        head += bytes([0x80 | 127]) + struct.pack("!Q", n)
    mask = os.urandom(4)
    padded = np.zeros(-(-n // 4) * 4, np.uint8)
    padded[:n] = np.frombuffer(payload, np.uint8)
    body = (padded.view(np.uint32) ^ np.frombuffer(mask, np.uint32)[0]).view(np.uint8)[:n]
    return head + mask + body.tobytes()


def raw_connect(port: int, rcvbuf: int | None = None, headers: str = "") -> socket.socket:
    """Open a websocket by hand (handshake read, nothing else ever read unless the caller does)."""
    sock = socket.socket()
    if rcvbuf:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{headers}\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(1)
        if not chunk:
            raise ConnectionError(f"handshake failed: {head!r}")
        head += chunk
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


class GoodClient:
    """A well-behaved client in a thread: one request after another, recording each latency (s)."""

    def __init__(self, port: int) -> None:
        self.latencies: list[tuple[float, float]] = []  # (finish time, latency)
        self.errors: list[BaseException] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(port,), daemon=True)
        self._thread.start()

    def _run(self, port: int) -> None:
        rng = np.random.default_rng(1)
        try:
            with WebsocketClientPolicy("127.0.0.1", port, timeout=30) as client:
                while not self._stop.is_set():
                    obs = make_obs(rng, 3.0)
                    t0 = time.perf_counter()
                    out = client.infer(obs)["actions"]
                    t1 = time.perf_counter()
                    np.testing.assert_array_equal(out, expected_actions(obs["image"], obs["state"]))
                    self.latencies.append((t1, t1 - t0))
                    time.sleep(0.005)
        except BaseException as e:  # noqa: BLE001
            self.errors.append(e)

    def window(self, t0: float, t1: float) -> list[float]:
        return [lat for t, lat in self.latencies if t0 <= t <= t1]

    def wait_for(self, n: int, timeout: float = 10.0) -> None:
        deadline = time.perf_counter() + timeout
        while len(self.latencies) < n and not self.errors and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert not self.errors, self.errors
        assert len(self.latencies) >= n

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(30)
        assert not self.errors, self.errors


def latency_ok(baseline: list[float], during: list[float]) -> bool:
    """Median during the attack within 2x the baseline median (floor: baseline + 50 ms, for a noisy shared CPU)."""
    base = statistics.median(baseline)
    return statistics.median(during) <= max(2 * base, base + 0.05)


# ----------------------------------------------------------------------------------------------- limits (unit)


def test_limits_from_spec_admit_the_documented_request_and_refuse_heavy_structure():
    limits = limits_for_spec(SPEC, 2**20)
    assert limits.max_map_len == 64 and limits.max_array_len == 64 and limits.max_depth == 5
    obs = make_obs(np.random.default_rng(0))
    out = decode_request(msgpack_numpy.packb(obs), SPEC, limits)  # arrays ...
    np.testing.assert_array_equal(out["image"], obs["image"])
    nested = {"image": obs["image"], "state": obs["state"].tolist()}  # ... or lists (float entries only)
    np.testing.assert_array_equal(decode_request(msgpack_numpy.packb(nested), SPEC, limits)["state"], obs["state"])
    with pytest.raises(InvalidRequest, match="dtype int64, expected uint8"):  # a list of ints is int64: not pixels
        decode_request(msgpack_numpy.packb({**nested, "image": obs["image"].tolist()}), SPEC, limits)
    attacks = {
        "many keys": {str(i): 0 for i in range(100)},
        "long list": list(range(100)),
        "long string": {"image": "x" * 5000},
        "deep": {"image": [[[[[[1]]]]]]},
        "many elements": [[[0] * 60] * 60] * 2,  # every list short, too many elements in all
    }
    for name, obj in attacks.items():
        with pytest.raises(InvalidRequest) as info:
            decode_request(msgpack.packb(obj), SPEC, limits)
        assert info.value.error_type == "RequestTooComplex", name
    with pytest.raises(InvalidRequest, match="too deeply"):  # deeper than msgpack's own stack
        decode_request(b"\x91" * 5000 + b"\x01", SPEC, limits)


def test_bounded_decode_stops_early():
    """A 2M-element nested list is refused after ~max_items elements, before the decoder reads the rest.

    Everything after the first 10 % of the frame (~60k elements) is replaced by a byte msgpack never uses (0xc1):
    a decoder that read the whole frame would fail on it with FormatError; the bounded one must stop first, with the
    budget error.
    """
    frame = msgpack.packb(np.zeros((24, 96, 96, 3), np.uint8).tolist())
    with pytest.raises(msgpack.FormatError):
        msgpack.unpackb(frame[: len(frame) // 10] + b"\xc1" * 64)
    with pytest.raises(ValueError, match="list elements"):
        unpack_limited(frame[: len(frame) // 10] + b"\xc1" * 64, FrameLimits(max_items=10_000))
    with pytest.raises(ValueError, match="list elements"):  # the intact frame too
        unpack_limited(frame, FrameLimits(max_items=10_000))


# ----------------------------------------------------------------------------------------------- 1. stall frames


def _stall_frames() -> dict[str, bytes]:
    """Small versions of the issue's frames; each took the old server's event loop 0.1-1 s on a 2-core CPU."""
    return {
        "map with 400k keys": msgpack.packb({f"k{i}": i for i in range(400_000)}),
        "image as nested lists": msgpack.packb(
            {"image": np.zeros((60, 96, 96, 3), np.uint8).tolist(), "state": [0.0, 0.0]}
        ),
        "flat list of 2M ints": msgpack.packb({"image": list(range(2_000_000)), "state": [0.0, 0.0]}),
    }


def test_heavy_frames_do_not_stall_a_well_behaved_client(serve):
    srv = serve(FakePolicy())
    frames = [ws_frame(f) for f in _stall_frames().values()]
    good = GoodClient(srv.port)
    try:
        good.wait_for(20)
        t_base = time.perf_counter()
        good.wait_for(len(good.latencies) + 20)
        baseline = good.window(t_base, time.perf_counter())
        sock = raw_connect(srv.port)
        sock.settimeout(10)
        t_attack = time.perf_counter()
        for _ in range(3):
            for frame in frames:
                sock.sendall(frame)
        with sock.makefile("rb") as f:
            replies = [_read_frame(f) for _ in range(len(frames) * 3 + 1)]  # the metadata, then one per frame
        t_end = time.perf_counter()
        sock.close()
        during = good.window(t_attack, t_end)
        good.wait_for(len(good.latencies) + 3)
    finally:
        good.stop()
    assert all(r.startswith(b"RequestTooComplex: ") for r in replies[1:]), [r[:80] for r in replies]
    assert len(during) >= 3, (during, t_end - t_attack)
    assert latency_ok(baseline, during), (statistics.median(baseline), statistics.median(during), max(during))


def _read_frame(f) -> bytes:
    """The payload of one (unmasked, unfragmented) server frame."""
    head = f.read(2)
    n = head[1] & 0x7F
    if n == 126:
        n = struct.unpack("!H", f.read(2))[0]
    elif n == 127:
        n = struct.unpack("!Q", f.read(8))[0]
    return f.read(n)


# ----------------------------------------------------------------------------------------------- 2. never reads


class BigReplyPolicy(FakePolicy):
    """FakePolicy plus a 256 KiB blob per reply, so a client that does not read fills the buffers quickly."""

    def infer_batch(self, obs, seed=None):
        out = super().infer_batch(obs, seed)
        return {**out, "blob": np.zeros((len(out["actions"]), 256 * 1024), np.uint8)}


def test_client_that_never_reads_is_disconnected_and_memory_stays_bounded(serve):
    bound = 2**20
    srv = serve(BigReplyPolicy(), max_unsent_bytes=bound, send_timeout_s=1.0)
    good = GoodClient(srv.port)
    try:
        good.wait_for(10)
        baseline = [lat for _, lat in good.latencies[-10:]]
        sock = raw_connect(srv.port, rcvbuf=4096)
        sock.settimeout(0.2)
        request = ws_frame(msgpack_numpy.packb(make_obs(np.random.default_rng(0), 1.0)))
        t_attack = time.perf_counter()
        deadline = t_attack + 8.0
        while srv.stats()["closed_slow"] == 0 and time.perf_counter() < deadline:
            try:
                sock.sendall(request)  # requests, never a read
            except (TimeoutError, OSError):
                time.sleep(0.05)
        t_end = time.perf_counter()
        stats = srv.stats()
        sock.close()
        during = good.window(t_attack, t_end)
    finally:
        good.stop()
    assert stats["closed_slow"] == 1, stats
    assert stats["peak_unsent_bytes"] <= bound + 300 * 1024, stats  # the bound plus the reply in flight
    assert t_end - t_attack < 6.0
    assert during and latency_ok(baseline, during), (statistics.median(baseline), during)


def test_ping_flood_whose_pongs_are_never_read_is_disconnected(serve):
    bound = 2**20
    srv = serve(FakePolicy(), max_unsent_bytes=bound)
    sock = raw_connect(srv.port, rcvbuf=4096)
    sock.settimeout(0.2)
    pings = ws_frame(b"p" * 125, opcode=0x9) * 1000  # 131 KB of pings -> 127 KB of pongs
    deadline = time.perf_counter() + 8.0
    sent = 0
    while srv.stats()["closed_slow"] == 0 and time.perf_counter() < deadline:
        try:
            sock.sendall(pings)
            sent += len(pings)
        except (TimeoutError, OSError):
            time.sleep(0.05)
    sock.close()
    stats = srv.stats()
    assert stats["closed_slow"] == 1, (stats, sent)
    assert stats["peak_unsent_bytes"] <= bound + 512 * 1024, stats  # the bound plus one read's worth of pongs
    with WebsocketClientPolicy("127.0.0.1", srv.port) as client:  # others still served
        obs = make_obs(np.random.default_rng(0))
        np.testing.assert_array_equal(client.infer(obs)["actions"], expected_actions(obs["image"], obs["state"]))


# ----------------------------------------------------------------------------------------------- 3. echoes


def test_error_replies_and_log_lines_quote_a_bounded_amount(serve, caplog):
    srv = serve(FakePolicy(), text_errors=False)
    shapeless = serve(FakePolicy(), input_spec={}, text_errors=False)  # no spec: the loosest limits
    long_dtype = {"image": {b"__ndarray__": True, b"data": b"", b"dtype": "<" + "f" * 60_000, b"shape": [0]}}
    many_keys = {f"{'k' * 4000}{i}": 0 for i in range(60)}  # 240 KB of key names, no 'image' / 'state'
    bad_shape = {"image": np.zeros([1] * 60, np.uint8), "state": np.zeros(2, np.float32)}
    cases = [(shapeless, long_dtype, "InvalidArray"), (srv, many_keys, "MissingKey"), (srv, bad_shape, "InvalidShape")]
    with caplog.at_level(logging.INFO, logger="uva_jax.serving.server"):
        for server, obs, kind in cases:
            with websockets.sync.client.connect(server.url, compression=None, max_size=None) as ws:
                ws.recv(timeout=5)  # metadata
                ws.send(msgpack.packb(obs, default=msgpack_numpy.encode_hook, use_bin_type=True))
                reply = msgpack_numpy.unpackb(ws.recv(timeout=10))
            assert reply["error_type"] == kind, reply
            assert len(reply["error"]) <= MAX_ERROR_CHARS + 30, len(reply["error"])
    assert max(len(r.getMessage()) for r in caplog.records) <= MAX_ERROR_CHARS + 200
    assert clip("x" * 1000, 10) == "xxxxxxxxxx... (1000 chars)"


# ----------------------------------------------------------------------------------------------- 5. auth


def test_auth_probes(serve):
    srv = serve(FakePolicy(), api_key="s3cret")

    def handshake(*auth: str) -> int:
        conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
        conn.putrequest("GET", "/")
        for k, v in [("Upgrade", "websocket"), ("Connection", "Upgrade"), ("Sec-WebSocket-Version", "13")]:
            conn.putheader(k, v)
        conn.putheader("Sec-WebSocket-Key", base64.b64encode(os.urandom(16)).decode())
        for a in auth:
            conn.putheader("Authorization", a)
        conn.endheaders()
        status = conn.getresponse().status
        conn.close()
        return status

    assert handshake("Api-Key s3cret", "Api-Key s3cret") == 401  # duplicate headers: refused, not HTTP 500
    assert handshake("Api-Key s3cret", "Api-Key wrong") == 401
    assert handshake() == 401 and handshake("Api-Key wrong") == 401 and handshake("Api-Key s3cre") == 401
    assert handshake("Api-Key s3cret") == 101
    assert handshake("Api-Key s3cret ") == 101  # HTTP drops whitespace around a header value (documented)
    for bad in ["", " s3cret", "s3cret ", "s3\ncret"]:
        with pytest.raises(ValueError, match="api_key"):
            PolicyServer(FakePolicy(), api_key=bad)
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["--export", "x", "--api-key", ""])
    assert info.value.code == 2


# ----------------------------------------------------------------------------------------------- 6. dtypes


@pytest.mark.parametrize("dtype", [np.uint16, np.uint32, np.uint64, np.int16, np.int64, np.bool_, np.float32])
def test_pixels_of_other_dtypes_are_refused(dtype):
    obs = make_obs(np.random.default_rng(0))
    with pytest.raises(InvalidRequest, match=f"dtype {np.dtype(dtype)}, expected uint8") as info:
        validate_observation({**obs, "image": obs["image"].astype(dtype)}, SPEC)
    assert info.value.error_type == "InvalidDtype"


def test_documented_dtypes_are_accepted_and_bool_state_refused(serve):
    obs = make_obs(np.random.default_rng(0))
    for state in (obs["state"].astype(np.float64), obs["state"].astype(np.float16), np.array([3, -1], np.int64)):
        out = validate_observation({**obs, "state": state}, SPEC)
        assert out["state"].dtype == np.float32 and out["image"].dtype == np.uint8
    with pytest.raises(InvalidRequest, match="dtype bool"):
        validate_observation({**obs, "state": np.array([True, False])}, SPEC)
    srv = serve(FakePolicy())
    with WebsocketClientPolicy("127.0.0.1", srv.port) as client:
        with pytest.raises(Exception, match="InvalidDtype: observation 'image' has dtype uint16"):
            client.infer({**obs, "image": obs["image"].astype(np.uint16)})

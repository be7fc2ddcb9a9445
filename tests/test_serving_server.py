"""Websocket policy server (openpi protocol, cross-client batching), its client and the msgpack-numpy codec.

A fake numpy policy stands in for the model: no JAX in the server, the client or the codec.
"""

from __future__ import annotations

import http.client
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import websockets
import websockets.sync.client

from uva_jax.serving import msgpack_numpy
from uva_jax.serving.client import ActionChunkBroker, ServerError, WebsocketClientPolicy
from uva_jax.serving.server import PolicyServer, power_of_two_sizes, spec_from_metadata

H, W, HORIZON = 8, 8, 4
METADATA = {"name": "fake", "action_horizon": HORIZON, "inputs": {"image": [H, W, 3]}, "tags": ["a", 1, 2.5, None]}


def expected_actions(image: np.ndarray, state: np.ndarray) -> np.ndarray:
    """The fake policy's answer for ONE example: (HORIZON, 2) = mean(image) + state * step."""
    steps = np.arange(1, HORIZON + 1, dtype=np.float32)[:, None]
    return (np.float32(image.astype(np.float64).mean()) + state.astype(np.float32)[None, :] * steps).astype(np.float32)


class FakePolicy:
    """actions[b] = mean(image[b]) + state[b] * step; records every call's batch size (and seed)."""

    metadata = METADATA
    input_spec = {"image": ((H, W, 3), np.uint8), "state": ((2,), np.float32)}

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.calls: list[int] = []
        self.seeds: list[int | None] = []
        self._lock = threading.Lock()

    def infer_batch(self, obs, seed=None):
        image, state = obs["image"], obs["state"]
        assert image.dtype == np.uint8 and state.dtype == np.float32, (image.dtype, state.dtype)
        b = image.shape[0]
        assert image.shape == (b, H, W, 3) and state.shape == (b, 2)
        with self._lock:
            self.calls.append(b)
            self.seeds.append(seed)
        if (state == -13.0).any():
            raise RuntimeError("unlucky state -13")
        if self.delay_s or (state == -7.0).any():
            time.sleep(self.delay_s or 0.3)
        return {"actions": np.stack([expected_actions(image[i], state[i]) for i in range(b)]), "extra": np.arange(b)}


class ShapeFreePolicy:
    """No input_spec: echoes the per-example sum of every input; records the shapes of each call."""

    def __init__(self) -> None:
        self.shapes: list[dict] = []

    def infer_batch(self, obs, seed=None):
        self.shapes.append({k: v.shape for k, v in obs.items()})
        b = next(iter(obs.values())).shape[0]
        return {k: v.reshape(b) if v.dtype.kind in "US" else v.reshape(b, -1).sum(axis=1) for k, v in obs.items()}


def make_obs(rng: np.random.Generator, tag: float = 0.0) -> dict:
    return {
        "image": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "state": np.array([tag, rng.standard_normal()], np.float32),
    }


@pytest.fixture
def serve():
    servers = []

    def _serve(policy, **kw) -> PolicyServer:
        kw.setdefault("host", "127.0.0.1")
        kw.setdefault("port", 0)
        srv = PolicyServer(policy, **kw).start()
        servers.append(srv)
        return srv

    yield _serve
    for srv in servers:
        srv.stop()


def _raw(srv: PolicyServer, **kw):
    return websockets.sync.client.connect(srv.url, compression=None, max_size=None, **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------------------------- codec


@pytest.mark.parametrize(
    "value",
    [
        np.array(1.5),  # 0-d
        np.array(7, np.int8),
        np.arange(12, dtype=np.float32).reshape(3, 4).T,  # non-contiguous (transposed)
        np.arange(60, dtype=np.int64).reshape(3, 4, 5)[::2, 1:, ::-2],  # strided, negative step
        np.zeros((0, 3), np.float64),  # empty
        np.array([True, False]),
        np.array([1, 2, 3], ">i4"),  # big-endian
        np.array(["ab", "xyz"]),  # unicode
        np.array([b"a", b"bcd"]),  # bytes
        np.array([np.nan, np.inf, -np.inf], np.float16),
        *[np.arange(6, dtype=dt).reshape(2, 3) for dt in ("u1", "u2", "u4", "u8", "i2", "i4", "f4", "f8")],
        np.array(["2024-01-02"], "datetime64[D]"),
    ],
)
def test_codec_round_trips_arrays(value):
    out = msgpack_numpy.unpackb(msgpack_numpy.packb({"x": value, "nested": [value, {"y": value}]}))
    for got in (out["x"], out["nested"][0], out["nested"][1]["y"]):
        assert isinstance(got, np.ndarray)
        assert got.dtype == value.dtype and got.shape == value.shape
        np.testing.assert_array_equal(got, value)


def test_codec_scalars_plain_values_and_wire_format():
    data = {
        "f32": np.float32(1.25),
        "i64": np.int64(-3),
        "b": np.bool_(True),
        "s": np.str_("hi"),
        "py": [1, 2.5, "x", None, True, {"k": b"raw"}],
    }
    out = msgpack_numpy.unpackb(msgpack_numpy.packb(data))
    for k in ("f32", "i64", "b"):
        assert type(out[k]) is type(data[k]) and out[k] == data[k]
    assert out["s"] == "hi"  # np.str_ subclasses str: msgpack packs it as a plain string (as with openpi)
    assert out["py"] == data["py"]
    # openpi's wire format: bytes tag keys, dtype.str, shape list, raw C-order bytes
    a = np.arange(6, dtype=np.uint16).reshape(2, 3).T
    raw = msgpack.unpackb(msgpack_numpy.packb(a), raw=False)
    assert raw == {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<u2", b"shape": [3, 2]}
    raw = msgpack.unpackb(msgpack_numpy.packb(np.float32(2.0)), raw=False)  # (np.float64 is a float)
    assert raw == {b"__npgeneric__": True, b"data": 2.0, b"dtype": "<f4"}


@pytest.mark.parametrize(
    "value",
    [
        np.array([object()], dtype=object),
        np.array([1 + 2j]),
        np.zeros(2, "V4"),
        np.complex64(1j),
        np.array(["ab", "c"], dtype=np.dtypes.StringDType()),  # its buffer holds pointers
    ],
)
def test_codec_refuses_object_void_complex(value):
    with pytest.raises(ValueError, match="unsupported dtype"):
        msgpack_numpy.packb({"x": value})


@pytest.mark.parametrize(
    "desc, match",
    [
        ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, "unsupported dtype"),
        ({b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": "<c16", b"shape": [1]}, "unsupported dtype"),
        ({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "|V4", b"shape": [1]}, "unsupported dtype"),
        ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}, "needs 8"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "non-negative"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "not-a-dtype", b"shape": [0]}, "invalid dtype"),
        ({b"__ndarray__": True, b"data": b"", b"shape": [0]}, "missing the 'dtype'"),
        ({b"__npgeneric__": True, b"data": 1, b"dtype": "|O"}, "unsupported dtype"),
    ],
)
def test_codec_decode_validates_descriptors(desc, match):
    with pytest.raises(msgpack_numpy.DecodeError, match=match):
        msgpack_numpy.unpackb(msgpack.packb({"x": desc}, use_bin_type=True))


def test_client_and_server_import_without_jax():
    code = (
        "import sys; sys.modules['jax'] = None; sys.modules['flax'] = None\n"
        "import uva_jax.serving.client, uva_jax.serving.server, uva_jax.serving.msgpack_numpy\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax') and sys.modules[m])\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ----------------------------------------------------------------------------------------------- protocol


def test_round_trip_metadata_and_healthz(serve):
    policy, reference = FakePolicy(), FakePolicy()
    srv = serve(policy)
    # metadata is the first message on a raw connection, then the request/reply loop
    with _raw(srv) as ws:
        assert msgpack_numpy.unpackb(ws.recv(timeout=5)) == METADATA
        obs = make_obs(np.random.default_rng(0), 1.0)
        ws.send(msgpack_numpy.packb(obs))
        reply = msgpack_numpy.unpackb(ws.recv(timeout=5))
    want = reference.infer_batch({k: v[None] for k, v in obs.items()})
    np.testing.assert_array_equal(reply["actions"], want["actions"][0])
    assert reply["actions"].dtype == np.float32 and reply["extra"] == 0
    timing = reply["server_timing"]
    assert timing["batch_size"] == 1 and {"infer_ms", "queue_ms", "total_ms"} <= set(timing)

    with WebsocketClientPolicy("127.0.0.1", srv.port) as client:
        assert client.get_server_metadata() == METADATA
        for i in range(5):
            obs = make_obs(np.random.default_rng(i), float(i))
            out = client.infer({"image": obs["image"], "state": obs["state"].astype(np.float64)})  # f64 -> f32
            np.testing.assert_array_equal(out["actions"], expected_actions(obs["image"], obs["state"]))
        assert "prev_total_ms" in out["server_timing"]

    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
    conn.request("GET", "/healthz")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.read().strip() == b"OK"
    conn.close()


def test_concurrent_clients_are_batched_and_replies_match(serve):
    n_clients, n_requests = 16, 200
    policy = FakePolicy(delay_s=0.001)
    srv = serve(policy, max_batch=16, max_wait_ms=5.0)
    errors: list[BaseException] = []
    done = [0] * n_clients

    def run_client(cid: int) -> None:
        try:
            rng = np.random.default_rng(cid)
            with WebsocketClientPolicy("127.0.0.1", srv.port, timeout=30) as client:
                for i in range(n_requests):
                    obs = make_obs(rng, float(cid * 1000 + i))
                    out = client.infer(obs)
                    np.testing.assert_array_equal(out["actions"], expected_actions(obs["image"], obs["state"]))
                    done[cid] += 1
        except BaseException as e:  # noqa: BLE001  (reported by the main thread)
            errors.append(e)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=run_client, args=(c,)) for c in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    elapsed = time.perf_counter() - t0
    assert not errors, errors[:3]
    assert done == [n_requests] * n_clients
    assert sum(policy.calls) == n_clients * n_requests  # none lost, none duplicated
    assert max(policy.calls) > 1 and max(policy.calls) <= 16, policy.calls[:50]
    stats = srv.stats()
    assert stats["replies"] == n_clients * n_requests and stats["errors"] == 0
    mean_batch = sum(policy.calls) / len(policy.calls)
    print(f"\n{n_clients}x{n_requests} req in {elapsed:.2f} s, {len(policy.calls)} calls, mean batch {mean_batch:.1f}")


def test_shapes_are_not_mixed_in_a_batch_and_padding(serve):
    policy = ShapeFreePolicy()
    srv = serve(policy, max_wait_ms=20.0, batch_sizes=(1, 2, 4, 8), seed=100)
    errors = []

    def run_client(cid: int) -> None:
        try:
            with WebsocketClientPolicy("127.0.0.1", srv.port) as client:
                for i in range(20):
                    n = 3 if (cid + i) % 2 else 5
                    x = np.full((n,), cid * 100 + i, np.int32)
                    out = client.infer({"x": x, "label": "abc"[: 1 + cid % 3]})
                    assert out["x"] == n * (cid * 100 + i) and out["label"] == "abc"[: 1 + cid % 3]
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=run_client, args=(c,)) for c in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors[:3]
    for call in policy.shapes:
        b = call["x"][0]
        assert b in (1, 2, 4, 8)  # padded to an allowed size
        assert call["label"][0] == b
    assert power_of_two_sizes(16) == [1, 2, 4, 8, 16] and power_of_two_sizes(6) == [1, 2, 4, 6]


def test_inference_error_is_reported_and_server_keeps_serving(serve):
    policy = FakePolicy()
    srv = serve(policy, seed=7)
    with WebsocketClientPolicy("127.0.0.1", srv.port) as client:
        obs = make_obs(np.random.default_rng(0), -13.0)
        with pytest.raises(ServerError, match="unlucky state -13") as info:
            client.infer(obs)
        assert info.value.error_type == "InferenceError"
        obs = make_obs(np.random.default_rng(0), 2.0)
        np.testing.assert_array_equal(client.infer(obs)["actions"], expected_actions(obs["image"], obs["state"]))
    assert policy.seeds == [7, 8]


def _malformed_frames(rng: np.random.Generator) -> list[tuple[bytes | str, str]]:
    good = make_obs(rng)
    packed = msgpack_numpy.packb(good)
    img_desc = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
    frames = [
        (rng.bytes(int(rng.integers(1, 300))), ""),  # random bytes: any refusal kind
        (packed[: int(rng.integers(1, len(packed) - 1))], ""),  # truncated msgpack
        (packed + b"\x01", "MalformedMessage"),  # trailing data
        (msgpack_numpy.packb([1, 2, 3]), "InvalidMessage"),
        (msgpack_numpy.packb(42), "InvalidMessage"),
        (msgpack_numpy.packb({}), "MissingKey"),
        ("a text frame", "InvalidMessage"),
        (msgpack_numpy.packb({"image": good["image"]}), "MissingKey"),
        (msgpack_numpy.packb({**good, "image": good["image"].astype(np.float32)}), "InvalidDtype"),
        (msgpack_numpy.packb({**good, "image": good["image"][:4]}), "InvalidShape"),
        (msgpack_numpy.packb({**good, "image": good["image"][None]}), "InvalidShape"),
        (msgpack_numpy.packb({**good, "state": np.array([np.nan, 0.0], np.float32)}), "NonFiniteValue"),
        (msgpack_numpy.packb({**good, "state": np.array([np.inf, 0.0])}), "NonFiniteValue"),
        (msgpack_numpy.packb({**good, "state": np.array(["a", "b"])}), "InvalidDtype"),
        (msgpack_numpy.packb({**good, "state": {"nested": 1}}), "InvalidObservation"),
        (msgpack.packb({"image": img_desc, "state": good["state"].tolist()}, use_bin_type=True), "InvalidArray"),
        (msgpack.packb({1: 2}, use_bin_type=True), "MalformedMessage"),  # int map keys
    ]
    return frames


def test_fuzz_malformed_frames_do_not_disturb_other_clients(serve):
    policy = FakePolicy()
    srv = serve(policy, max_frame_bytes=2**20, text_errors=False)  # msgpack error maps (the default is text)
    stop = threading.Event()
    good_replies, errors = [0], []

    def good_client() -> None:
        try:
            rng = np.random.default_rng(1)
            with WebsocketClientPolicy("127.0.0.1", srv.port, timeout=10) as client:
                while not stop.is_set():
                    obs = make_obs(rng, 3.0)
                    np.testing.assert_array_equal(
                        client.infer(obs)["actions"], expected_actions(obs["image"], obs["state"])
                    )
                    good_replies[0] += 1
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    thread = threading.Thread(target=good_client)
    thread.start()
    try:
        rng = np.random.default_rng(0)
        kinds = set()
        with _raw(srv) as ws:
            ws.recv(timeout=5)  # metadata
            for _ in range(15):
                for frame, want in _malformed_frames(rng):
                    ws.send(frame)
                    reply = msgpack_numpy.unpackb(ws.recv(timeout=5))
                    assert set(reply) == {"error", "error_type"} and reply["error"], reply
                    if want:
                        assert reply["error_type"] == want, (frame[:40], reply)
                    kinds.add(reply["error_type"])
            # the same connection still serves good requests
            obs = make_obs(rng, 5.0)
            ws.send(msgpack_numpy.packb(obs))
            reply = msgpack_numpy.unpackb(ws.recv(timeout=5))
            np.testing.assert_array_equal(reply["actions"], expected_actions(obs["image"], obs["state"]))
        assert {"MalformedMessage", "InvalidShape", "InvalidDtype", "NonFiniteValue", "InvalidArray"} <= kinds

        # a frame over max_frame_bytes: websockets closes that connection with 1009, naming the sizes
        with _raw(srv) as ws:
            ws.recv(timeout=5)
            ws.send(msgpack_numpy.packb({"image": np.zeros(2**21, np.uint8)}))
            with pytest.raises(websockets.ConnectionClosed) as info:
                ws.recv(timeout=5)
            assert info.value.rcvd.code == 1009 and "exceeds limit" in info.value.rcvd.reason
        # ... and the client turns that into a ServerError, then reconnects on the next call
        with WebsocketClientPolicy("127.0.0.1", srv.port) as client:
            big = {"image": np.zeros((2**21,), np.uint8), "state": np.zeros(2, np.float32)}
            with pytest.raises(ServerError) as info:
                client.infer(big)
            assert info.value.error_type == "MessageTooBig" and info.value.close_code == 1009
            with pytest.raises(ServerError, match="non-finite"):
                client.infer({**make_obs(rng), "state": np.array([np.nan, 1.0], np.float32)})
            obs = make_obs(rng, 6.0)
            np.testing.assert_array_equal(client.infer(obs)["actions"], expected_actions(obs["image"], obs["state"]))
    finally:
        stop.set()
        thread.join(30)
    assert not errors, errors
    assert good_replies[0] > 0
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
    conn.request("GET", "/healthz")
    assert conn.getresponse().status == 200
    conn.close()
    assert srv.stats()["errors"] >= 15 * 17


# ----------------------------------------------------------------------------------------------- client


def test_client_retries_then_raises_connection_error():
    port = _free_port()
    t0 = time.perf_counter()
    with pytest.raises(ConnectionError, match=r"after 3 attempt\(s\)"):
        WebsocketClientPolicy("127.0.0.1", port, connect_retries=2, retry_delay_s=0.1)
    assert time.perf_counter() - t0 >= 0.2


def test_client_waits_for_a_late_server():
    port = _free_port()
    srv = PolicyServer(FakePolicy(), host="127.0.0.1", port=port)
    timer = threading.Timer(0.3, srv.start)
    timer.start()
    try:
        client = WebsocketClientPolicy("127.0.0.1", port, connect_retries=100, retry_delay_s=0.05)
        assert client.get_server_metadata() == METADATA
        client.close()
    finally:
        timer.join()
        srv.stop()


def test_client_timeout_drops_the_connection_and_recovers(serve):
    srv = serve(FakePolicy())
    with WebsocketClientPolicy("127.0.0.1", srv.port, timeout=0.05) as client:
        with pytest.raises(TimeoutError, match="no reply"):
            client.infer(make_obs(np.random.default_rng(0), -7.0))  # the fake policy takes 0.3 s on this one
        obs = make_obs(np.random.default_rng(1), 2.0)
        client._timeout = 5.0
        np.testing.assert_array_equal(client.infer(obs)["actions"], expected_actions(obs["image"], obs["state"]))


def test_text_error_frames(serve):
    """The default error reply is a text frame "Kind: message" (openpi's stock client raises on it)."""
    srv = serve(FakePolicy())
    with _raw(srv) as ws:
        ws.recv(timeout=5)
        ws.send(msgpack_numpy.packb({"image": np.zeros((H, W, 3), np.uint8)}))
        reply = ws.recv(timeout=5)
        assert isinstance(reply, str) and reply.startswith("MissingKey: observation is missing key(s) ['state']")
    with WebsocketClientPolicy("127.0.0.1", srv.port) as client:
        with pytest.raises(ServerError, match="non-finite") as info:
            client.infer({**make_obs(np.random.default_rng(0)), "state": np.array([np.nan, 1.0], np.float32)})
        assert info.value.error_type == "NonFiniteValue"
        obs = make_obs(np.random.default_rng(1), 2.0)  # connection still open
        np.testing.assert_array_equal(client.infer(obs)["actions"], expected_actions(obs["image"], obs["state"]))


def test_api_key(serve):
    srv = serve(FakePolicy(), api_key="s3cret")
    with pytest.raises(ConnectionError, match="HTTP 401"):
        WebsocketClientPolicy("127.0.0.1", srv.port, connect_retries=5, retry_delay_s=0.01)
    with WebsocketClientPolicy("127.0.0.1", srv.port, api_key="s3cret") as client:
        assert client.get_server_metadata() == METADATA


def test_action_chunk_broker():
    class Chunky:
        calls = 0
        resets = 0

        def infer(self, obs):
            Chunky.calls += 1
            base = 10 * Chunky.calls
            return {"actions": np.arange(base, base + 5)[:, None] * np.ones((1, 2)), "server_timing": {"infer_ms": 1.0}}

        def reset(self):
            Chunky.resets += 1

    broker = ActionChunkBroker(Chunky(), action_horizon=3)
    got = [broker.infer({})["actions"][0] for _ in range(7)]
    assert got == [10, 11, 12, 20, 21, 22, 30] and Chunky.calls == 3
    assert broker.infer({})["server_timing"] == {"infer_ms": 1.0}
    broker.reset()
    assert Chunky.resets == 1 and broker.infer({})["actions"][0] == 40
    with pytest.raises(ValueError, match="fewer than action_horizon"):
        ActionChunkBroker(Chunky(), action_horizon=6).infer({})


# ----------------------------------------------------------------------------------------------- lifecycle


def test_clean_shutdown_finishes_in_flight_request():
    policy = FakePolicy(delay_s=0.5)
    srv = PolicyServer(policy, host="127.0.0.1", port=0).start()
    port = srv.port
    client = WebsocketClientPolicy("127.0.0.1", port, connect_retries=0)
    result = {}

    def call() -> None:
        obs = make_obs(np.random.default_rng(0), 1.0)
        result["out"] = client.infer(obs)
        result["want"] = expected_actions(obs["image"], obs["state"])

    thread = threading.Thread(target=call)
    thread.start()
    time.sleep(0.2)  # request is in flight
    srv.stop(timeout=10)
    thread.join(10)
    np.testing.assert_array_equal(result["out"]["actions"], result["want"])
    with pytest.raises((ServerError, ConnectionError)):
        client.infer(make_obs(np.random.default_rng(1)))
    client.close()
    with socket.socket() as s:  # listener released (REUSEADDR: the closed connections may linger in TIME_WAIT)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()
    with pytest.raises(RuntimeError, match="not running"):
        _ = srv.port


def test_startup_error_is_raised_and_spec_from_metadata():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(OSError):
            PolicyServer(FakePolicy(), host="127.0.0.1", port=s.getsockname()[1]).start()
    md = {"inputs": {"pixels": {"shape": ["B", "T", 96, 96, 3], "dtype": "uint8"}, "text": {"shape": ["B", 8]}}}
    assert spec_from_metadata(md) is None  # 'text' lacks a dtype
    md["inputs"]["text"]["dtype"] = "float32"
    assert spec_from_metadata(md) == {
        "pixels": ((None, 96, 96, 3), np.dtype(np.uint8)),
        "text": ((8,), np.dtype(np.float32)),
    }
    md["inputs"]["pixels"]["T"] = [4, 2]  # the export's allowed history lengths
    assert spec_from_metadata(md)["pixels"] == (((4, 2), 96, 96, 3), np.dtype(np.uint8))


def test_spec_with_allowed_sizes_and_policy_value_errors(serve):
    class Picky:
        input_spec = {"pixels": ([(4, 2), 8, 8, 3], "uint8")}

        def infer_batch(self, obs, seed=None):
            if obs["pixels"].shape[1] == 2:
                raise ValueError("history of 2 frames not supported by this policy")
            return {"actions": obs["pixels"].reshape(len(obs["pixels"]), -1)[:, :2].astype(np.float32)}

    srv = serve(Picky())
    with WebsocketClientPolicy("127.0.0.1", srv.port) as client:
        px = np.ones((4, 8, 8, 3), np.uint8)
        np.testing.assert_array_equal(client.infer({"pixels": px})["actions"], [1.0, 1.0])
        with pytest.raises(ServerError, match=r"shape \(3, 8, 8, 3\), expected \(4\|2, 8, 8, 3\)") as info:
            client.infer({"pixels": px[:3]})
        assert info.value.error_type == "InvalidShape"
        with pytest.raises(ServerError, match="history of 2 frames not supported") as info:
            client.infer({"pixels": px[:2]})
        assert info.value.error_type == "InvalidObservation"
        np.testing.assert_array_equal(client.infer({"pixels": px})["actions"], [1.0, 1.0])
    assert srv.warmup(batch_sizes=[1, 3]) == [1, 3]  # zeros of the first allowed size (4 frames)


def test_cli_serves_and_stops_on_sigterm(root):
    # uva-serve with the export loader swapped for the fake policy; --port 0, the bound port is read from the log
    code = (
        "import sys; sys.modules['jax'] = None; sys.path.insert(0, 'tests')\n"
        "import test_serving_server as t, uva_jax.cli.serve as s\n"
        "s.load_policy = lambda args: t.FakePolicy()\n"
        "sys.exit(s.main(sys.argv[1:]))\n"
    )
    args = ["--export", "unused", "--host", "127.0.0.1", "--port", "0", "--max-batch", "4", "--warmup"]
    proc = subprocess.Popen([sys.executable, "-c", code, *args], cwd=root, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        port = None
        deadline = time.monotonic() + 30
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "listening on" in line:
                port = int(line.split("listening on ")[1].split(" ")[0].rsplit(":", 1)[1])
        assert port, "".join(lines)
        assert sum("warm-up batch" in ln for ln in lines) == 3  # padded batch sizes 1, 2, 4
        with WebsocketClientPolicy("127.0.0.1", port) as client:
            assert client.get_server_metadata() == METADATA
            obs = make_obs(np.random.default_rng(0), 1.0)
            np.testing.assert_array_equal(client.infer(obs)["actions"], expected_actions(obs["image"], obs["state"]))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        assert "stopped" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

"""Attack the policy server (issue 26) beside a well-behaved client; print the robustness table of docs/RESULTS.md.

    PYTHONPATH=. python benchmarks/server_robustness.py [--rounds 20]

Three kinds of process, so that no one's work holds another's GIL: the server runs in its own process (``spawn``)
with a numpy stand-in policy (8x8x3 uint8 image + float32 state, the checked input spec, and a 256 KiB extra reply
field so a non-reading client fills its buffers quickly); the well-behaved client runs in a second process and sends
one request after another the whole time, recording each latency with its finish time (``time.monotonic``, one
clock for all processes); the attackers run in this process. Each attack gets a fresh server and client: the
client's baseline is measured for ``--baseline-s`` with no attack running, then the attack runs. "p50 baseline ->
p50 during / worst during" are its median latency before and during the attack and its slowest request during it;
"server RSS" is the server process's resident memory (``/proc/<pid>/statm``, sampled every 10 ms) over the
baseline -> its peak during the attack.
"""

from __future__ import annotations

import argparse
import base64
import http.client
import multiprocessing as mp
import os
import socket
import statistics
import struct
import threading
import time

import msgpack
import numpy as np

from uva_jax.serving import msgpack_numpy

H, W, HORIZON = 8, 8, 4
PAGE = os.sysconf("SC_PAGE_SIZE")


# ----------------------------------------------------------------------------------------------- stand-in policy


def expected_actions(image: np.ndarray, state: np.ndarray) -> np.ndarray:
    """The stand-in policy's answer for ONE example: (HORIZON, 2) = mean(image) + state * step."""
    steps = np.arange(1, HORIZON + 1, dtype=np.float32)[:, None]
    return (np.float32(image.astype(np.float64).mean()) + state.astype(np.float32)[None, :] * steps).astype(np.float32)


class BigReplyPolicy:
    """The server tests' numpy stand-in policy plus a 256 KiB blob per reply."""

    metadata = {"name": "fake", "action_horizon": HORIZON, "inputs": {"image": [H, W, 3]}}
    input_spec = {"image": ((H, W, 3), np.uint8), "state": ((2,), np.float32)}

    def infer_batch(self, obs, seed=None):
        image, state = obs["image"], obs["state"]
        b = image.shape[0]
        actions = np.stack([expected_actions(image[i], state[i]) for i in range(b)])
        return {"actions": actions, "extra": np.arange(b), "blob": np.zeros((b, 256 * 1024), np.uint8)}


def make_obs(rng: np.random.Generator, tag: float = 0.0) -> dict:
    return {
        "image": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "state": np.array([tag, rng.standard_normal()], np.float32),
    }


# ----------------------------------------------------------------------------------------------- child processes


def server_main(conn, kw: dict) -> None:
    """The server process: start, send the port, then answer "stats" / "stop" on ``conn``."""
    from uva_jax.serving.server import PolicyServer

    srv = PolicyServer(BigReplyPolicy(), host="127.0.0.1", port=0, **kw).start()
    conn.send(srv.port)
    while True:
        cmd = conn.recv()
        if cmd == "stats":
            conn.send(srv.stats())
        elif cmd == "stop":
            srv.stop()
            conn.send("stopped")
            return


def client_main(conn, port: int, api_key: str | None, stop, n_warm: int) -> None:
    """The well-behaved client process: requests back to back until ``stop``; sends "warm" after ``n_warm`` requests,
    then at the end (finish time, latency, error) for every request."""
    from uva_jax.serving.client import WebsocketClientPolicy

    rng = np.random.default_rng(1)
    records: list[tuple[float, float]] = []
    error = None
    try:
        with WebsocketClientPolicy("127.0.0.1", port, api_key=api_key, timeout=30) as client:
            while not stop.is_set():
                obs = make_obs(rng, 3.0)
                t0 = time.monotonic()
                out = client.infer(obs)["actions"]
                t1 = time.monotonic()
                np.testing.assert_array_equal(out, expected_actions(obs["image"], obs["state"]))
                records.append((t1, t1 - t0))
                if len(records) == n_warm:
                    conn.send("warm")
                time.sleep(0.005)
    except BaseException as e:  # noqa: BLE001
        error = f"{type(e).__name__}: {e}"
        if len(records) < n_warm:
            conn.send("warm")
    conn.send((records, error))


class ServerProcess:
    """A :func:`server_main` process; ``stats()`` asks it for ``PolicyServer.stats()``."""

    def __init__(self, ctx, kw: dict) -> None:
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=server_main, args=(child, kw), daemon=True)
        self.proc.start()
        if not self._conn.poll(60):
            raise TimeoutError("server process did not start")
        self.port = self._conn.recv()
        self._lock = threading.Lock()

    def stats(self) -> dict:
        with self._lock:
            self._conn.send("stats")
            return self._conn.recv()

    def rss_mb(self) -> float:
        with open(f"/proc/{self.proc.pid}/statm") as f:
            return int(f.read().split()[1]) * PAGE / 2**20

    def stop(self) -> None:
        with self._lock:
            self._conn.send("stop")
            self._conn.poll(30) and self._conn.recv()
        self.proc.join(30)


class ClientProcess:
    def __init__(self, ctx, port: int, api_key: str | None, n_warm: int = 20) -> None:
        self._conn, child = ctx.Pipe()
        self._stop = ctx.Event()
        self.proc = ctx.Process(target=client_main, args=(child, port, api_key, self._stop, n_warm), daemon=True)
        self.proc.start()
        if not self._conn.poll(60):
            raise TimeoutError("client process did not warm up")
        self._conn.recv()

    def finish(self) -> list[tuple[float, float]]:
        self._stop.set()
        records, error = self._conn.recv()
        self.proc.join(30)
        if error:
            raise RuntimeError(f"well-behaved client failed: {error}")
        return records


class RssSampler:
    """Peak of ``read()`` sampled every 10 ms in a thread."""

    def __init__(self, read) -> None:
        self._read = read
        self.peak = read()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            self.peak = max(self.peak, self._read())

    def stop(self) -> float:
        self._stop.set()
        self._t.join()
        return self.peak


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


def raw_connect(port: int, rcvbuf: int | None = None) -> socket.socket:
    """Open a websocket by hand (handshake read, nothing else ever read unless the caller does)."""
    sock = socket.socket()
    if rcvbuf:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(1)
        if not chunk:
            raise ConnectionError(f"handshake failed: {head!r}")
        head += chunk
    if not head.startswith(b"HTTP/1.1 101"):
        raise ConnectionError(f"handshake refused: {head!r}")
    return sock


def read_frame(f) -> bytes:
    """The payload of one (unmasked, unfragmented) server frame."""
    head = f.read(2)
    n = head[1] & 0x7F
    if n == 126:
        n = struct.unpack("!H", f.read(2))[0]
    elif n == 127:
        n = struct.unpack("!Q", f.read(8))[0]
    return f.read(n)


def _request_reply(sock_file, sock, frame: bytes) -> bytes:
    sock.sendall(frame)
    return read_frame(sock_file)


def _open(port: int):
    sock = raw_connect(port)
    f = sock.makefile("rb")
    read_frame(f)  # the metadata
    return sock, f


# ----------------------------------------------------------------------------------------------- attack frames


def malformed_frames(rng: np.random.Generator) -> list[tuple[bytes, str]]:
    """The server tests' 17 malformed kinds, less the text frame: (binary frame, expected error type or "")."""
    good = make_obs(rng)
    packed = msgpack_numpy.packb(good)
    img_desc = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
    return [
        (rng.bytes(int(rng.integers(1, 300))), ""),  # random bytes: any refusal kind
        (packed[: int(rng.integers(1, len(packed) - 1))], ""),  # truncated msgpack
        (packed + b"\x01", "MalformedMessage"),  # trailing data
        (msgpack_numpy.packb([1, 2, 3]), "InvalidMessage"),
        (msgpack_numpy.packb(42), "InvalidMessage"),
        (msgpack_numpy.packb({}), "MissingKey"),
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


def stall_frames() -> list[bytes]:
    """The issue's heavy frames; each took the old server's event loop 0.1-1 s on a 2-core CPU."""
    return [
        msgpack.packb({f"k{i}": i for i in range(400_000)}),
        msgpack.packb({"image": np.zeros((60, 96, 96, 3), np.uint8).tolist(), "state": [0.0, 0.0]}),
        msgpack.packb({"image": list(range(2_000_000)), "state": [0.0, 0.0]}),
    ]


# ----------------------------------------------------------------------------------------------- attacks


def attack_malformed(srv, rounds):
    sock, f = _open(srv.port)
    rng, n, wrong = np.random.default_rng(0), 0, 0
    for _ in range(rounds * 20):
        for frame, want in malformed_frames(rng):
            reply = _request_reply(f, sock, ws_frame(frame))
            n += 1
            wrong += not (reply.split(b":")[0] and (not want or reply.startswith(want.encode())))
    sock.close()
    return n, wrong


def attack_stall(srv, rounds):
    frames = [ws_frame(fr) for fr in stall_frames()]
    sock, f = _open(srv.port)
    n = wrong = 0
    for _ in range(rounds):
        for fr in frames:
            n += 1
            wrong += not _request_reply(f, sock, fr).startswith(b"RequestTooComplex")
    sock.close()
    return n, wrong


def attack_long_errors(srv, rounds):
    desc = {b"__ndarray__": True, b"data": b"", b"dtype": "<" + "f" * 3000, b"shape": [0]}
    many = {f"{'k' * 3000}{i}": 0 for i in range(60)}
    sock, f = _open(srv.port)
    n = wrong = 0
    for _ in range(rounds):
        for obs in ({"image": desc, "state": [0.0, 0.0]}, many):
            n += 1
            wrong += len(_request_reply(f, sock, ws_frame(msgpack.packb(obs)))) > 1100
    sock.close()
    return n, wrong


def attack_dtypes(srv, rounds):
    sock, f = _open(srv.port)
    obs = make_obs(np.random.default_rng(0))
    n = wrong = 0
    for _ in range(rounds):
        for dt in (np.uint16, np.uint32, np.uint64, np.bool_, np.int64, np.float32):
            n += 1
            frame = ws_frame(msgpack_numpy.packb({**obs, "image": obs["image"].astype(dt)}))
            wrong += not _request_reply(f, sock, frame).startswith(b"InvalidDtype")
    sock.close()
    return n, wrong


def _until_closed_slow(srv, rounds, payload: bytes):
    """Connections that send ``payload`` and never read, each until the server closes it for not reading."""
    n = wrong = 0
    for _ in range(max(1, rounds // 10)):
        before = srv.stats()["closed_slow"]
        sock = raw_connect(srv.port, rcvbuf=4096)
        sock.settimeout(0.2)
        deadline = time.monotonic() + 20
        while srv.stats()["closed_slow"] == before and time.monotonic() < deadline:
            try:
                sock.sendall(payload)
            except OSError:
                time.sleep(0.05)
        sock.close()
        n += 1
        wrong += srv.stats()["closed_slow"] == before
    return n, wrong


def attack_non_reading(srv, rounds):
    return _until_closed_slow(srv, rounds, ws_frame(msgpack_numpy.packb(make_obs(np.random.default_rng(0), 1.0))))


def attack_ping_flood(srv, rounds):
    return _until_closed_slow(srv, rounds, ws_frame(b"p" * 125, opcode=0x9) * 1000)


def attack_auth(srv, rounds):
    n = wrong = 0
    cases = [((), 401), (("Api-Key k",), 101), (("Api-Key k", "Api-Key k"), 401), (("Api-Key x", "Api-Key k"), 401)]
    for _ in range(rounds):
        for auth, want in cases:
            conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=5)
            conn.putrequest("GET", "/")
            for k, v in [("Upgrade", "websocket"), ("Connection", "Upgrade"), ("Sec-WebSocket-Version", "13")]:
                conn.putheader(k, v)
            conn.putheader("Sec-WebSocket-Key", base64.b64encode(os.urandom(16)).decode())
            for a in auth:
                conn.putheader("Authorization", a)
            conn.endheaders()
            n += 1
            wrong += conn.getresponse().status != want
            conn.close()
    return n, wrong


ATTACKS = {
    "malformed frames (17 kinds, fuzzed)": (attack_malformed, {}),
    "heavy structure: 400k-key map, 60x96x96x3 nested lists, 2M-int list": (attack_stall, {}),
    "long error echoes (3000-char dtype, 60 x 3000-char keys)": (attack_long_errors, {}),
    "pixel dtypes uint16/32/64, bool, int64, float32": (attack_dtypes, {}),
    "client that never reads (256 KiB replies)": (attack_non_reading, {"send_timeout_s": 2.0}),
    "ping flood, pongs never read": (attack_ping_flood, {}),
    "auth probes (none, duplicate, wrong + right)": (attack_auth, {"api_key": "k"}),
}


def _ms(xs: list[float], fn) -> str:
    return f"{fn(xs) * 1e3:.1f}" if xs else "n/a"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--baseline-s", type=float, default=2.0, help="good-client baseline before each attack")
    args = p.parse_args()
    ctx = mp.get_context("spawn")
    print(
        "| attack | requests / connections | crashes | wrong answers | good client p50 / worst (ms) "
        "| server RSS baseline -> peak (MB) |"
    )
    print("|---|---|---|---|---|---|")
    for name, (fn, kw) in ATTACKS.items():
        srv = ServerProcess(ctx, kw)
        good = ClientProcess(ctx, srv.port, kw.get("api_key"))
        sampler = RssSampler(srv.rss_mb)
        b0 = time.monotonic()
        time.sleep(args.baseline_s)
        b1 = time.monotonic()
        base_rss = sampler.stop()
        sampler = RssSampler(srv.rss_mb)
        t0 = time.monotonic()
        crashed = 0
        try:
            n, wrong = fn(srv, args.rounds)
        except Exception as e:  # noqa: BLE001
            n, wrong, crashed = 0, 0, 1
            print(f"<!-- {name}: {type(e).__name__}: {e} -->")
        t1 = time.monotonic()
        peak = sampler.stop()
        records = good.finish()
        crashed |= not srv.proc.is_alive()
        if not crashed:
            socket.create_connection(("127.0.0.1", srv.port), timeout=5).close()
        srv.stop()
        base = [lat for t, lat in records if b0 <= t <= b1]
        during = [lat for t, lat in records if t0 <= t <= t1]
        print(
            f"| {name} | {n} | {crashed} | {wrong} | {_ms(base, statistics.median)} -> "
            f"{_ms(during, statistics.median)} / {_ms(during, max)} | {base_rss:.0f} -> {peak:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()

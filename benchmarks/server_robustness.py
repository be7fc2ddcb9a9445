"""Attack the policy server (issue 26) beside a well-behaved client; print the robustness table of docs/RESULTS.md.

    PYTHONPATH=. python benchmarks/server_robustness.py [--rounds 20]

The server runs in this process with the numpy stand-in policy of the server tests (``tests/test_serving_server.py``:
8x8x3 uint8 image + float32 state, the checked input spec) and a 256 KiB extra reply field for the non-reading
client. The well-behaved client sends one request after another the whole time; "worst latency" is its slowest
request while that attack ran, "peak RSS" the process's resident memory sampled every 10 ms.
"""

from __future__ import annotations

import argparse
import base64
import http.client
import os
import socket
import statistics
import threading
import time

import msgpack
import numpy as np

from tests.test_serving_hostile import BigReplyPolicy, GoodClient, _read_frame, _stall_frames, raw_connect, ws_frame
from tests.test_serving_server import _malformed_frames, make_obs
from uva_jax.serving import msgpack_numpy
from uva_jax.serving.server import PolicyServer


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class RssSampler:
    def __init__(self) -> None:
        self.peak = rss_mb()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            self.peak = max(self.peak, rss_mb())

    def stop(self) -> float:
        self._stop.set()
        self._t.join()
        return self.peak


def _request_reply(sock_file, sock, frame: bytes) -> bytes:
    sock.sendall(frame)
    return _read_frame(sock_file)


def attack_malformed(srv, rounds):
    sock = raw_connect(srv.port)
    f = sock.makefile("rb")
    _read_frame(f)
    rng, n, wrong = np.random.default_rng(0), 0, 0
    for _ in range(rounds * 20):
        for frame, want in _malformed_frames(rng):
            if isinstance(frame, str):
                continue  # a text frame: covered by the tests
            reply = _request_reply(f, sock, ws_frame(frame))
            n += 1
            wrong += not (reply.split(b":")[0] and (not want or reply.startswith(want.encode())))
    sock.close()
    return n, wrong


def attack_stall(srv, rounds):
    frames = [ws_frame(fr) for fr in _stall_frames().values()]
    sock = raw_connect(srv.port)
    f = sock.makefile("rb")
    _read_frame(f)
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
    sock = raw_connect(srv.port)
    f = sock.makefile("rb")
    _read_frame(f)
    n = wrong = 0
    for _ in range(rounds):
        for obs in ({"image": desc, "state": [0.0, 0.0]}, many):
            n += 1
            wrong += len(_request_reply(f, sock, ws_frame(msgpack.packb(obs)))) > 1100
    sock.close()
    return n, wrong


def attack_dtypes(srv, rounds):
    sock = raw_connect(srv.port)
    f = sock.makefile("rb")
    _read_frame(f)
    obs = make_obs(np.random.default_rng(0))
    n = wrong = 0
    for _ in range(rounds):
        for dt in (np.uint16, np.uint32, np.uint64, np.bool_, np.int64, np.float32):
            n += 1
            frame = ws_frame(msgpack_numpy.packb({**obs, "image": obs["image"].astype(dt)}))
            wrong += not _request_reply(f, sock, frame).startswith(b"InvalidDtype")
    sock.close()
    return n, wrong


def attack_non_reading(srv, rounds):
    n = wrong = 0
    for _ in range(max(1, rounds // 10)):
        before = srv.stats()["closed_slow"]
        sock = raw_connect(srv.port, rcvbuf=4096)
        sock.settimeout(0.2)
        req = ws_frame(msgpack_numpy.packb(make_obs(np.random.default_rng(0), 1.0)))
        deadline = time.perf_counter() + 20
        while srv.stats()["closed_slow"] == before and time.perf_counter() < deadline:
            try:
                sock.sendall(req)
            except OSError:
                time.sleep(0.05)
        sock.close()
        n += 1
        wrong += srv.stats()["closed_slow"] == before
    return n, wrong


def attack_ping_flood(srv, rounds):
    n = wrong = 0
    pings = ws_frame(b"p" * 125, opcode=0x9) * 1000
    for _ in range(max(1, rounds // 10)):
        before = srv.stats()["closed_slow"]
        sock = raw_connect(srv.port, rcvbuf=4096)
        sock.settimeout(0.2)
        deadline = time.perf_counter() + 20
        while srv.stats()["closed_slow"] == before and time.perf_counter() < deadline:
            try:
                sock.sendall(pings)
            except OSError:
                time.sleep(0.05)
        sock.close()
        n += 1
        wrong += srv.stats()["closed_slow"] == before
    return n, wrong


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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--rounds", type=int, default=20)
    args = p.parse_args()
    print(
        "| attack | requests / connections | crashes | wrong answers | good client p50 / worst (ms) | peak RSS (MB) |"
    )
    print("|---|---|---|---|---|---|")
    for name, (fn, kw) in ATTACKS.items():
        srv = PolicyServer(BigReplyPolicy(), host="127.0.0.1", port=0, **kw).start()
        port = srv.port
        if "api_key" in kw:  # the good client needs the key: measure it unauthenticated on a twin server
            twin = PolicyServer(BigReplyPolicy(), host="127.0.0.1", port=0).start()
            port = twin.port
        good = GoodClient(port)
        good.wait_for(20)
        base = statistics.median(lat for _, lat in good.latencies[-20:])
        sampler = RssSampler()
        t0 = time.perf_counter()
        crashed = 0
        try:
            n, wrong = fn(srv, args.rounds)
        except Exception as e:  # noqa: BLE001
            n, wrong, crashed = 0, 0, 1
            print(f"<!-- {name}: {type(e).__name__}: {e} -->")
        t1 = time.perf_counter()
        peak = sampler.stop()
        during = good.window(t0, t1) or [float("nan")]
        good.stop()
        healthy = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        healthy.close()
        srv.stop()
        if "api_key" in kw:
            twin.stop()
        print(
            f"| {name} | {n} | {crashed} | {wrong} | {base * 1e3:.1f} -> {statistics.median(during) * 1e3:.1f} / "
            f"{max(during) * 1e3:.1f} | {peak:.0f} |"
        )


if __name__ == "__main__":
    main()

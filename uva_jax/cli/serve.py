"""``uva-serve --export DIR [--port 8000]`` (or ``--checkpoint DIR``): serve a policy over openpi's websocket protocol.

Concurrent clients' requests are batched (``--max-batch``, ``--max-wait-ms``); batches are padded to powers of two so a
jitted policy compiles at most log2(max_batch)+1 programs (``--no-pad`` to turn off; ``--warmup`` compiles them
before listening). ``GET /healthz`` answers 200 OK. Connect with :class:`uva_jax.serving.client.WebsocketClientPolicy`
or openpi's ``openpi_client.websocket_client_policy.WebsocketClientPolicy``.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from uva_jax.cli.common import ArgumentParser, cli_path, run
from uva_jax.serving.server import (
    DEFAULT_MAX_FRAME_BYTES,
    DEFAULT_MAX_UNSENT_BYTES,
    DEFAULT_SEND_TIMEOUT_S,
    PolicyServer,
    check_api_key,
    power_of_two_sizes,
    spec_from_metadata,
)

logger = logging.getLogger("uva_jax.serve")


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="uva-serve", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--export", metavar="DIR", type=cli_path, help="export directory (uva-export / serving.export)")
    src.add_argument(
        "--checkpoint", metavar="DIR", type=cli_path, help="training checkpoint directory (in-process Policy)"
    )
    p.add_argument("--host", default="0.0.0.0", help="bind address (default 0.0.0.0)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 = any free port)")
    p.add_argument("--max-batch", type=int, default=16, help="most requests per inference call (default 16)")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="how long a request waits for a batch (default 5)")
    p.add_argument(
        "--max-frame-mb",
        type=float,
        default=DEFAULT_MAX_FRAME_BYTES / 2**20,
        help="largest request in MiB (64; 0 = no limit, as openpi's server)",
    )
    p.add_argument("--no-pad", action="store_true", help="do not pad batches to powers of two")
    p.add_argument("--warmup", action="store_true", help="run (compile) every padded batch size before listening")
    p.add_argument("--seed", type=int, default=None, help="base seed (batch k uses seed+k); default: random")
    p.add_argument(
        "--msgpack-errors",
        action="store_true",
        help="send errors as msgpack {error, error_type} maps instead of text frames (openpi's client raises on text)",
    )
    p.add_argument("--text-errors", action="store_true", help=argparse.SUPPRESS)  # the default since 2026-12-18
    p.add_argument(
        "--api-key",
        default=None,
        type=_api_key,
        help="require 'Authorization: Api-Key KEY' from clients (non-empty, no surrounding whitespace)",
    )
    p.add_argument(
        "--max-unsent-mb",
        type=float,
        default=DEFAULT_MAX_UNSENT_BYTES / 2**20,
        help="close a connection with more unread reply bytes buffered than this, in MiB (default 4)",
    )
    p.add_argument(
        "--send-timeout-s",
        type=float,
        default=DEFAULT_SEND_TIMEOUT_S,
        help="close a connection whose client does not read a reply within this (default 10; 0 = never)",
    )
    p.add_argument(
        "--rtc-delay",
        type=int,
        default=None,
        metavar="D",
        help="real-time chunking for an inference delay of D control steps (with --checkpoint): requests then carry\n"
        "'action_prefix' (P, act_dim), the previous chunk's actions for this chunk's first P steps, and the\n"
        "reply's first D actions equal it (uva_jax.serving.rtc); default: the plain policy",
    )
    p.add_argument(
        "--rtc-width", type=int, default=2, metavar="W", help="with --rtc-delay: actions softly pulled to the prefix"
    )
    p.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    return p


def _api_key(value: str) -> str:
    try:
        return check_api_key(value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


class _InferAsBatch:
    """Adapts a policy with only ``infer(obs, key=None)`` (batched in -> batched out) to ``infer_batch``."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.metadata = getattr(policy, "metadata", None) or {}

    def infer_batch(self, obs: dict, seed: int | None = None) -> dict:
        return self.policy.infer(obs, key=seed)


def load_policy(args: argparse.Namespace) -> Any:
    if getattr(args, "rtc_delay", None) is not None and args.export:
        raise ValueError("--rtc-delay needs --checkpoint (an export holds the plain sampling program only)")
    if args.export:
        from uva_jax.serving.exported import load_export

        policy = load_export(args.export)
    else:
        from uva_jax.serving.policy import Policy

        policy = Policy.from_checkpoint(args.checkpoint)
    if getattr(args, "rtc_delay", None) is not None:
        from uva_jax.serving.rtc import RTCPolicy

        policy = RTCPolicy(policy, delay=args.rtc_delay, width=args.rtc_width)
    return policy if hasattr(policy, "infer_batch") else _InferAsBatch(policy)


def _example_from_metadata(metadata: Mapping[str, Any], spec: Mapping[str, Any] | None) -> dict | None:
    """One zero observation for warm-up: a dim with allowed sizes takes the first, a free dim (the history length)
    ``metadata["n_obs_steps"]``."""
    if not spec:
        return None
    fill = metadata.get("n_obs_steps")
    out = {}
    for name, (shape, dtype) in spec.items():
        dims = []
        for d in shape:
            if d is None and not isinstance(fill, int):
                return None
            dims.append(fill if d is None else d[0] if isinstance(d, tuple) else d)
        out[name] = np.zeros(tuple(dims), dtype)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run("uva-serve", lambda: _serve_cmd(args))


def _serve_cmd(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("websockets").setLevel(logging.WARNING)
    policy = load_policy(args)
    metadata = dict(getattr(policy, "metadata", None) or {})
    spec = getattr(policy, "input_spec", None) or spec_from_metadata(metadata)
    server = PolicyServer(
        policy,
        host=args.host,
        port=args.port,
        metadata=metadata,
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        max_frame_bytes=int(args.max_frame_mb * 2**20) if args.max_frame_mb > 0 else None,
        batch_sizes=None if args.no_pad else power_of_two_sizes(args.max_batch),
        api_key=args.api_key,
        seed=args.seed,
        input_spec=spec,
        text_errors=not args.msgpack_errors,
        max_unsent_bytes=max(1, int(args.max_unsent_mb * 2**20)),
        send_timeout_s=args.send_timeout_s if args.send_timeout_s > 0 else None,
    )
    if args.warmup:
        server.warmup(example=_example_from_metadata(metadata, server.input_spec))

    async def _serve() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, server.stop)
            except (NotImplementedError, RuntimeError):  # not the main thread / not supported
                pass
        await server.run()

    try:
        asyncio.run(_serve())
    except KeyboardInterrupt:
        pass
    logger.info("stopped; %s", server.stats())
    return 0


if __name__ == "__main__":
    sys.exit(main())

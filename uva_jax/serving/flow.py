"""Per-connection output bounds of the policy server: a client that stops reading cannot pin memory.

websockets' ``send`` waits for the transport's buffer to drain below its high-water mark, so a client that never
reads its replies blocks that wait -- and websockets' own keepalive ping, which waits the same way, never fires.
:class:`ConnectionGuard` adds the two missing bounds:

* a reply not taken by the client within ``send_timeout_s`` closes (aborts) that connection;
* every write to a connection (replies, and the pongs websockets writes, without waiting, for each ping received)
  is followed by a check of its unsent bytes (the asyncio transport's write buffer): a connection above
  ``max_unsent_bytes`` plus the size of the reply being sent is aborted (e.g. a flood of pings whose pongs are
  never read). Connections are made by :meth:`ConnectionGuard.connection_class`; a watchdog task re-checks them
  every ``check_every_s``;
* a connection sending more than ``max_pings_per_s`` pings in a second is aborted (each costs the event loop a
  Python-level frame parse and a pong, so a flood of them would slow every other client).

Aborting drops the buffered bytes at once (a clean close would first wait for them to be sent).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

import websockets.asyncio.server as ws_server
from websockets.frames import Opcode

__all__ = ["ConnectionGuard", "SlowClient"]

logger = logging.getLogger(__name__)


class SlowClient(ConnectionError):
    """The connection was closed because its client did not take its replies."""


def unsent_bytes(ws: Any) -> int:
    """Bytes written to ``ws`` but not yet taken by the kernel (0 once closed)."""
    transport = getattr(ws, "transport", None)
    if transport is None:
        return 0
    try:
        return int(transport.get_write_buffer_size())
    except (AttributeError, RuntimeError):
        return 0


class ConnectionGuard:
    """Sends with a timeout and watches every registered connection's unsent bytes (one per server)."""

    def __init__(
        self,
        max_unsent_bytes: int,
        send_timeout_s: float | None,
        check_every_s: float = 0.05,
        max_pings_per_s: int = 50,
    ) -> None:
        if max_unsent_bytes < 1:
            raise ValueError(f"max_unsent_bytes must be >= 1, got {max_unsent_bytes}")
        if send_timeout_s is not None and send_timeout_s <= 0:
            raise ValueError(f"send_timeout_s must be > 0 (or None), got {send_timeout_s}")
        self.max_unsent_bytes = int(max_unsent_bytes)
        self.send_timeout_s = send_timeout_s
        self.check_every_s = float(check_every_s)
        self.peak_unsent_bytes = 0  # the most one connection had buffered, seen by the watchdog or after a send
        self.closed_slow = 0  # connections aborted for not reading
        self._sending: dict[Any, int] = {}  # connection -> size of the reply being sent (0 when idle)
        self.max_pings_per_s = int(max_pings_per_s)
        self._pings: dict[Any, tuple[float, int]] = {}  # connection -> (window start, pings in it)

    def ping(self, ws: Any) -> None:
        """Count a received ping; abort ``ws`` past ``max_pings_per_s``."""
        now = time.monotonic()
        start, n = self._pings.get(ws, (now, 0))
        if now - start > 1.0:
            start, n = now, 0
        self._pings[ws] = (start, n + 1)
        if n + 1 > self.max_pings_per_s:
            self.abort(ws, f"more than {self.max_pings_per_s} pings in a second")

    def add(self, ws: Any) -> None:
        self._sending[ws] = 0

    def discard(self, ws: Any) -> None:
        self._sending.pop(ws, None)
        self._pings.pop(ws, None)

    def total_unsent(self) -> int:
        return sum(unsent_bytes(ws) for ws in list(self._sending))

    def _note(self, ws: Any) -> int:
        n = unsent_bytes(ws)
        self.peak_unsent_bytes = max(self.peak_unsent_bytes, n)
        return n

    def abort(self, ws: Any, reason: str) -> None:
        transport = getattr(ws, "transport", None)
        if transport is None or (transport.is_closing() and not unsent_bytes(ws)):
            return
        self.closed_slow += 1
        logger.warning("closing connection from %s: %s", getattr(ws, "remote_address", "?"), reason)
        transport.abort()

    def check(self, ws: Any) -> None:
        """Abort ``ws`` when its unsent bytes exceed the bound."""
        n = self._note(ws)
        if n > self.max_unsent_bytes + self._sending.get(ws, 0):
            self.abort(ws, f"{n} bytes unsent (limit {self.max_unsent_bytes} + the reply in flight)")

    def connection_class(self) -> type[ws_server.ServerConnection]:
        """A ``ServerConnection`` subclass (``create_connection=`` of ``serve``) that checks after every write."""
        guard = self

        class GuardedConnection(ws_server.ServerConnection):
            def send_data(self) -> None:
                super().send_data()
                guard.check(self)

            def process_event(self, event: Any) -> None:
                if getattr(event, "opcode", None) is Opcode.PING:
                    guard.ping(self)
                    if self.transport.is_closing():
                        return
                super().process_event(event)

        return GuardedConnection

    async def send(self, ws: Any, data: bytes | str) -> None:
        """``ws.send(data)``, aborting the connection (and raising :class:`SlowClient`) when the client does not
        take it within ``send_timeout_s``."""
        self._sending[ws] = len(data)
        try:
            async with asyncio.timeout(self.send_timeout_s):
                await ws.send(data)
        except TimeoutError:
            self.abort(ws, f"reply not read within {self.send_timeout_s:g} s ({self._note(ws)} bytes unsent)")
            raise SlowClient("client did not read its reply") from None
        finally:
            if ws in self._sending:
                self._sending[ws] = 0
            self._note(ws)

    async def watch(self) -> None:
        """Run until cancelled: abort connections over the unsent-bytes bound."""
        while True:
            await asyncio.sleep(self.check_every_s)
            for ws in list(self._sending):
                with contextlib.suppress(Exception):
                    self.check(ws)

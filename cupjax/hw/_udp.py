"""A non-blocking UDP receive queue shared by the drivers and the loopback fakes."""

from __future__ import annotations

import select
import socket
import time
from collections import deque


class DatagramQueue:
    """Buffers every datagram waiting on a non-blocking socket as ``(bytes, addr, t_rx)``.

    ``t_rx`` is ``time.monotonic()`` at reception (s).
    """

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.items: deque[tuple[bytes, tuple, float]] = deque()

    def drain(self) -> None:
        """Move every waiting datagram from the socket into the queue (never blocks)."""
        while True:
            try:
                buf, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # closed socket, ICMP port-unreachable echoes, ...
                return
            self.items.append((buf, addr, time.monotonic()))

    def wait(self, n: int, timeout: float = 0.5) -> int:
        """Block until ``n`` datagrams are queued or ``timeout`` (s) passed; returns how many are.

        Only lock-step (simulated-clock) rigs call this, so that tests never depend
        on loopback scheduling; the real-time loop never blocks on a socket.
        """
        deadline = time.monotonic() + timeout
        self.drain()
        while len(self.items) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                select.select([self.sock], [], [], left)
            except (OSError, ValueError):
                break
            self.drain()
        return len(self.items)

    def pop_all(self) -> list[tuple[bytes, tuple, float]]:
        """Drain the socket, then hand over and clear everything queued (oldest first)."""
        self.drain()
        out = list(self.items)
        self.items.clear()
        return out


def seq_delta(new: int, old: int) -> int:
    """Signed difference of two uint32 sequence numbers (wrap-around aware)."""
    d = (new - old) & 0xFFFFFFFF
    return d - 2**32 if d >= 2**31 else d


class SequenceTracker:
    """Newest-wins sequence accounting into a :class:`~cupjax.types.LinkCounters`.

    A message is accepted only if its sequence number is newer than the last
    accepted one; gaps count as ``lost``, equal numbers as ``duplicate``, older ones
    as ``out_of_order`` (a late message therefore counts as lost *and* out of order).
    """

    def __init__(self, counters) -> None:
        self.c = counters
        self.last: int | None = None

    def accept(self, seq: int, stale: bool = False) -> bool:
        """Account for ``seq``; True if it is the new newest.  ``stale``: newer but to be dropped."""
        if self.last is not None:
            d = seq_delta(seq, self.last)
            if d == 0:
                self.c.duplicate += 1
                return False
            if d < 0:
                self.c.out_of_order += 1
                return False
            if stale:
                self.c.extra["stale"] = self.c.extra.get("stale", 0) + 1
                return False
            self.c.lost += d - 1
        self.c.received += 1
        self.last = seq
        return True

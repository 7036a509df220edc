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

    Re-synchronisation (a peer that restarted its sequence): ``resync_after``
    consecutive older messages that are themselves in order (each exactly one after the
    previous) are a new sequence, not late messages; the tracker then adopts it
    (``extra["resync"]`` += 1; the loop sees the sample's ``seq`` go back and treats that
    cycle as ``link_resync``).  A single late or reordered datagram never does this.  Only
    datagrams from the configured peer reach the tracker (the drivers drop the others).
    """

    def __init__(self, counters, resync_after: int = 5) -> None:
        self.c = counters
        self.c.extra.setdefault("resync", 0)
        self.last: int | None = None
        self.resync_after = int(resync_after)
        self._behind_last: int | None = None
        self._behind_run = 0

    def accept(self, seq: int, stale: bool = False) -> bool:
        """Account for ``seq``; True if it is the new newest.  ``stale``: newer but to be dropped."""
        if self.last is not None:
            d = seq_delta(seq, self.last)
            if d == 0:
                self.c.duplicate += 1
                return False
            if d < 0:
                if self._behind_last is not None and seq_delta(seq, self._behind_last) == 1:
                    self._behind_run += 1
                else:
                    self._behind_run = 1
                self._behind_last = seq
                if self.resync_after > 0 and self._behind_run >= self.resync_after:
                    self.c.extra["resync"] = self.c.extra.get("resync", 0) + 1
                    self.c.received += 1
                    self.last = seq
                    self._behind_last, self._behind_run = None, 0
                    return True
                self.c.out_of_order += 1
                return False
            self._behind_last, self._behind_run = None, 0
            if stale:
                self.c.extra["stale"] = self.c.extra.get("stale", 0) + 1
                return False
            self.c.lost += d - 1
        self.c.received += 1
        self.last = seq
        return True


def resolve_ipv4(host: str, what: str) -> str:
    """The dotted IPv4 address of ``host`` (a name or an address); ValueError naming ``what``."""
    try:
        return socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except (OSError, IndexError, UnicodeError) as e:
        raise ValueError(f"{what} {host!r} is not a resolvable IPv4 address or host name ({e})") from None


def local_address_towards(peer_ip: str) -> str:
    """The local interface address the kernel routes ``peer_ip`` through (no packet is sent)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.connect((peer_ip, 9))
        return s.getsockname()[0]
    except OSError:
        return "0.0.0.0"
    finally:
        s.close()


def count_foreign(counters, addr) -> None:
    """One datagram from an address that is not the configured peer: dropped and counted."""
    counters.extra["foreign"] = counters.extra.get("foreign", 0) + 1
    counters.extra["foreign_last"] = f"{addr[0]}:{addr[1]}"

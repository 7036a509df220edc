"""ABB EGM link: Externally Guided Motion, protobuf messages over UDP (~250 Hz).

Wire format (ABB "Externally Guided Motion" application manual; the messages are
the ``abb.egm`` protobuf schema compiled in ``abb_robot_client._egm_protobuf.egm_pb2``):

* robot → host, ``EgmRobot`` every EGM cycle (4 ms), sent by the robot controller
  to the UDP port configured in its ``UDPUC`` device (the host listens):

  - ``header.seqno`` (uint32, +1 per message), ``header.tm`` (uint32, ms),
    ``header.mtype`` = ``MSGTYPE_DATA``;
  - ``feedBack.cartesian.pos`` ``{x, y, z}`` in **mm**, ``feedBack.cartesian.orient``
    ``{u0, u1, u2, u3}`` unit quaternion w-first (of the tool in the work object
    chosen by ``EGMActPose``; here: the flange in the world frame);
  - ``motorState.state`` (``MOTORS_ON`` / ``MOTORS_OFF``), ``rapidExecState.state``
    (``RAPID_RUNNING`` / ``RAPID_STOPPED``), optionally ``planned``, ``mciState``.

* host → robot, ``EgmSensor`` sent back to the address the feedback came from:
  ``header.seqno`` (host counter), ``header.tm`` (ms), ``header.mtype`` =
  ``MSGTYPE_CORRECTION``, ``planned.cartesian.pos`` (mm) and ``.orient`` (w-first).

Only pose references are sent.  mm ↔ m happens here and nowhere else.

Why not ``abb_robot_client.egm.EGM`` itself: it reads one datagram per call (the
loop wants the newest of all waiting ones), lets a malformed datagram raise out of
``ParseFromString``, and does not expose sequence accounting; this module keeps its
protobuf messages and adds that, in a small socket wrapper the loopback fake can
also use (:func:`encode_feedback`, :func:`decode_reference`).
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

import numpy as np

from cupjax.hw._udp import DatagramQueue, SequenceTracker, count_foreign, local_address_towards, resolve_ipv4, seq_delta
from cupjax.types import LinkCounters, RobotState

__all__ = [
    "EGM_DEFAULT_PORT",
    "egm_pb2",
    "EgmFeedback",
    "EgmReference",
    "encode_feedback",
    "decode_feedback",
    "encode_reference",
    "decode_reference",
    "EGMRobot",
]

EGM_DEFAULT_PORT = 6510
_MM = 1000.0


def _pb2():
    try:
        from abb_robot_client._egm_protobuf import egm_pb2 as pb
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "cupjax.hw.egm needs the 'abb-robot-client' package (pip install 'cupjax[hw]')"
        ) from e
    return pb


egm_pb2 = _pb2()


@dataclass(frozen=True)
class EgmFeedback:
    """Decoded ``EgmRobot`` message in SI: position (m), w-first quaternion, ms stamp."""

    seq: int
    tm_ms: int
    pose_p: np.ndarray
    pose_q: np.ndarray
    motors_on: bool
    rapid_running: bool


@dataclass(frozen=True)
class EgmReference:
    """Decoded ``EgmSensor`` pose reference in SI."""

    seq: int
    tm_ms: int
    pose_p: np.ndarray
    pose_q: np.ndarray


def _set_pose(c, pose_p, pose_q) -> None:
    """Fill an ``EgmPose``: position m → mm, quaternion w-first (u0 = w)."""
    c.pos.x, c.pos.y, c.pos.z = (float(v) * _MM for v in pose_p)
    c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3 = (float(v) for v in pose_q)


def _get_pose(c) -> tuple[np.ndarray, np.ndarray]:
    """Read an ``EgmPose``: position mm → m, quaternion w-first."""
    return (np.array([c.pos.x, c.pos.y, c.pos.z]) / _MM,
            np.array([c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3]))


def encode_feedback(seq: int, tm_ms: int, pose_p, pose_q, *, motors_on: bool = True,
                    rapid_running: bool = True) -> bytes:
    """Serialize an ``EgmRobot`` feedback message (pose in m in, mm on the wire)."""
    m = egm_pb2.EgmRobot()
    m.header.seqno = int(seq) & 0xFFFFFFFF
    m.header.tm = int(tm_ms) & 0xFFFFFFFF
    m.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
    _set_pose(m.feedBack.cartesian, pose_p, pose_q)
    m.motorState.state = egm_pb2.EgmMotorState.MOTORS_ON if motors_on else egm_pb2.EgmMotorState.MOTORS_OFF
    m.rapidExecState.state = (egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING if rapid_running
                              else egm_pb2.EgmRapidCtrlExecState.RAPID_STOPPED)
    return m.SerializeToString()


def decode_feedback(buf: bytes) -> EgmFeedback:
    """Parse an ``EgmRobot`` datagram; ValueError if it is malformed or lacks a cartesian pose."""
    m = egm_pb2.EgmRobot()
    try:
        m.ParseFromString(buf)
    except Exception as e:  # google.protobuf.message.DecodeError and friends
        raise ValueError(f"malformed EgmRobot datagram ({len(buf)} bytes): {e}") from e
    if not m.HasField("header") or not m.header.HasField("seqno"):
        raise ValueError("EgmRobot datagram has no header.seqno")
    if not m.HasField("feedBack") or not m.feedBack.HasField("cartesian"):
        raise ValueError("EgmRobot datagram has no feedBack.cartesian pose")
    p, q = _get_pose(m.feedBack.cartesian)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("EgmRobot feedback pose is not finite")
    nq = np.linalg.norm(q)
    if abs(nq - 1.0) > 1e-3:
        raise ValueError(f"EgmRobot feedback quaternion is not unit norm (|q| = {nq:.6g})")
    motors = m.motorState.state == egm_pb2.EgmMotorState.MOTORS_ON
    rapid = m.rapidExecState.state == egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
    return EgmFeedback(m.header.seqno, m.header.tm, p, q / nq, bool(motors), bool(rapid))


def encode_reference(seq: int, tm_ms: int, pose_p, pose_q) -> bytes:
    """Serialize an ``EgmSensor`` pose reference (m in, mm on the wire)."""
    m = egm_pb2.EgmSensor()
    m.header.seqno = int(seq) & 0xFFFFFFFF
    m.header.tm = int(tm_ms) & 0xFFFFFFFF
    m.header.mtype = egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    _set_pose(m.planned.cartesian, pose_p, pose_q)
    return m.SerializeToString()


def decode_reference(buf: bytes) -> EgmReference:
    """Parse an ``EgmSensor`` datagram; ValueError if malformed or without a cartesian reference."""
    m = egm_pb2.EgmSensor()
    try:
        m.ParseFromString(buf)
    except Exception as e:
        raise ValueError(f"malformed EgmSensor datagram ({len(buf)} bytes): {e}") from e
    if not m.HasField("planned") or not m.planned.HasField("cartesian"):
        raise ValueError("EgmSensor datagram has no planned.cartesian reference")
    p, q = _get_pose(m.planned.cartesian)
    return EgmReference(m.header.seqno, m.header.tm, p, q)


class EGMRobot:
    """ABB EGM client implementing :class:`~cupjax.types.Robot` (pose references only).

    port: the local UDP port the robot controller sends to (its ``UDPUC`` remote
        port; 6510 by default, 0 = ephemeral, for tests).
    robot_host: the robot controller's address (IPv4 or name).  Set: only datagrams from
        it are read, and the socket binds to the interface that routes to it.  None:
        the first sender is taken as the robot (and the socket listens on ``bind_host``,
        default all interfaces) — for tests and a trusted network only.
    robot_port: the controller's source UDP port, if known; None = latch the port of the
        first accepted datagram.
    bind_host: local interface to listen on (default: towards ``robot_host``, else 0.0.0.0).

    Peer authentication: datagrams from any other address, or from another port once the
    peer's port is known, are dropped and counted in ``counters.extra["foreign"]``
    (``foreign_last`` names the last sender); commands and :meth:`stop` go to the peer only.
    A genuine restart of the controller's sequence (from the peer) re-synchronises
    (:class:`~cupjax.hw._udp.SequenceTracker`, ``extra["resync"]``).

    :meth:`read` drains all waiting datagrams and returns the newest in-order one;
    duplicates (same ``seqno``), out-of-order (older ``seqno``) and stale (``tm``
    not newer than the last accepted) messages are dropped and counted, gaps in
    ``seqno`` count as lost.  ``RobotState.running`` is motors on **and** RAPID
    running.  :meth:`command` refuses (returns False) before the first feedback,
    while the robot is not running, after :meth:`stop`, or for a non-finite pose.
    """

    def __init__(self, port: int = EGM_DEFAULT_PORT, bind_host: str | None = None, *,
                 robot_host: str | None = None, robot_port: int | None = None) -> None:
        self.robot_ip = None if robot_host is None else resolve_ipv4(robot_host, "robot_host")
        if robot_port is not None and not 0 < int(robot_port) < 65536:
            raise ValueError(f"robot_port must be a UDP port number (1..65535), got {robot_port}")
        self.robot_port = None if robot_port is None else int(robot_port)
        if bind_host is None:
            bind_host = "0.0.0.0" if self.robot_ip is None else local_address_towards(self.robot_ip)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind_host, int(port)))
        self._rx = DatagramQueue(self.sock)
        self.peer: tuple[str, int] | None = None
        self.counters = LinkCounters()
        self.counters.extra.update(stale=0, sent=0, refused=0, foreign=0)
        self._seq = SequenceTracker(self.counters)
        self._last_tm: int | None = None
        self._last: EgmFeedback | None = None
        self._send_seq = 0
        self._t0 = time.monotonic()
        self._stopped = False
        self._last_sent: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        if self.sock.fileno() >= 0:
            self.sock.close()

    def __enter__(self) -> EGMRobot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_datagrams(self, n: int, timeout: float = 0.5) -> int:
        """Block until ``n`` datagrams are buffered (or ``timeout`` s); for lock-step rigs only."""
        return self._rx.wait(n, timeout)

    def read(self) -> RobotState | None:
        """Newest in-order feedback since the last call (pose in m, w-first), else None."""
        c = self.counters
        best = None
        for buf, addr, _t in self._rx.pop_all():
            if not self._from_peer(addr):
                count_foreign(c, addr)
                continue
            try:
                fb = decode_feedback(buf)
            except ValueError:
                c.corrupt += 1
                continue
            stale = self._last_tm is not None and seq_delta(fb.tm_ms, self._last_tm) <= 0
            if not self._seq.accept(fb.seq, stale=stale):  # duplicate, out of order, or robot clock stuck
                continue
            self._last_tm = fb.tm_ms
            self.peer = (addr[0], addr[1])  # latched: later datagrams must come from here
            best = fb
        if best is None:
            return None
        self._last = best
        return RobotState(best.pose_p, best.pose_q, stamp=best.tm_ms / 1000.0, seq=best.seq,
                          running=best.motors_on and best.rapid_running)

    def _from_peer(self, addr) -> bool:
        """Whether a datagram from ``addr`` may be the robot (see the class doc)."""
        if self.peer is not None:
            return (addr[0], addr[1]) == self.peer
        if self.robot_ip is not None and addr[0] != self.robot_ip:
            return False
        return self.robot_port is None or addr[1] == self.robot_port

    def command(self, pose_p: np.ndarray, pose_q: np.ndarray) -> bool:
        """Send a flange pose reference (m, w-first quaternion); False if refused or not sent."""
        p = np.asarray(pose_p, dtype=np.float64)
        q = np.asarray(pose_q, dtype=np.float64)
        ok = (
            not self._stopped
            and self.peer is not None
            and self._last is not None
            and self._last.motors_on
            and self._last.rapid_running
            and p.shape == (3,)
            and q.shape == (4,)
            and bool(np.all(np.isfinite(p)) and np.all(np.isfinite(q)))
        )
        if not ok:
            self.counters.extra["refused"] += 1
            return False
        return self._send(p, q)

    def _send(self, p: np.ndarray, q: np.ndarray) -> bool:
        self._send_seq += 1
        tm = int((time.monotonic() - self._t0) * 1000.0)
        try:
            self.sock.sendto(encode_reference(self._send_seq, tm, p, q), self.peer)
        except OSError:
            self.counters.extra["refused"] += 1
            return False
        self.counters.extra["sent"] += 1
        self._last_sent = (p.copy(), q.copy())
        return True

    def stop(self) -> None:
        """Hold still: re-send the last reference (or, if none was sent, the measured pose), then refuse motion.

        Re-sending the last reference rather than the (one cycle old) measured pose
        avoids a small step back along the path the robot was following.
        """
        if not self._stopped and self.peer is not None and self._last is not None:
            p, q = self._last_sent if self._last_sent is not None else (self._last.pose_p, self._last.pose_q)
            self._send(p, q)
        self._stopped = True

"""Loopback fakes of the ABB EGM controller and the ATI Net F/T sensor, with fault injection.

Both speak the real wire formats on 127.0.0.1 (EGM protobuf through
:mod:`cupjax.hw.egm`'s encoders, RDT records through :mod:`cupjax.hw.netft`'s), so
the drivers are exercised exactly as on hardware.  Each fake has its own clock and
runs in one of two modes:

* **lock-step**: the owner calls ``advance(dt)`` (simulated seconds); a
  :class:`LoopbackRig` does this from the loop's ``plant.advance`` with a
  :class:`~cupjax.hw.loop.SimClock`, waiting for every datagram actually sent, so
  tests are deterministic and independent of machine load;
* **threaded**: ``start_thread()`` runs ``advance`` at the fake's rate in real time
  (benchmarks, ``cupjax run --robot fake-egm``).

Fault injection (:class:`LinkFaults`) on every outgoing datagram: random drop,
duplicate, reorder (swap with the next), extra delay and corruption with given
probabilities, plus deterministic one-shots (``drop_next(n)``, ``duplicate_next``,
``reorder_next``, ``delay_next``, ``corrupt_next``).  The EGM fake can also freeze its
sequence numbers (stale feedback), stop its RAPID program or motors, and ignore
references (a robot refusing commands).  The Net F/T fake can saturate, set status
bits, and take its wrench from any ``wrench_fn(pose_p, pose_q, t)`` callback (e.g.
a contact model or the MuJoCo plant), with the pose taken from the EGM fake.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cupjax.config import low_latency_cpu
from cupjax.hw._udp import DatagramQueue
from cupjax.hw.egm import EGMRobot, decode_reference, encode_feedback
from cupjax.hw.netft import (
    CMD_SET_BIAS,
    CMD_START_BUFFERED,
    CMD_START_REALTIME,
    CMD_STOP,
    STATUS_ERROR_BIT,
    NetFT,
    pack_record,
    unpack_request,
)
from cupjax.hw.safety import slerp_limited
from cupjax.sim.plant import MujocoPlant
from cupjax.types import VacuumSample

__all__ = ["LinkFaults", "FakeEGMController", "FakeNetFT", "FakeVacuum", "PlantArm", "LoopbackRig", "FakeProcess"]

WrenchFn = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


@dataclass
class LinkFaults:
    """Per-datagram fault probabilities (0..1) and a fixed extra delay (s)."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    delay_s: float = 0.0


class _Outbox:
    """Outgoing datagrams with release times on the fake's clock, after fault injection."""

    def __init__(self, sock: socket.socket, faults: LinkFaults, seed: int, corrupt: Callable[[bytes, np.random.Generator], bytes]):
        self.sock = sock
        self.faults = faults
        self.rng = np.random.default_rng(seed)
        self.corrupt_fn = corrupt
        self.queue: list[tuple[float, int, bytes, tuple]] = []
        self._n = 0
        self._held: tuple[bytes, tuple] | None = None  # for reorder
        self.one_shot = {"drop": 0, "duplicate": 0, "corrupt": 0, "reorder": 0, "delay": 0}
        self.one_shot_delay_s = 0.0
        self.injected = {"drop": 0, "duplicate": 0, "corrupt": 0, "reorder": 0, "delay": 0}
        self.sent = 0

    def _take(self, kind: str, p: float) -> bool:
        if self.one_shot[kind] > 0:
            self.one_shot[kind] -= 1
            self.injected[kind] += 1
            return True
        if p > 0 and self.rng.random() < p:
            self.injected[kind] += 1
            return True
        return False

    def _enqueue(self, t: float, buf: bytes, addr) -> None:
        self._n += 1
        self.queue.append((t, self._n, buf, addr))

    def push(self, buf: bytes, addr, now: float) -> None:
        f = self.faults
        if self._take("drop", f.drop):
            return
        if self._take("corrupt", f.corrupt):
            buf = self.corrupt_fn(buf, self.rng)
        delay = f.delay_s
        if self._take("delay", 0.0):
            delay += self.one_shot_delay_s
        copies = 2 if self._take("duplicate", f.duplicate) else 1
        if self._held is not None:  # the held datagram goes out after this one
            for _ in range(copies):
                self._enqueue(now + delay, buf, addr)
            hb, ha = self._held
            self._held = None
            self._enqueue(now + delay, hb, ha)
            return
        if self._take("reorder", f.reorder):
            self._held = (buf, addr)
            return
        for _ in range(copies):
            self._enqueue(now + delay, buf, addr)

    def flush(self, now: float) -> int:
        """Send every datagram due by ``now`` (in queue order); returns how many."""
        due = [e for e in self.queue if e[0] <= now + 1e-12]
        if not due:
            return 0
        self.queue = [e for e in self.queue if e[0] > now + 1e-12]
        due.sort(key=lambda e: (e[0], e[1]))
        n = 0
        for _, _, buf, addr in due:
            try:
                self.sock.sendto(buf, addr)
                n += 1
            except OSError:
                pass
        self.sent += n
        return n


def _flip_bytes(buf: bytes, rng: np.random.Generator) -> bytes:
    """Corrupt a protobuf datagram: overwrite a few bytes (usually undecodable)."""
    b = bytearray(buf)
    for i in rng.integers(0, len(b), size=max(1, len(b) // 8)):
        b[i] = 0xFF
    return bytes(b[: max(1, len(b) - 3)])


def _truncate(buf: bytes, rng: np.random.Generator) -> bytes:
    """Corrupt an RDT datagram: cut it short (a length that is not a multiple of 36)."""
    return buf[: int(rng.integers(1, 36))]


class _Fake:
    """Shared clock / thread plumbing of the two fakes."""

    rate_hz: float

    def __init__(self) -> None:
        self.t = 0.0
        self._phase = 0.0
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()

    def _tick(self, dt: float) -> None:
        if not dt >= 0:
            raise ValueError(f"a fake's clock only advances: dt = {dt} s")
        self.t += dt

    def _due_messages(self, dt: float) -> int:
        self._phase += dt * self.rate_hz
        n = int(np.floor(self._phase + 1e-9))
        self._phase -= n
        return n

    def start_thread(self) -> None:
        """Run ``advance`` at ``rate_hz`` in real time on a daemon thread."""
        if self._thread is not None:
            return
        self._running.set()

        def run():
            T = 1.0 / self.rate_hz
            t_last = time.monotonic()
            t_next = t_last + T
            while self._running.is_set():
                left = t_next - time.monotonic()
                if left > 0:
                    time.sleep(left)
                now = time.monotonic()
                self.advance(now - t_last)
                t_last = now
                t_next += T
                if t_next < now:  # fell behind: skip, do not burst
                    t_next = now + T

        self._thread = threading.Thread(target=run, daemon=True, name=type(self).__name__)
        self._thread.start()

    def stop_thread(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    def advance(self, dt: float) -> int:  # pragma: no cover - overridden
        raise NotImplementedError


class FakeEGMController(_Fake):
    """A loopback ABB controller running EGM pose mode.

    driver_port: the UDP port the host driver listens on (the fake sends there).
    start_p, start_q: initial flange pose (m, w-first).
    rate_hz: EGM cycle rate (Hz; 250 on real controllers).
    max_speed_m_s, max_rot_speed_rad_s: how fast the simulated arm follows the reference.
    faults / seed: random link faults on feedback datagrams.

    Scenario switches (attributes, thread-safe to flip): ``motors_on``,
    ``rapid_running``, ``ignore_references`` (robot refuses to move),
    ``freeze_seq`` (keeps resending the same seqno/tm: stale feedback),
    ``mute`` (sends nothing).  ``pose`` gives the current true pose.
    arm: a :class:`PlantArm`: the arm (and the start pose) is the simulated plant's
        instead of the built-in rate-limited follower.
    """

    def __init__(self, driver_port: int, start_p=(0.4, 0.0, 0.3), start_q=(0.0, 1.0, 0.0, 0.0), *,
                 rate_hz: float = 250.0, host: str = "127.0.0.1", max_speed_m_s: float = 0.5,
                 max_rot_speed_rad_s: float = 3.0, faults: LinkFaults | None = None, seed: int = 0,
                 arm: PlantArm | None = None) -> None:
        super().__init__()
        self.arm = arm
        if arm is not None:
            start_p, start_q = arm.pose
        self.rate_hz = float(rate_hz)
        self.target = (host, int(driver_port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.rx = DatagramQueue(self.sock)
        self.faults = faults or LinkFaults()
        self.out = _Outbox(self.sock, self.faults, seed, _flip_bytes)
        self.p = np.asarray(start_p, dtype=np.float64).copy()
        self.q = np.asarray(start_q, dtype=np.float64) / np.linalg.norm(start_q)
        self.ref_p, self.ref_q = self.p.copy(), self.q.copy()
        self.max_speed = float(max_speed_m_s)
        self.max_rot = float(max_rot_speed_rad_s)
        self.motors_on = True
        self.rapid_running = True
        self.ignore_references = False
        self.freeze_seq = False
        self.mute = False
        self.seq = 0
        self.refs_received = 0
        self.refs_corrupt = 0
        self._ref_seq = -1

    @property
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return self.p.copy(), self.q.copy()

    def _take_references(self) -> None:
        for buf, _addr, _t in self.rx.pop_all():
            try:
                ref = decode_reference(buf)
            except ValueError:
                self.refs_corrupt += 1
                continue
            self.refs_received += 1
            if ref.seq <= self._ref_seq:
                continue
            self._ref_seq = ref.seq
            if self.ignore_references or not (self.motors_on and self.rapid_running):
                continue
            if np.all(np.isfinite(ref.pose_p)) and np.all(np.isfinite(ref.pose_q)) and np.linalg.norm(ref.pose_q) > 0:
                self.ref_p, self.ref_q = ref.pose_p, ref.pose_q / np.linalg.norm(ref.pose_q)

    def advance(self, dt: float) -> int:
        """Advance the fake by ``dt`` s: take references, move, emit due feedback; returns datagrams sent."""
        with self._lock:
            self._tick(dt)
            self._take_references()
            if self.arm is not None:  # the simulated plant moves the arm
                self.p, self.q = self.arm.follow(self.ref_p if self.motors_on else None, self.ref_q, dt)
            elif self.motors_on:
                d = self.ref_p - self.p
                n = float(np.linalg.norm(d))
                step = self.max_speed * dt
                self.p = self.ref_p.copy() if n <= step else self.p + d * (step / n)
                self.q = slerp_limited(self.q, self.ref_q, self.max_rot * dt)
            for _ in range(self._due_messages(dt)):
                if not self.freeze_seq:
                    self.seq += 1
                if self.mute:
                    continue
                tm = int(round(self.seq * 1000.0 / self.rate_hz))
                buf = encode_feedback(self.seq, tm, self.p, self.q, motors_on=self.motors_on,
                                      rapid_running=self.rapid_running)
                self.out.push(buf, self.target, self.t)
            return self.out.flush(self.t)

    def close(self) -> None:
        self.stop_thread()
        self.sock.close()


class FakeNetFT(_Fake):
    """A loopback ATI Net F/T answering RDT requests and streaming 36-byte records.

    rate_hz: record rate (Hz; real sensors stream up to 7000).
    counts_per_force / counts_per_torque: the calibration (counts per N, per N·m).
    wrench_fn: ``wrench_fn(pose_p, pose_q, t) -> (6,)`` sensor-frame wrench (N, N·m);
        ``pose_source`` supplies the pose (e.g. a :class:`FakeEGMController`'s).
        Without it the constant ``wrench`` attribute is streamed.
    Scenario switches: ``status`` (status word), ``saturate`` (counts at the int32
    rail and ``saturation_bit`` set), ``mute``, ``nan`` is impossible on this wire
    (counts are integers), ``bias_requests`` counts hardware-bias commands.
    """

    def __init__(self, *, rate_hz: float = 1000.0, host: str = "127.0.0.1", port: int = 0,
                 counts_per_force: float = 1_000_000.0, counts_per_torque: float = 1_000_000.0,
                 wrench_fn: WrenchFn | None = None, pose_source: Callable[[], tuple] | None = None,
                 saturation_bit: int = 0, faults: LinkFaults | None = None, seed: int = 1) -> None:
        super().__init__()
        self.rate_hz = float(rate_hz)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, int(port)))
        self.rx = DatagramQueue(self.sock)
        self.faults = faults or LinkFaults()
        self.out = _Outbox(self.sock, self.faults, seed, _truncate)
        self.cpf, self.cpt = float(counts_per_force), float(counts_per_torque)
        self.wrench_fn = wrench_fn
        self.pose_source = pose_source
        self.wrench = np.zeros(6)
        self.status = 0
        self.saturate = False
        self.saturation_bit = int(saturation_bit)
        self.mute = False
        self.rdt_seq = 0
        self.ft_seq = 0
        self.client: tuple | None = None
        self.remaining: int | None = None
        self.bias_requests = 0
        self.bad_requests = 0
        self.requests = 0

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def _take_requests(self) -> None:
        for buf, addr, _t in self.rx.pop_all():
            try:
                cmd, count = unpack_request(buf)
            except ValueError:
                self.bad_requests += 1
                continue
            self.requests += 1
            if cmd in (CMD_START_REALTIME, CMD_START_BUFFERED):
                self.client, self.remaining = addr, (count or None)
            elif cmd == CMD_STOP:
                self.client = None
            elif cmd == CMD_SET_BIAS:
                self.bias_requests += 1

    def current_wrench(self) -> np.ndarray:
        if self.wrench_fn is not None:
            p, q = self.pose_source() if self.pose_source is not None else (np.zeros(3), np.array([1.0, 0, 0, 0]))
            return np.asarray(self.wrench_fn(p, q, self.t), dtype=np.float64)
        return self.wrench

    def advance(self, dt: float) -> int:
        """Advance by ``dt`` s: answer requests, emit due records; returns datagrams sent."""
        with self._lock:
            self._tick(dt)
            self._take_requests()
            n_due = self._due_messages(dt)
            if self.client is not None:
                for _ in range(n_due):
                    if self.remaining is not None:
                        if self.remaining <= 0:
                            self.client = None
                            break
                        self.remaining -= 1
                    self.rdt_seq += 1
                    self.ft_seq += max(1, int(round(7000.0 / self.rate_hz)))
                    w = self.current_wrench()
                    counts = np.concatenate([w[:3] * self.cpf, w[3:] * self.cpt])
                    status = self.status
                    if self.saturate:
                        counts = np.sign(counts + 0.5) * (2**31 - 1)
                        status |= self.saturation_bit | (STATUS_ERROR_BIT if self.saturation_bit else 0)
                    if self.mute:
                        continue
                    self.out.push(pack_record(self.rdt_seq, self.ft_seq, status, counts), self.client, self.t)
            return self.out.flush(self.t)

    def close(self) -> None:
        self.stop_thread()
        self.sock.close()


class PlantArm:
    """The simulated plant behind the loopback fakes: the MuJoCo plant's hand is the fake
    EGM controller's arm and its wrist wrench is what the fake Net F/T streams.

    plant: a :class:`cupjax.sim.plant.MujocoPlant` (or anything with ``robot``, ``ft``,
        ``vacuum``, ``dt`` and ``advance(s)``); it advances with the fake's clock, in whole
        physics steps (the remainder is carried to the next call).
    base_origin: the task origin in the fake robot's base frame (m): the fakes report and
        accept poses in a base frame with ``p_base = base_origin + p_plant`` (the plant's
        world is the task frame), so the host's frame mapping
        (:class:`cupjax.hw.frames.TaskFrameRobot`) is exercised through the wire.
    max_catchup_s: in real time, simulate at most this much per call (s) and drop the rest
        (counted in ``dropped_s``): a plant slower than real time on a loaded machine then
        runs in slow motion instead of stalling the fake's feedback for ever longer
        catch-up steps.  None (lock-step) = simulate every second.

    ``pose`` (base frame), ``wrench(p, q, t)`` (the latest plant sample, flange frame,
    N and N·m; a ``wrench_fn`` for :class:`FakeNetFT`), ``read()`` / ``advance(dt)``
    (the plant's vacuum sensor, a ``VacuumSensor`` for the rig), ``truth()``.
    """

    def __init__(self, plant, base_origin=(0.0, 0.0, 0.0), max_catchup_s: float | None = None) -> None:
        self.plant = plant
        self.max_catchup_s = max_catchup_s
        self.dropped_s = 0.0  # real time not simulated because of max_catchup_s (s)
        self.origin = np.asarray(base_origin, dtype=np.float64).reshape(3)
        s = plant.robot.read()
        if s is None:
            raise ValueError("the plant reports no robot pose yet")
        self._p = np.asarray(s.pose_p, float) + self.origin
        self._q = np.asarray(s.pose_q, float)
        w = plant.ft.read()
        self._w = np.zeros(6) if w is None else np.asarray(w.wrench, float)
        self._debt = 0.0
        self._sent: tuple | None = None
        self.physics_s = 0.0  # plant time advanced (s)
        self.vacuum_sink = None  # optional callable(VacuumSample), called after every advance

    @property
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._p.copy(), self._q.copy()

    def follow(self, ref_p, ref_q, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Forward a new reference (base frame; None = none) to the plant, advance it by ``dt`` s."""
        pl = self.plant
        if ref_p is not None:
            key = (tuple(np.round(ref_p, 12)), tuple(np.round(ref_q, 12)))
            if key != self._sent:
                self._sent = key
                self._command(np.asarray(ref_p, float) - self.origin, np.asarray(ref_q, float))
        self._debt += dt
        if self.max_catchup_s is not None and self._debt > self.max_catchup_s:
            self.dropped_s += self._debt - self.max_catchup_s
            self._debt = self.max_catchup_s
        n = int(np.floor(self._debt / pl.dt + 1e-9))
        if n > 0:
            pl.advance(n * pl.dt)
            self._debt -= n * pl.dt
            self.physics_s += n * pl.dt
        s = pl.robot.read()
        if s is not None:
            self._p = np.asarray(s.pose_p, float) + self.origin
            self._q = np.asarray(s.pose_q, float)
        w = pl.ft.read()
        if w is not None:
            self._w = np.asarray(w.wrench, float)
        if self.vacuum_sink is not None:
            self.vacuum_sink(pl.vacuum.read())
        return self._p.copy(), self._q.copy()

    def _command(self, p: np.ndarray, q: np.ndarray) -> None:
        """``plant.robot.command(p, q)``, bypassed for a :class:`~cupjax.sim.plant.MujocoPlant`:
        its ``command`` converts the quaternion with eager JAX ops (~0.9 ms a call, 250 calls/s,
        enough to starve a real-time peer on a small machine), so the same target is set with
        the numpy rotation matrix (same checks: finite, unit norm to 1e-3, not stopped)."""
        pl = self.plant
        if not (hasattr(pl, "_target_p") and hasattr(pl, "_target_R") and hasattr(pl.robot, "stopped")):
            pl.robot.command(p, q)
            return
        n = float(np.linalg.norm(q))
        if pl.robot.stopped or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or abs(n - 1.0) > 1e-3:
            return
        w, x, y, z = q / n
        pl._target_p = p.copy()
        pl._target_R = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])

    def wrench(self, pose_p=None, pose_q=None, t=None) -> np.ndarray:
        return self._w.copy()

    def read(self) -> VacuumSample | None:
        return self.plant.vacuum.read()

    def advance(self, dt: float) -> None:  # the vacuum side: the plant advances with the arm
        pass

    def truth(self):
        """The plant's ground truth (evaluation only)."""
        return self.plant.truth()


class FakeVacuum:
    """In-process vacuum sensor: ``sealed`` / ``pressure_pa`` attributes.

    Its stamp is its own clock (``advance(dt)``, lock-step) or, with ``realtime=True``,
    ``time.monotonic()``.  Faults: ``mute`` (``read`` returns None: a dead sensor),
    ``freeze`` (the stamp stops advancing: a stale sample)."""

    def __init__(self, pressure_pa: float = 60_000.0, sealed: bool = True, realtime: bool = False) -> None:
        self.pressure_pa = float(pressure_pa)
        self.sealed = bool(sealed)
        self.realtime = bool(realtime)
        self.mute = False
        self.freeze = False
        self.t = 0.0
        self._frozen_t: float | None = None

    def advance(self, dt: float) -> None:
        self.t += dt

    def read(self) -> VacuumSample | None:
        if self.mute:
            return None
        t = time.monotonic() if self.realtime else self.t
        if self.freeze:
            self._frozen_t = t if self._frozen_t is None else self._frozen_t
            t = self._frozen_t
        else:
            self._frozen_t = None
        return VacuumSample(self.pressure_pa, self.sealed, t)


class LoopbackRig:
    """Fake EGM controller + fake Net F/T + the real drivers, wired on 127.0.0.1.

    ``rig.robot`` (:class:`~cupjax.hw.egm.EGMRobot`), ``rig.sensor``
    (:class:`~cupjax.hw.netft.NetFT`) and ``rig.vacuum`` are what the loop drives;
    ``rig.fake_robot`` / ``rig.fake_sensor`` are the peers to inject faults into.

    lockstep=True: ``rig.advance(dt)`` is the loop's ``plant`` (use a SimClock): each
    call lets the controller take the references the driver sent, move, emit its
    feedback, lets the sensor emit its records, and waits until every datagram sent
    is in the drivers' queues.  lockstep=False: the fakes run on their own threads.

    plant: a simulated plant (:class:`cupjax.sim.plant.MujocoPlant`) behind the fakes
    (:class:`PlantArm`): its hand is the fake arm, its wrist wrench the fake sensor's
    reading, its vacuum ``rig.vacuum``; ``base_origin`` (m) is the task origin in the fake
    robot's base frame.  ``start_p`` / ``start_q`` / ``wrench_fn`` are then the plant's.
    """

    def __init__(self, *, rate_hz: float = 250.0, robot_rate_hz: float | None = None,
                 sensor_rate_hz: float | None = None, start_p=(0.4, 0.0, 0.3), start_q=(0.0, 1.0, 0.0, 0.0),
                 wrench_fn: WrenchFn | None = None, robot_faults: LinkFaults | None = None,
                 sensor_faults: LinkFaults | None = None, lockstep: bool = True, seed: int = 0,
                 netft_kwargs: dict | None = None, plant=None, base_origin=(0.0, 0.0, 0.0)) -> None:
        self.lockstep = lockstep
        self.arm = PlantArm(plant, base_origin) if plant is not None else None
        if self.arm is not None:
            wrench_fn = self.arm.wrench
        self.robot = EGMRobot(port=0, bind_host="127.0.0.1")
        self.fake_robot = FakeEGMController(self.robot.local_port, start_p, start_q,
                                            rate_hz=robot_rate_hz or rate_hz, faults=robot_faults, seed=seed,
                                            arm=self.arm)
        self.fake_sensor = FakeNetFT(rate_hz=sensor_rate_hz or rate_hz, wrench_fn=wrench_fn,
                                     pose_source=lambda: self.fake_robot.pose, faults=sensor_faults, seed=seed + 1)
        host, port = self.fake_sensor.address
        self.sensor = NetFT(host, port, bind_host="127.0.0.1", **(netft_kwargs or {}))
        self.vacuum = self.arm if self.arm is not None else FakeVacuum(realtime=not lockstep)
        self._sent_refs = 0
        self.sensor.start()
        if lockstep:
            self.fake_sensor.rx.wait(1)
            self.advance(1.0 / (robot_rate_hz or rate_hz))
        else:
            self.fake_robot.start_thread()
            self.fake_sensor.start_thread()

    def advance(self, dt: float) -> None:
        """Lock-step exchange over ``dt`` simulated seconds (see the class doc)."""
        sent = self.robot.counters.extra["sent"]
        new_refs = sent - self._sent_refs
        self._sent_refs = sent
        if new_refs:
            self.fake_robot.rx.wait(len(self.fake_robot.rx.items) + new_refs, timeout=0.5)
        base_r = len(self.robot._rx.items)
        base_s = len(self.sensor._rx.items)
        n_r = self.fake_robot.advance(dt)
        n_s = self.fake_sensor.advance(dt)
        self.vacuum.advance(dt)
        if n_r:
            self.robot.wait_datagrams(base_r + n_r, timeout=0.5)
        if n_s:
            self.sensor.wait_datagrams(base_s + n_s, timeout=0.5)

    def close(self) -> None:
        self.fake_robot.close()
        self.fake_sensor.close()
        self.sensor.close()
        self.robot.close()

    def __enter__(self) -> LoopbackRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _serve_fakes(driver_port, start_p, start_q, robot_rate_hz, sensor_rate_hz, robot_faults, sensor_faults, seed,
                 rt_priority, address_queue, stop_event, scenario=None, base_origin=(0.0, 0.0, 0.0),
                 vac=None) -> None:  # pragma: no cover - runs in a child process
    if rt_priority:

        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(rt_priority)))  # threads inherit it
    arm = None
    if scenario is not None:

        low_latency_cpu()

        arm = PlantArm(MujocoPlant(scenario), base_origin, max_catchup_s=2.0 / robot_rate_hz)
        if vac is not None:
            def sink(v, pressure=vac[0], sealed=vac[1]):
                pressure.value, sealed.value = float(v.pressure_pa), bool(v.sealed)
            arm.vacuum_sink = sink
        start_p, start_q = arm.pose
    robot = FakeEGMController(driver_port, start_p, start_q, rate_hz=robot_rate_hz, faults=robot_faults, seed=seed,
                              arm=arm)
    sensor = FakeNetFT(rate_hz=sensor_rate_hz, faults=sensor_faults, seed=seed + 1,
                       wrench_fn=arm.wrench if arm is not None else None)
    address_queue.put((sensor.address, tuple(map(float, start_p)), tuple(map(float, start_q))))
    robot.start_thread()
    sensor.start_thread()
    stop_event.wait()
    robot.close()
    sensor.close()
    if arm is not None:
        tr = arm.truth()
        address_queue.put({"tilt_deg": float(np.degrees(tr.tilt)), "sealed": bool(tr.sealed),
                           "plant_time_s": float(arm.physics_s), "dropped_s": float(arm.dropped_s),
                           "hand_pos_m": tr.hand_pos.tolist()})


class _SharedVacuum:
    """The child process's plant vacuum reading, relayed through shared memory."""

    def __init__(self, pressure, sealed) -> None:
        self._pressure, self._sealed = pressure, sealed
        self.t0 = time.monotonic()

    def read(self) -> VacuumSample:
        return VacuumSample(float(self._pressure.value), bool(self._sealed.value), time.monotonic() - self.t0)


class FakeProcess:
    """Both fakes in a separate process (no GIL sharing with the loop): for timing benchmarks.

    Same wiring as a threaded :class:`LoopbackRig` (``robot``, ``sensor``, ``vacuum``),
    but the peers cannot be switched at run time: only the random ``LinkFaults``
    given here apply.  ``start_p`` / ``start_q`` (m, w-first) is the start pose.
    rt_priority: run the fakes under ``SCHED_FIFO`` (like a robot controller and a
    sensor, which are separate real-time devices); None = normal scheduler.
    scenario: a :class:`cupjax.sim.Scenario`: the child process then runs the MuJoCo plant
    behind the fakes (:class:`PlantArm`, in real time, advanced by the EGM fake's thread);
    the start pose is the plant's (``start_p`` / ``start_q`` are set from it),
    ``base_origin`` (m) is the task origin in the fake robot's base frame, ``vacuum``
    relays the plant's vacuum sensor, and after :meth:`close` ``final_truth`` holds the
    plant's final tilt (deg), seal, simulated time (s), real time it could not simulate
    (``dropped_s``, s: the plant runs with ``max_catchup_s`` = two EGM periods) and hand
    position (m, task frame).
    """

    def __init__(self, *, robot_rate_hz: float = 250.0, sensor_rate_hz: float = 1000.0,
                 start_p=(0.4, 0.0, 0.3), start_q=(0.0, 1.0, 0.0, 0.0), robot_faults: LinkFaults | None = None,
                 sensor_faults: LinkFaults | None = None, seed: int = 0, netft_kwargs: dict | None = None,
                 rt_priority: int | None = None, scenario=None, base_origin=(0.0, 0.0, 0.0),
                 start_timeout_s: float = 180.0) -> None:

        ctx = mp.get_context("spawn")
        self.robot = EGMRobot(port=0, bind_host="127.0.0.1")
        self._q = ctx.Queue()
        self._stop = ctx.Event()
        vac = (ctx.Value("d", 0.0), ctx.Value("b", True)) if scenario is not None else None
        self._proc = ctx.Process(target=_serve_fakes, daemon=True, args=(
            self.robot.local_port, tuple(start_p), tuple(start_q), robot_rate_hz, sensor_rate_hz,
            robot_faults, sensor_faults, seed, rt_priority, self._q, self._stop, scenario,
            tuple(map(float, base_origin)), vac))
        self._proc.start()
        try:
            (host, port), sp, sq = self._q.get(timeout=start_timeout_s)
        except Exception as e:
            self._proc.terminate()
            self.robot.close()
            raise RuntimeError(f"the fake peers' process did not start within {start_timeout_s} s ({e!r})") from e
        self.start_p, self.start_q = np.asarray(sp, float), np.asarray(sq, float)
        self.sensor = NetFT(host, port, bind_host="127.0.0.1", **(netft_kwargs or {}))
        self.sensor.start()
        self.vacuum = _SharedVacuum(*vac) if vac is not None else FakeVacuum(realtime=True)
        if vac is not None:
            vac[0].value = 1.0  # until the first relayed reading: sealed, unknown pressure
        self.final_truth: dict | None = None
        self._scenario = scenario

    def close(self) -> None:
        self._stop.set()
        if self._scenario is not None and self.final_truth is None:
            try:
                self.final_truth = self._q.get(timeout=10)
            except Exception:
                self.final_truth = None
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.terminate()
        self.sensor.close()
        self.robot.close()

    def __enter__(self) -> FakeProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""The fixed-rate host loop that connects a policy to a robot and sensors.

One cycle k (scheduled at ``t_k = t0 + k·T``, ``T = 1 / rate_hz``):

1. read the newest robot feedback, wrench and vacuum sample (newest packet wins;
   the drivers count what they dropped);
2. check them (stale, dropout, NaN, saturation, over-force, seal, robot running,
   tracking error) → faults into the :class:`~cupjax.hw.safety.SafetyMonitor`;
3. call the policy (RUNNING and HOLD only) with ``(robot, wrench, vacuum, now)``;
   check ``ok``, the compile counter and the command (finite, unit quaternion,
   workspace box, per-cycle step limits);
4. send the monitor's command (the policy's if the cycle was clean, else the last
   safe one, or the back-off step); a refused send is a fault;
5. log the cycle; STOP ends the run (last safe command once more, ``robot.stop()``);
6. sleep until the next period.  If the cycle overran, the missed periods are
   **skipped** (the next cycle is the next due period), never run back to back;
   the command step limit then covers the skipped periods too (at most
   ``max_skip_cycles`` of them), since the robot got no reference meanwhile.

Clocks: :class:`RealClock` (``time.monotonic`` with a coarse sleep then a short
spin) and :class:`SimClock` (simulated time; the loop then calls
``plant.advance(dt)`` with the simulated time between cycle starts, so a simulated
plant or a lock-step loopback rig runs faster than real time).

The policy is any callable ``policy(robot, wrench, vacuum, now) -> PolicyOutput``
(``wrench`` / ``vacuum`` are None when no new valid sample arrived this cycle).
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import jax.monitoring
import numpy as np

from cupjax.hw.log import RunLog, timing_summary
from cupjax.hw.safety import (
    FAULT_CODES,
    FAULTS,
    SafetyLimits,
    SafetyMonitor,
    State,
    limit_accel,
    limit_step,
    quat_angle,
    validate_command,
)
from cupjax.hw.seal_watch import SealWatch
from cupjax.types import (
    Plant,
    Policy,
    PolicyOutput,
    Robot,
    RobotState,
    VacuumSample,
    VacuumSensor,
    WrenchSample,
    WrenchSensor,
)

__all__ = [
    "PolicyOutput",
    "Policy",
    "RealClock",
    "SimClock",
    "Plant",
    "LoopConfig",
    "LoopResult",
    "run_loop",
    "make_hold_policy",
    "circle_policy",
    "JaxCompileCounter",
    "StopRequest",
]


class RealClock:
    """Monotonic wall clock; sleeps coarsely, then spins the last ``spin_s`` seconds.

    rt_priority: if set (1..99), the loop thread runs under ``SCHED_FIFO`` at this
    priority for the duration of :func:`run_loop` (Linux; needs CAP_SYS_NICE; the
    previous policy is restored afterwards).  None keeps the normal scheduler.
    all_threads: also switch every other thread of the process (the jitted step's XLA
    worker threads, which a normal-priority thread pool would leave to the mercy of the
    machine's load while the loop thread waits for them); restored afterwards.
    """

    simulated = False

    def __init__(self, spin_s: float = 0.0003, rt_priority: int | None = None, all_threads: bool = False) -> None:
        self.spin_s = float(spin_s)
        self.rt_priority = rt_priority
        self.all_threads = bool(all_threads)
        self._saved = None
        self._saved_threads: dict[int, tuple] = {}

    def begin(self) -> None:
        if self.rt_priority is None:
            return

        self._saved = (os.sched_getscheduler(0), os.sched_getparam(0))
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(self.rt_priority)))
        except (PermissionError, OSError) as e:
            self._saved = None
            raise RuntimeError(f"cannot switch the loop to SCHED_FIFO priority {self.rt_priority}: {e}") from e
        if self.all_threads:  # the step's XLA worker threads too (Linux: one tid per thread)
            me = threading.get_native_id()
            for name in os.listdir("/proc/self/task"):
                tid = int(name)
                if tid == me:
                    continue
                try:
                    saved = (os.sched_getscheduler(tid), os.sched_getparam(tid))
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(self.rt_priority)))
                    self._saved_threads[tid] = saved
                except OSError:
                    pass

    def end(self) -> None:

        for tid, saved in self._saved_threads.items():
            try:
                os.sched_setscheduler(tid, *saved)
            except OSError:
                pass
        self._saved_threads = {}
        if self._saved is not None:
            os.sched_setscheduler(0, *self._saved)
            self._saved = None

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        left = t - time.monotonic()
        if left > self.spin_s:
            time.sleep(left - self.spin_s)
        while time.monotonic() < t:
            pass


class SimClock:
    """Simulated time (s).  ``sleep_until`` jumps; ``elapse`` models compute time or a clock jump."""

    simulated = True

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, float(t))

    def elapse(self, dt: float) -> None:
        self.t += float(dt)

    def begin(self) -> None:
        pass

    def end(self) -> None:
        pass


class JaxCompileCounter:
    """Counts JAX traces (``/jax/core/compile/jaxpr_trace_duration`` events) process-wide.

    Pass ``compile_count=counter`` to :func:`run_loop`: a trace after warm-up is the
    ``recompiled`` fault.  Call :meth:`close` to unregister the listener.
    """

    EVENT = "/jax/core/compile/jaxpr_trace_duration"

    def __init__(self) -> None:

        self.count = 0
        self._mon = jax.monitoring

        def listener(event, duration, **kw):
            if event == self.EVENT:
                self.count += 1

        self._listener = listener
        jax.monitoring.register_event_duration_secs_listener(listener)

    def __call__(self) -> int:
        return self.count

    def close(self) -> None:
        try:
            self._mon.unregister_event_duration_listener(self._listener)
        except Exception:
            pass


class StopRequest:
    """An external stop request for :func:`run_loop` (``stop=...``): thread- and signal-safe.

    :meth:`request_stop` (any thread, a signal handler), a ``stop_file`` that appears
    (polled at most every ``poll_s`` s of wall time), or SIGINT / SIGTERM while
    :meth:`signals` is active end the loop through the ``stop_requested`` fault: the last
    safe command is sent once more and ``robot.stop()`` is called, as for any STOP (a
    BACKOFF retreat in progress completes first); the run log is the loop's usual result.
    """

    def __init__(self, stop_file=None, poll_s: float = 0.05) -> None:
        self._ev = threading.Event()
        self.reason: str | None = None
        self.stop_file = None if stop_file is None else str(stop_file)
        self.poll_s = float(poll_s)
        self._next_poll = 0.0

    def request_stop(self, reason: str = "request_stop()") -> None:
        if not self._ev.is_set():
            self.reason = reason
            self._ev.set()

    def is_set(self) -> bool:
        if not self._ev.is_set() and self.stop_file is not None:
            t = time.monotonic()
            if t >= self._next_poll:
                self._next_poll = t + self.poll_s
                if os.path.exists(self.stop_file):
                    self.request_stop(f"stop file {self.stop_file}")
        return self._ev.is_set()

    def signals(self):
        """Context manager: SIGINT and SIGTERM request the stop (main thread only); restored on exit."""
        @contextlib.contextmanager
        def cm():
            if threading.current_thread() is not threading.main_thread():
                yield self
                return
            saved = {}

            def handler(signum, frame):
                self.request_stop(signal.Signals(signum).name)

            for sig in (signal.SIGINT, signal.SIGTERM):
                saved[sig] = signal.signal(sig, handler)
            try:
                yield self
            finally:
                for sig, h in saved.items():
                    signal.signal(sig, h)

        return cm()


class _Watchdog:
    """While the policy runs past ``deadline`` (s, monotonic), re-send the hold command every
    period from a helper thread (the robot keeps getting a reference: the last safe pose)."""

    def __init__(self, robot, lock: threading.Lock, period: float) -> None:
        self.robot, self.lock, self.period = robot, lock, float(period)
        self.sends = 0
        self._armed: tuple[float, np.ndarray, np.ndarray] | None = None
        self._cv = threading.Condition()
        self._quit = False
        self._t = threading.Thread(target=self._run, daemon=True, name="cupjax-loop-watchdog")
        self._t.start()

    def arm(self, deadline: float, p, q) -> None:
        with self._cv:
            self._armed = (float(deadline), np.asarray(p, float).copy(), np.asarray(q, float).copy())
            self._cv.notify()

    def disarm(self) -> None:
        with self._cv:
            self._armed = None

    def close(self) -> None:
        with self._cv:
            self._quit = True
            self._cv.notify()
        self._t.join(timeout=1.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._quit and self._armed is None:
                    self._cv.wait()
                if self._quit:
                    return
                deadline, p, q = self._armed
                left = deadline - time.monotonic()
                if left > 0:
                    self._cv.wait(left)
                    continue
                self._armed = (deadline + self.period, p, q)
            with self.lock:
                try:
                    self.robot.command(p, q)
                    self.sends += 1
                except Exception:  # noqa: BLE001 - the loop reports robot faults
                    pass


@dataclass(frozen=True)
class LoopConfig:
    """Loop settings.

    rate_hz: loop rate (Hz); 250 (EGM) and 500 are tested.
    cycles: scheduled cycles to run (skipped ones count), None = until STOP.
    limits: the safety limits.
    warmup_cycles: cycles after which any compile-counter increase is a fault.
    start_timeout_s: how long to wait for the first robot feedback (s, real time).
    slew_limit: False (default): a command further from the last safe one than the
        per-cycle step limits is refused (``invalid_command`` → HOLD).  True: it is
        followed at the limits instead (:func:`cupjax.hw.safety.limit_step` from the last
        safe command), for a quasi-static controller whose one step asks for more motion
        than one cycle allows (the jitted tilt step at 250–500 Hz).  Non-finite, non-unit
        or out-of-box commands are refused either way; the raw command is logged as
        ``policy_p`` / ``policy_q``, the limited one as ``cmd_p`` / ``cmd_q``.
    pause_gc: collect, freeze (``gc.freeze``) and disable Python's cyclic garbage
        collector for the run (reference counting still frees memory); restored after.
        A full collection over the heap of a JAX + MuJoCo process takes ~0.35 s, which
        is 90 missed cycles at 250 Hz (measured with the tilt policy: docs/hardware.md).
    watchdog_periods: real clock only: when the policy call has not returned this many
        periods after its cycle's deadline, a helper thread re-sends the last safe command
        every period until it returns (``LoopResult.watchdog_sends``); None = no watchdog.
    """

    rate_hz: float = 250.0
    cycles: int | None = 2500
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    warmup_cycles: int = 10
    start_timeout_s: float = 2.0
    slew_limit: bool = False
    pause_gc: bool = True
    watchdog_periods: float | None = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be positive (Hz), got {self.rate_hz}")
        if self.cycles is not None and self.cycles < 1:
            raise ValueError(f"cycles must be ≥ 1 or None, got {self.cycles}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


@dataclass
class LoopResult:
    """Outcome of :func:`run_loop`.

    final_state: the safety state at the end (STOP after any STOP-level fault).
    stop_reason: the fault that stopped the run (None if it ran out its cycles).
    first_fault: fault name → first cycle index it was raised at.
    fault_counts: fault name → how many cycles raised it.
    timing: :func:`cupjax.hw.log.timing_summary` (ms).
    counters: driver link counters (robot / sensor), totals since the drivers started.
    log: the per-cycle :class:`~cupjax.hw.log.RunLog`.
    counters_run: the same counters accumulated during the loop only (from its first
        robot feedback on; a controller compiled while the peers streamed does not count).
    """

    final_state: State
    stop_reason: str | None
    cycles_run: int
    last_cycle: int
    first_fault: dict
    fault_counts: dict
    timing: dict
    counters: dict
    modes: dict
    log: RunLog
    counters_run: dict = field(default_factory=dict)
    watchdog_sends: int = 0

    def summary(self) -> dict:
        return {
            "watchdog_sends": self.watchdog_sends,
            "counters_run": self.counters_run,
            "final_state": self.final_state.name,
            "stop_reason": self.stop_reason,
            "cycles_run": self.cycles_run,
            "last_cycle": self.last_cycle,
            "first_fault": self.first_fault,
            "fault_counts": self.fault_counts,
            "timing": self.timing,
            "counters": self.counters,
            "modes": self.modes,
        }

    def save(self, path, rate_hz: float, limits: SafetyLimits, extra_meta: dict | None = None):
        """Write the run log (``cupjax.runlog/1``); ``extra_meta`` is merged into ``meta_json``."""
        meta = self.summary() | {"limits": asdict(limits)} | dict(extra_meta or {})
        return self.log.save(path, rate_hz=rate_hz, fault_names=list(FAULTS), state_names=[s.name for s in State],
                             meta=meta)


def _counters(obj) -> dict:
    c = getattr(obj, "counters", None)
    if c is None:
        return {}
    d = asdict(c) if hasattr(c, "__dataclass_fields__") else dict(c)
    return d


def _counter_delta(after: dict, before: dict) -> dict:
    """``after − before`` for the numeric counters (nested ``extra`` too)."""
    out = {}
    for k, v in after.items():
        b = before.get(k)
        if isinstance(v, dict):
            out[k] = _counter_delta(v, b or {})
        elif isinstance(v, (int, float)) and isinstance(b, (int, float)):
            out[k] = v - b
        else:
            out[k] = v
    return out


def _wait_first_feedback(robot: Robot, clock, plant: Plant | None, timeout_s: float, period: float):
    t_end = time.monotonic() + timeout_s
    while True:
        s = robot.read()
        if s is not None:
            return s
        if time.monotonic() > t_end:
            return None
        if plant is not None:
            plant.advance(period)
        else:
            time.sleep(min(period, 0.001))


def run_loop(
    robot: Robot,
    sensor: WrenchSensor | None,
    policy: Policy,
    *,
    vacuum: VacuumSensor | None = None,
    config: LoopConfig | None = None,
    clock: RealClock | SimClock | None = None,
    plant: Plant | None = None,
    compile_count: Callable[[], int] | None = None,
    on_cycle: Callable[[int], None] | None = None,
    progress: Callable[[int], None] | None = None,
    stop: StopRequest | threading.Event | None = None,
) -> LoopResult:
    """Run the fixed-rate loop until ``config.cycles`` scheduled cycles passed or STOP.

    robot / sensor / vacuum: protocol implementations (drivers, fakes, a plant's).
    policy: ``policy(robot_state, wrench | None, vacuum | None, now_s) -> PolicyOutput``.
    clock: :class:`RealClock` (default) or :class:`SimClock`; with a SimClock,
        ``plant.advance(dt)`` is called before every cycle with the simulated time
        since the previous cycle start (s).
    compile_count: optional zero-argument callable returning a compile counter
        (e.g. :class:`JaxCompileCounter`); ``info["compiles"]`` of the policy output
        is used too.  An increase after ``warmup_cycles`` is the ``recompiled`` fault.
    on_cycle: called with k at the start of every executed cycle (fault injection, tests).
    progress: called with the number of cycles advanced (progress bars).
    stop: a :class:`StopRequest` (or anything with ``is_set()``, e.g. a ``threading.Event``):
        once set, the run ends through the ``stop_requested`` STOP.

    Any exception escaping the loop (a KeyboardInterrupt, a driver error) calls
    ``robot.stop()`` before it propagates.
    """
    cfg = config or LoopConfig()
    clock = clock or RealClock()
    if clock.simulated and plant is None:
        raise ValueError("a SimClock needs a plant to advance (plant=...)")

    gc_was_enabled = gc.isenabled()
    if cfg.pause_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
    clock.begin()
    try:
        return _run(robot, sensor, policy, vacuum, cfg, clock, plant, compile_count, on_cycle, progress, stop)
    except BaseException:
        try:
            robot.stop()
        except Exception:  # noqa: BLE001 - keep the original exception
            pass
        raise
    finally:
        clock.end()
        if cfg.pause_gc:
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()


def _resyncs(obj) -> int:
    c = getattr(obj, "counters", None)
    extra = getattr(c, "extra", None) or {}
    return int(extra.get("resync", 0))


def _run(robot, sensor, policy, vacuum, cfg, clock, plant, compile_count, on_cycle, progress, stop) -> LoopResult:
    T = cfg.period
    lock = threading.Lock()
    wd = None
    if not clock.simulated and cfg.watchdog_periods is not None:
        wd = _Watchdog(robot, lock, T)
    try:
        return _run_cycles(robot, sensor, policy, vacuum, cfg, clock, plant, compile_count, on_cycle, progress, stop,
                           lock, wd)
    finally:
        if wd is not None:
            wd.close()


def _run_cycles(robot, sensor, policy, vacuum, cfg, clock, plant, compile_count, on_cycle, progress, stop, lock,
                wd) -> LoopResult:
    lim = cfg.limits
    T = cfg.period
    log = RunLog(capacity=(cfg.cycles or 4096) + 1)
    first = _wait_first_feedback(robot, clock, plant if clock.simulated else None, cfg.start_timeout_s, T)
    if first is None:
        mon = SafetyMonitor(lim, T, np.full(3, np.nan), np.array([1.0, 0, 0, 0]))
        mon.fault("no_feedback_at_start", 0)
        return LoopResult(mon.state, mon.stop_reason, 0, -1, dict(mon.first_fault), dict(mon.fault_counts),
                          timing_summary([], [], [], []), {"robot": _counters(robot), "sensor": _counters(sensor)},
                          {}, log)
    mon = SafetyMonitor(lim, T, np.asarray(first.pose_p, float).copy(),
                        np.asarray(first.pose_q, float) / np.linalg.norm(first.pose_q))
    counters0 = {"robot": _counters(robot), "sensor": _counters(sensor)}
    robot_last: RobotState = first
    robot_gap = 0
    wrench_last: WrenchSample | None = None
    wrench_gap = 0
    vac_last: VacuumSample | None = None
    vac_gap = 0
    watch = None
    if lim.wrench_seal_check == "on" or (lim.wrench_seal_check == "auto" and vacuum is None):
        watch = SealWatch(lim.seal_watch)
    resync_r, resync_s = _resyncs(robot), _resyncs(sensor)
    tgt_prev, tgt_v = None, np.zeros(3)  # the policy's last position target (m) and its velocity (m/s)
    sent_p, sent_q = None, None
    compiles0: int | None = None
    modes: dict[str, int] = {}
    t0 = clock.now()
    t_prev_start = t0
    k = 0
    cycles_run = 0
    k_end = cfg.cycles

    while True:
        now = clock.now()
        mon.begin_cycle()
        # ---------------- schedule: skip missed periods, never burst
        if now < t_prev_start:
            mon.fault("clock_backwards", k)
        k_due = int(math.floor((now - t0) / T + 1e-9))
        skipped = 0
        if k_due > k:
            skipped = k_due - k
            k = k_due
            if skipped > lim.max_skip_cycles:
                mon.fault("clock_jump", k)
        if k_end is not None and k >= k_end:
            break
        t_prev_start = now
        if on_cycle is not None:
            on_cycle(k)
        wall0 = time.perf_counter()
        i = log.row()
        if stop is not None and mon.state != State.BACKOFF and stop.is_set():
            mon.fault("stop_requested", k)
            mon.stop_reason = f"stop_requested: {getattr(stop, 'reason', None) or 'stop event set'}"
        # ---------------- robot feedback
        with lock:
            rs = robot.read()
        fresh_robot = False
        if rs is not None:
            n_rs = _resyncs(robot)
            if n_rs != resync_r:  # the driver adopted a restarted sequence: start over from it
                resync_r = n_rs
                mon.fault("link_resync", k)
                robot_last = rs
            elif rs.seq <= robot_last.seq and cycles_run > 0:
                mon.fault("robot_stale", k)
            else:
                robot_last, fresh_robot = rs, True
        robot_gap = 0 if fresh_robot else robot_gap + 1
        if cycles_run == 0:
            robot_gap = 0
        if robot_gap > lim.robot_gap_cycles:
            mon.fault("robot_stale", k)
        if not robot_last.running:
            mon.fault("robot_not_running", k)
        if sent_p is not None and fresh_robot:
            if (np.linalg.norm(np.asarray(robot_last.pose_p) - sent_p) > lim.max_tracking_error_m
                    or quat_angle(np.asarray(robot_last.pose_q), sent_q) > lim.max_tracking_error_rad):
                mon.fault("tracking_error", k)
        # ---------------- wrench
        ws_in = sensor.read() if sensor is not None else None
        ws = None
        if ws_in is not None and _resyncs(sensor) != resync_s:
            resync_s = _resyncs(sensor)
            mon.fault("link_resync", k)
            wrench_last = None  # the new sequence starts over
        if ws_in is not None:
            w = np.asarray(ws_in.wrench, dtype=np.float64)
            if w.shape != (6,) or not np.all(np.isfinite(w)):
                mon.fault("wrench_nonfinite", k)
            elif ws_in.saturated:
                mon.fault("wrench_saturated", k)
            elif ws_in.status:
                mon.fault("wrench_status", k)
            elif wrench_last is not None and ws_in.seq <= wrench_last.seq:
                mon.fault("wrench_stale", k)
            else:
                ws = ws_in
                wrench_last = ws_in
                if np.linalg.norm(w[:3]) > lim.max_force_n or np.linalg.norm(w[3:]) > lim.max_torque_nm:
                    mon.fault("overforce", k)
                # the loop's own clock (simulated or real), not the sample stamp: a lock-step rig's
                # stamps are wall time while its physics runs on the simulated clock
                if watch is not None and watch.update(now - t0, w):
                    mon.fault("seal_lost_wrench", k)
        if sensor is not None:
            wrench_gap = 0 if ws is not None else wrench_gap + 1
            if wrench_gap > lim.wrench_gap_cycles:
                mon.fault("wrench_dropout", k)
        # ---------------- vacuum
        vs = vacuum.read() if vacuum is not None else None
        if vs is not None and vac_last is not None and not (vs.stamp > vac_last.stamp):
            vs = None  # stale: not newer than the last sample
        if vs is not None:
            vac_last = vs
            low = lim.seal_min_pressure_pa is not None and not (vs.pressure_pa >= lim.seal_min_pressure_pa)
            if not vs.sealed or low:
                mon.fault("seal_lost", k)
        if vacuum is not None:  # a missing or stale sample is never "sealed"
            vac_gap = 0 if vs is not None else vac_gap + 1
            if vac_gap > lim.vacuum_gap_cycles or vac_last is None:
                mon.fault("vacuum_dropout", k)
        # ---------------- policy
        out = None
        valid = False
        if mon.state in (State.RUNNING, State.HOLD):
            if wd is not None:  # hold command from a helper thread if the policy overruns
                wd.arm(t0 + (k + 1 + cfg.watchdog_periods) * T - clock.now() + time.monotonic(), mon.last_p, mon.last_q)
            try:
                out = policy(robot_last, ws, vs, now - t0)
            except Exception as e:  # noqa: BLE001 - any policy failure is a STOP
                mon.fault("policy_exception", k)
                mon.stop_reason = f"policy_exception: {type(e).__name__}: {e}"
                out = None
            finally:
                if wd is not None:
                    wd.disarm()
            if out is not None:
                modes[out.mode] = modes.get(out.mode, 0) + 1
                c = compile_count() if compile_count is not None else out.info.get("compiles")
                if c is not None:
                    if compiles0 is None or cycles_run < cfg.warmup_cycles:
                        compiles0 = int(c)
                    elif int(c) > compiles0:
                        mon.fault("recompiled", k)
                        compiles0 = int(c)
                # the step limit covers the time since the last send: skipped periods count (capped)
                dt_send = T * (1 + min(skipped, lim.max_skip_cycles))
                if not out.ok:
                    mon.fault("policy_not_ok", k)
                # the step check compares the policy's target with its previous valid one (the sent
                # command is shaped and may lag it); the box, finiteness and unit norm are absolute
                elif validate_command(out.pose_p, out.pose_q, mon.last_p if tgt_prev is None else tgt_prev,
                                      mon.last_q, lim, dt_send, check_step=not cfg.slew_limit) is not None:
                    mon.fault("invalid_command", k)
                else:
                    valid = True
                    p_out = np.asarray(out.pose_p, dtype=np.float64)
                    tgt_v = np.zeros(3) if tgt_prev is None else (p_out - tgt_prev) / dt_send
                    tgt_prev = p_out.copy()
            if valid and mon.clean:
                acc_p, acc_q = out.pose_p, out.pose_q
                if cfg.slew_limit:  # rotation: followed at the rotational speed limit
                    _, acc_q = limit_step(acc_p, acc_q / np.linalg.norm(acc_q), mon.last_p, mon.last_q,
                                          lim.max_speed_m_s * dt_send, lim.max_rot_speed_rad_s * dt_send)
                # translation: shaped to the speed and acceleration (and jerk) limits, both modes
                acc_p, _ = limit_accel(acc_p, mon.last_p, mon.last_v, dt_send, lim.max_speed_m_s,
                                       lim.max_accel_m_s2, target_v=tgt_v, last_a=mon.last_a,
                                       max_jerk=lim.max_jerk_m_s3)
                mon.accept(acc_p, acc_q, dt_send)
        # ---------------- command
        cmd_p, cmd_q = mon.command(k)
        with lock:
            sent = bool(robot.command(cmd_p, cmd_q))
        if mon.state != State.STOP:
            mon.note_refused(not sent, k)
        if sent:
            sent_p, sent_q = cmd_p.copy(), cmd_q.copy()
        compute = time.perf_counter() - wall0
        end = clock.now()
        deadline_miss = (end - t0) > (k + 1) * T + 1e-12
        log.set(
            i, cycle=k, t=now - t0, lateness=now - t0 - k * T, compute=compute, skipped=skipped,
            deadline_miss=deadline_miss,
            robot_p=robot_last.pose_p, robot_q=robot_last.pose_q, robot_seq=robot_last.seq,
            robot_fresh=fresh_robot, robot_running=robot_last.running,
            wrench_fresh=ws is not None,
            policy_ok=bool(out is not None and out.ok), cmd_p=cmd_p, cmd_q=cmd_q, cmd_sent=sent,
            state=int(mon.state),
            fault=FAULT_CODES[mon.faults_this_cycle[0]] if mon.faults_this_cycle else 0,
            n_faults=len(mon.faults_this_cycle),
        )
        if wrench_last is not None:
            log.set(i, wrench=wrench_last.wrench, wrench_seq=wrench_last.seq, wrench_status=wrench_last.status,
                    wrench_saturated=wrench_last.saturated)
        if vac_last is not None:
            log.set(i, vacuum_pa=vac_last.pressure_pa, sealed=vac_last.sealed)
        if out is not None:
            p_ = np.asarray(out.pose_p, dtype=np.float64)
            q_ = np.asarray(out.pose_q, dtype=np.float64)
            if p_.shape == (3,) and q_.shape == (4,):
                log.set(i, policy_p=p_, policy_q=q_)
        cycles_run += 1
        if progress is not None:
            progress(1 + skipped)
        if mon.state == State.STOP:
            with lock:
                robot.stop()
            break
        # ---------------- wait for the next period
        k += 1
        t_next = t0 + k * T
        if clock.simulated:
            clock.sleep_until(t_next)
            plant.advance(max(0.0, clock.now() - now))  # simulated time from this cycle's start to the next
        else:
            clock.sleep_until(t_next)

    arr = log.arrays()
    timing = timing_summary(arr["compute"], arr["lateness"], arr["deadline_miss"], arr["skipped"])
    return LoopResult(
        final_state=mon.state,
        stop_reason=mon.stop_reason,
        cycles_run=cycles_run,
        last_cycle=k,
        first_fault=dict(mon.first_fault),
        fault_counts=dict(mon.fault_counts),
        timing=timing,
        counters=(counters := {"robot": _counters(robot), "sensor": _counters(sensor)}),
        modes=modes,
        log=log,
        counters_run={link: _counter_delta(counters[link], counters0[link]) for link in counters},
        watchdog_sends=0 if wd is None else wd.sends,
    )


# ---------------------------------------------------------------------- simple policies
def make_hold_policy(p, q) -> Policy:
    """A policy that always commands the pose ``(p (m), q (w-first))``."""
    p = np.asarray(p, dtype=np.float64).copy()
    q = np.asarray(q, dtype=np.float64).copy()

    def policy(robot, wrench, vacuum, now):
        return PolicyOutput(p, q, True, "hold")

    return policy


def circle_policy(center_p, q, radius_m: float = 0.002, period_s: float = 2.0) -> Policy:
    """A policy tracing a horizontal circle of ``radius_m`` (m) every ``period_s`` (s) about ``center_p``.

    It starts at the centre and ramps the radius in over one period, so its first
    command equals the start pose (no step).
    """
    c = np.asarray(center_p, dtype=np.float64).copy()
    q = np.asarray(q, dtype=np.float64).copy()

    def policy(robot, wrench, vacuum, now):
        r = radius_m * min(1.0, now / period_s)
        a = 2 * np.pi * now / period_s
        return PolicyOutput(c + r * np.array([np.cos(a) - 1.0, np.sin(a), 0.0]) , q, True, "circle")

    return policy

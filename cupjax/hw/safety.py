"""The host loop's safety state machine, its limits and its fault table.

States (``State``)::

    RUNNING ──HOLD-level fault──▶ HOLD ──(fault persists > hold_max_cycles)──▶ STOP
       │  ▲                        │
       │  └──── a clean cycle ─────┘
       ├──seal lost──▶ BACKOFF ──(retreat of backoff_distance_m done)──▶ STOP
       └──STOP-level fault──────────────────────────────────────────────▶ STOP (latched)

* RUNNING: the policy's command is validated and sent.
* HOLD: the **last safe command** (the last validated one) is re-sent; the policy
  keeps being called, and one clean cycle (no fault, ok, valid command) returns to
  RUNNING.  Bounded: more than ``hold_max_cycles`` cycles in HOLD → STOP.
* BACKOFF (seal lost): a straight retreat along the tool axis (−z of the flange, away
  from the object) of ``backoff_distance_m`` at ≤ ``backoff_speed_m_s``, then STOP.
* STOP: latched; the loop sends the last safe command once more, calls
  ``robot.stop()`` (hold still, refuse motion) and ends.  No automatic retry.

Every fault name, its reaction and what detects it is in :data:`FAULTS`.  All
limits are SI (m, rad, N, N·m, s); per-cycle limits are speeds × period.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from cupjax.hw.seal_watch import SealWatchConfig

__all__ = ["State", "FAULTS", "FAULT_CODES", "SafetyLimits", "SafetyMonitor", "validate_command", "quat_angle",
           "tool_axis", "slerp_limited", "limit_step", "limit_accel", "workspace_for_task"]


class State(IntEnum):
    RUNNING = 0
    HOLD = 1
    BACKOFF = 2
    STOP = 3


# fault name -> (reaction, what detects it)
FAULTS: dict[str, tuple[State, str]] = {
    "wrench_nonfinite": (State.HOLD, "NaN/Inf in the wrench sample; the sample is discarded"),
    "wrench_saturated": (State.STOP, "sensor reports saturation (status bit or reading beyond its rated range)"),
    "wrench_status": (State.HOLD, "non-zero sensor status word; the sample is discarded"),
    "wrench_stale": (State.HOLD, "wrench sequence number not newer than the last accepted one"),
    "wrench_dropout": (State.HOLD, "no new wrench for more than wrench_gap_cycles cycles"),
    "overforce": (State.STOP, "|f| > max_force_n or |τ| > max_torque_nm"),
    "robot_stale": (State.HOLD, "no new robot feedback for more than robot_gap_cycles cycles, or seq not newer"),
    "robot_not_running": (State.STOP, "robot reports motors off / RAPID stopped (RobotState.running False)"),
    "robot_refused": (State.HOLD, "robot.command returned False (STOP after refuse_max_cycles in a row)"),
    "robot_refused_persistent": (State.STOP, "more than refuse_max_cycles consecutive refusals"),
    "tracking_error": (State.STOP, "measured pose further than max_tracking_error_m/_rad from the last command"),
    "policy_not_ok": (State.HOLD, "policy returned ok=False (infeasible or unconverged QP)"),
    "policy_exception": (State.STOP, "policy raised an exception"),
    "invalid_command": (State.HOLD, "command not finite, quaternion not unit, outside the workspace box, or a step over the per-cycle speed / acceleration / jerk limits"),
    "seal_lost": (State.BACKOFF, "vacuum sensor reports no seal (or pressure below seal_min_pressure_pa)"),
    "seal_lost_wrench": (State.BACKOFF, "the cup's axial pull collapsed (cupjax.hw.seal_watch: F_z dropped by ≥ seal_watch.drop_n within window_s, for confirm_s)"),
    "vacuum_dropout": (State.HOLD, "vacuum sensor configured but no new (newer-stamped) sample for more than vacuum_gap_cycles cycles: never taken as sealed"),
    "link_resync": (State.HOLD, "a driver re-synchronised to a peer that restarted its sequence (one cycle held, then the new sequence is used)"),
    "stop_requested": (State.STOP, "SIGINT / SIGTERM, StopRequest.request_stop() or the stop file (a BACKOFF retreat in progress completes first)"),
    "recompiled": (State.STOP, "the compile counter increased after warm-up"),
    "clock_backwards": (State.STOP, "the loop clock went backwards"),
    "clock_jump": (State.HOLD, "the loop woke more than max_skip_cycles periods late (cycles are skipped, never burst)"),
    "hold_timeout": (State.STOP, "HOLD lasted more than hold_max_cycles cycles"),
    "no_feedback_at_start": (State.STOP, "no robot feedback within start_timeout_s"),
}
FAULT_CODES: dict[str, int] = {name: i + 1 for i, name in enumerate(FAULTS)}  # 0 = no fault


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the loop enforces (SI units; per-cycle limits derive from speeds × period).

    workspace_lo, workspace_hi: box of allowed flange positions in world (m).
    max_speed_m_s: commanded translational speed limit (m/s) → per-cycle step.
    max_rot_speed_rad_s: commanded rotational speed limit (rad/s) → per-cycle step.
    quat_norm_tol: allowed | |q| − 1 | of a commanded quaternion.
    max_force_n, max_torque_nm: wrench magnitude limits (N, N·m).
    wrench_gap_cycles: consecutive cycles without a new wrench tolerated in RUNNING.
    robot_gap_cycles: consecutive cycles without new robot feedback tolerated.
    hold_max_cycles: longest HOLD before STOP.
    refuse_max_cycles: consecutive refused commands before STOP.
    max_tracking_error_m, max_tracking_error_rad: measured vs last-sent command.
    backoff_distance_m, backoff_speed_m_s: seal-loss retreat along −z of the flange.
    seal_min_pressure_pa: if set, vacuum below this gauge pressure (Pa) = seal lost.
    max_skip_cycles: a wake-up later than this many periods is a clock fault.
    max_accel_m_s2: commanded translational acceleration limit (m/s²): the change of the
        commanded velocity between two sent commands (policy commands; HOLD and STOP re-send
        the last safe pose, an immediate stop).  With the loop's slew limit the command is
        shaped to it (braking included); without, a command over it is refused.
    max_jerk_m_s3: commanded translational jerk limit (m/s³) or None (off): a command whose
        acceleration changes by more than ``max_jerk_m_s3 · T`` is refused (checked, not shaped).
    vacuum_gap_cycles: cycles without a new vacuum sample tolerated when a vacuum sensor is
        configured (a missing or stale sample is never "sealed").
    wrench_seal_check: the wrench-only seal-loss detector (``cupjax.hw.seal_watch``): "auto"
        (on when the loop has no vacuum sensor), "on", "off".
    seal_watch: its settings (``SealWatchConfig``: drop N, window s, confirm s).
    """

    workspace_lo: tuple[float, float, float] = (-1.0, -1.0, -0.005)
    workspace_hi: tuple[float, float, float] = (1.0, 1.0, 1.5)
    max_speed_m_s: float = 0.25
    max_rot_speed_rad_s: float = 1.5
    quat_norm_tol: float = 1e-3
    max_force_n: float = 60.0
    max_torque_nm: float = 5.0
    wrench_gap_cycles: int = 2
    robot_gap_cycles: int = 3
    hold_max_cycles: int = 25
    refuse_max_cycles: int = 3
    max_tracking_error_m: float = 0.02
    max_tracking_error_rad: float = 0.2
    backoff_distance_m: float = 0.02
    backoff_speed_m_s: float = 0.05
    seal_min_pressure_pa: float | None = None
    max_skip_cycles: int = 5
    max_accel_m_s2: float = 10.0
    max_jerk_m_s3: float | None = None
    vacuum_gap_cycles: int = 3
    wrench_seal_check: str = "auto"
    seal_watch: SealWatchConfig = field(default_factory=SealWatchConfig)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_lo, float), np.asarray(self.workspace_hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError(f"workspace box must satisfy lo < hi on each axis (m), got {self.workspace_lo} / {self.workspace_hi}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"workspace box must be finite (m), got {self.workspace_lo} / {self.workspace_hi}")
        if self.wrench_seal_check not in ("auto", "on", "off"):
            raise ValueError(f"wrench_seal_check must be 'auto', 'on' or 'off', got {self.wrench_seal_check!r}")
        if self.max_jerk_m_s3 is not None and not (np.isfinite(self.max_jerk_m_s3) and self.max_jerk_m_s3 > 0):
            raise ValueError(f"SafetyLimits.max_jerk_m_s3 must be positive (m/s³) or None, got {self.max_jerk_m_s3}")
        for name in ("max_speed_m_s", "max_rot_speed_rad_s", "max_force_n", "max_torque_nm", "max_accel_m_s2",
                     "backoff_speed_m_s", "max_tracking_error_m", "max_tracking_error_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"SafetyLimits.{name} must be positive and finite, got {v}")
        if self.backoff_distance_m < 0:
            raise ValueError(f"backoff_distance_m must be ≥ 0 (m), got {self.backoff_distance_m}")
        for name in ("wrench_gap_cycles", "robot_gap_cycles", "hold_max_cycles", "refuse_max_cycles", "max_skip_cycles",
                     "vacuum_gap_cycles"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"SafetyLimits.{name} must be ≥ 0 cycles")


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Rotation angle (rad) between two unit quaternions (sign-invariant)."""
    d = abs(float(np.dot(q1, q2)) / (np.linalg.norm(q1) * np.linalg.norm(q2)))
    return 2.0 * float(np.arccos(min(1.0, d)))


def tool_axis(q: np.ndarray) -> np.ndarray:
    """The flange z axis in world (third column of R(q)) for a w-first unit quaternion.

    Plain numpy on purpose: the loop must never dispatch JAX work (a first call
    compiles for hundreds of ms).  Equals ``cupjax.core.spatial.quat_to_matrix(q)[:, 2]``.
    """
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def slerp_limited(q0: np.ndarray, q1: np.ndarray, max_angle: float) -> np.ndarray:
    """The unit quaternion on the shortest arc from ``q0`` towards ``q1`` (w-first), at most
    ``max_angle`` (rad) from ``q0``; ``q1`` itself (normalised) if it is closer.  Plain numpy."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    ang = 2 * np.arccos(min(1.0, d))
    if ang <= max_angle or ang < 1e-12:
        return q1 / np.linalg.norm(q1)
    s = max_angle / ang
    th = np.arccos(min(1.0, d))
    q = (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)
    return q / np.linalg.norm(q)


def limit_step(p, q, last_p, last_q, max_step_m: float, max_angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Slew-rate limit: the pose reached from ``(last_p, last_q)`` towards ``(p, q)`` moving at
    most ``max_step_m`` (m, straight line) and ``max_angle_rad`` (rad, shortest arc).

    Positions in m, w-first unit quaternions; the target itself when it is within both limits.
    Used by the loop's ``slew_limit`` option (a quasi-static controller whose step asks for
    more than one cycle's motion is followed at the speed limits instead of being refused).
    """
    p = np.asarray(p, dtype=np.float64)
    last_p = np.asarray(last_p, dtype=np.float64)
    d = p - last_p
    n = float(np.linalg.norm(d))
    if n > max_step_m:
        p = last_p + d * (max_step_m / n)
    return p, slerp_limited(np.asarray(last_q, dtype=np.float64), np.asarray(q, dtype=np.float64), max_angle_rad)


#: how far below the task's table top (z = 0 of the task frame) the flange may be commanded (m)
TABLE_MARGIN_M = 0.005


def workspace_for_task(table_z: float = 0.0, margin_m: float = TABLE_MARGIN_M, lo_xy=(-1.0, -1.0),
                       hi=(1.0, 1.0, 1.5)) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The workspace box of a task (task frame, m): nothing below the table top ``table_z``
    minus ``margin_m``; ``lo_xy`` / ``hi`` bound the rest.  ValueError for an empty box."""
    if not (np.isfinite(margin_m) and margin_m >= 0):
        raise ValueError(f"table margin must be ≥ 0 (m), got {margin_m}")
    lo = (float(lo_xy[0]), float(lo_xy[1]), float(table_z) - float(margin_m))
    hi = tuple(float(x) for x in hi)
    if not all(a < b for a, b in zip(lo, hi)):
        raise ValueError(f"workspace box must satisfy lo < hi on each axis (m), got {lo} / {hi}")
    return lo, hi  # type: ignore[return-value]


def limit_accel(p, last_p, last_v, dt: float, max_speed: float, max_accel: float, target_v=None,
                last_a=None, max_jerk: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Position reached in ``dt`` (s) from ``last_p`` (m) moving at ``last_v`` (m/s) towards the
    target ``p`` (m) moving at ``target_v`` (m/s, default 0); returns ``(p_new, v_new)``.

    Desired velocity: ``target_v`` plus a correction towards the residual error ``r = p −
    (last_p + target_v · dt)`` of magnitude ``min(|r| / dt, sqrt(max_accel · |r|))`` (the speed
    from which a ``max_accel / 2`` deceleration stops within ``|r|``: no overshoot of a still
    target), capped at ``max_speed``; the velocity then moves towards it by at most
    ``max_accel · dt``.  The new velocity lies between the old one and the (capped) desired
    one, so ``|v_new| ≤ max_speed`` and ``|v_new − last_v| ≤ max_accel · dt`` hold exactly, and
    a target followed at constant velocity within the limits is reproduced exactly.
    ``max_jerk`` (m/s³, with ``last_a`` m/s²): the acceleration first moves towards the
    desired one by at most ``max_jerk · dt`` (then the two bounds above are applied, and the
    jerk bound holds in every cycle where they do not bind).  Plain numpy."""
    p = np.asarray(p, dtype=np.float64)
    last_p = np.asarray(last_p, dtype=np.float64)
    v = np.asarray(last_v, dtype=np.float64)
    vt = np.zeros(3) if target_v is None else np.asarray(target_v, dtype=np.float64)
    r = p - (last_p + vt * dt)
    n = float(np.linalg.norm(r))
    v_d = vt + (r * (min(n / dt, float(np.sqrt(max_accel * n))) / n) if n > 0 else 0.0)
    m = float(np.linalg.norm(v_d))
    if m > max_speed:
        v_d = v_d * (max_speed / m)
    dv = v_d - v
    if max_jerk is not None and last_a is not None:
        a0 = np.asarray(last_a, dtype=np.float64)
        da = dv / dt - a0
        mj = float(np.linalg.norm(da))
        if mj > max_jerk * dt:
            dv = (a0 + da * (max_jerk * dt / mj)) * dt
    m = float(np.linalg.norm(dv))
    if m > max_accel * dt:
        dv = dv * (max_accel * dt / m)
    v_new = v + dv
    m = float(np.linalg.norm(v_new))
    if m > max_speed:
        v_new = v_new * (max_speed / m)
    return last_p + v_new * dt, v_new


def validate_command(p, q, last_p, last_q, limits: SafetyLimits, period: float, check_step: bool = True,
                     last_v=None, last_a=None) -> str | None:
    """Why a command (m, w-first quaternion) must not be sent, or None if it is safe.

    Checks: shapes, finiteness, unit quaternion, workspace box, and (``check_step``) the
    step from the last sent command against ``max_speed_m_s · period`` and
    ``max_rot_speed_rad_s · period``; with ``last_v`` (m/s, the last command's velocity) the
    velocity change against ``max_accel_m_s2 · period``, and with ``last_a`` (m/s²) and
    ``max_jerk_m_s3`` set the acceleration change against ``max_jerk_m_s3 · period``.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.shape != (3,) or q.shape != (4,):
        return f"bad shapes p{p.shape} q{q.shape}"
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return "not finite"
    nq = float(np.linalg.norm(q))
    if abs(nq - 1.0) > limits.quat_norm_tol:
        return f"quaternion norm {nq:.6g}"
    if np.any(p < np.asarray(limits.workspace_lo)) or np.any(p > np.asarray(limits.workspace_hi)):
        return f"position {np.round(p, 4).tolist()} m outside the workspace box"
    if not check_step:
        return None
    step = float(np.linalg.norm(p - last_p))
    if step > limits.max_speed_m_s * period * (1 + 1e-9):
        return f"step {step * 1e3:.3g} mm > {limits.max_speed_m_s * period * 1e3:.3g} mm per cycle"
    ang = quat_angle(q, last_q)
    if ang > limits.max_rot_speed_rad_s * period * (1 + 1e-9):
        return f"rotation step {np.degrees(ang):.3g}° > {np.degrees(limits.max_rot_speed_rad_s * period):.3g}° per cycle"
    if last_v is not None:
        v = (p - np.asarray(last_p, dtype=np.float64)) / period
        a = (v - np.asarray(last_v, dtype=np.float64)) / period
        if float(np.linalg.norm(a)) > limits.max_accel_m_s2 * (1 + 1e-9):
            return f"acceleration {np.linalg.norm(a):.3g} m/s² > {limits.max_accel_m_s2:.3g} m/s²"
        if last_a is not None and limits.max_jerk_m_s3 is not None:
            j = float(np.linalg.norm(a - np.asarray(last_a, dtype=np.float64))) / period
            if j > limits.max_jerk_m_s3 * (1 + 1e-9):
                return f"jerk {j:.3g} m/s³ > {limits.max_jerk_m_s3:.3g} m/s³"
    return None


@dataclass
class SafetyMonitor:
    """Mutable state machine of one run (imperative shell; see the module doc).

    Use per cycle: :meth:`fault` for everything detected, then :meth:`accept` with a
    validated command when the cycle was clean, then :meth:`command` for what to send.
    """

    limits: SafetyLimits
    period: float
    last_p: np.ndarray
    last_q: np.ndarray
    state: State = State.RUNNING
    hold_cycles: int = 0
    refusals: int = 0
    faults_this_cycle: list[str] = field(default_factory=list)
    first_fault: dict[str, int] = field(default_factory=dict)
    fault_counts: dict[str, int] = field(default_factory=dict)
    stop_reason: str | None = None
    last_v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    last_a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _backoff_target: np.ndarray | None = None

    def begin_cycle(self) -> None:
        self.faults_this_cycle = []

    def fault(self, name: str, cycle: int) -> None:
        """Record a fault and apply its reaction (escalate only, STOP latched)."""
        if name not in FAULTS:
            raise ValueError(f"unknown fault {name!r}")
        self.faults_this_cycle.append(name)
        self.fault_counts[name] = self.fault_counts.get(name, 0) + 1
        self.first_fault.setdefault(name, cycle)
        reaction = FAULTS[name][0]
        if self.state == State.STOP:
            return
        if reaction == State.STOP:
            self._stop(name)
        elif reaction == State.BACKOFF:
            if self.state != State.BACKOFF:
                self._start_backoff()
        elif reaction == State.HOLD:
            if self.state == State.BACKOFF:
                if name.startswith("robot"):
                    self._stop(name)  # cannot retreat blind; sensor faults do not matter here
            elif self.state == State.RUNNING:
                self.state = State.HOLD
                self.hold_cycles = 0

    def _stop(self, reason: str) -> None:
        self.state = State.STOP
        self.stop_reason = reason

    def _start_backoff(self) -> None:
        z = tool_axis(self.last_q)
        self._backoff_target = self.last_p - self.limits.backoff_distance_m * z
        self.state = State.BACKOFF

    @property
    def clean(self) -> bool:
        return not self.faults_this_cycle

    def note_refused(self, refused: bool, cycle: int) -> None:
        if refused:
            self.refusals += 1
            self.fault("robot_refused_persistent" if self.refusals > self.limits.refuse_max_cycles else "robot_refused", cycle)
        else:
            self.refusals = 0

    def accept(self, p: np.ndarray, q: np.ndarray, dt: float | None = None) -> None:
        """A clean cycle with a validated command: it becomes the last safe command.
        ``dt`` (s): time since the last send (updates the commanded velocity and acceleration)."""
        if self.state in (State.RUNNING, State.HOLD):
            if dt is not None and dt > 0:
                v = (np.asarray(p, dtype=np.float64) - self.last_p) / dt
                self.last_a = (v - self.last_v) / dt
                self.last_v = v
            self.last_p = np.asarray(p, dtype=np.float64)
            self.last_q = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
            self.state = State.RUNNING
            self.hold_cycles = 0

    def command(self, cycle: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose to send this cycle, after the state machine has advanced."""
        if self.state != State.RUNNING:  # the last safe pose again (or the retreat): not a policy motion
            self.last_v = np.zeros(3)
            self.last_a = np.zeros(3)
        if self.state == State.HOLD:
            self.hold_cycles += 1
            if self.hold_cycles > self.limits.hold_max_cycles:
                self.fault("hold_timeout", cycle)
        elif self.state == State.BACKOFF:
            d = self._backoff_target - self.last_p
            n = float(np.linalg.norm(d))
            step = self.limits.backoff_speed_m_s * self.period
            if n <= step * (1 + 1e-9):
                self.last_p = self._backoff_target.copy()
                self._stop("seal_lost")  # retreat complete
            else:
                self.last_p = self.last_p + d * (step / n)
        return self.last_p, self.last_q

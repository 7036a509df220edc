"""The simulated plant on the MuJoCo C engine, behind the hardware protocols.

:class:`MujocoPlant` owns a MuJoCo model built from a :class:`~cupjax.sim.scene.Scenario`
and a simulated clock.  A host loop talks to it exactly as to hardware:

* ``plant.robot``   — :class:`cupjax.types.Robot` (flange pose feedback at the
  robot rate, pose references, stop),
* ``plant.ft``      — :class:`cupjax.types.WrenchSensor` (noisy wrist wrench at the
  sensor rate, tare),
* ``plant.vacuum``  — :class:`cupjax.types.VacuumSensor` (pressure, sealed flag),

and advances time explicitly with :meth:`MujocoPlant.advance` (faster than real time).
Ground truth — block pose, tilt, table contact forces, the cup's true deformation and
wrench, the seal state — is exposed **only** through :meth:`MujocoPlant.truth`, for
evaluation and logging; a controller must never call it.

Each physics step calls the jitted :func:`cupjax.sim.kernel.substep` (the same JAX
function the MJX plant scans), writes the hand pose to the mocap body and the cup wrench
to ``xfrc_applied`` of the block, then ``mj_step``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cupjax.core import spatial
from cupjax.sim import kernel
from cupjax.sim.scene import Scenario, build_model
from cupjax.sim.sensor import FTSensorModel
from cupjax.types import RobotState, VacuumSample, WrenchSample

__all__ = ["MujocoPlant", "Truth", "packed_substep"]

_STATE = 3 + 9 + 3 + 9 + 7 + 6 + 1  # p_h, R_h, p_t, R_t, qpos, qvel, sealed
_OUT = 3 + 9 + 4 + 6 + 6 + 1 + 1 + 6 + 6  # p_h, R_h, q_h, X, lam, margin, sealed, xfrc, flange


def _kp_pack(kp: kernel.KernelParams) -> tuple[np.ndarray, object, list]:
    leaves, tdef = jax.tree_util.tree_flatten(kp)
    shapes = [np.shape(x) for x in leaves]
    flat = np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in leaves])
    return flat, tdef, shapes


@cache
def _packed_fn(tdef, shapes: tuple):
    sizes = [int(np.prod(s)) for s in shapes]

    def fn(kflat, s):
        leaves, i = [], 0
        for shp, n in zip(shapes, sizes):
            leaves.append(kflat[i:i + n].reshape(shp))
            i += n
        kp = jax.tree_util.tree_unflatten(tdef, leaves)
        p_h, R_h = s[0:3], s[3:12].reshape(3, 3)
        p_t, R_t = s[12:15], s[15:24].reshape(3, 3)
        qpos, qvel, sealed = s[24:31], s[31:37], s[37]
        p2, R2, q2, c = kernel.substep(kp, p_h, R_h, p_t, R_t, qpos, qvel, sealed)
        return jnp.concatenate([p2, R2.ravel(), q2, c.X, c.lam, c.margin[None], c.sealed[None], c.xfrc, c.flange])

    return jax.jit(fn)


def packed_substep(kp: kernel.KernelParams):
    """``(kflat, f)`` with ``f(kflat, state38) -> out43``: the kernel on flat float64 arrays."""
    kflat, tdef, shapes = _kp_pack(kp)
    return jnp.asarray(kflat), _packed_fn(tdef, tuple(shapes))


@dataclass(frozen=True)
class Truth:
    """Ground truth at one instant (SI).  **For evaluation and logging only.**

    time (s); block_pos (3,), block_quat (4, w-first), block_R (3, 3); tilt (rad) about
    world +y; hand_pos, hand_quat: actual flange pose; X (6,): true cup deformation;
    cup_wrench (6,): cup wrench on the object at C' in C' axes (incl. damping);
    seal_margin (N); sealed; seal_break_time (s or None); table_contacts: list of
    (position (3,), force on the block (3,) world); table_normal_force (N, total);
    block_speed (m/s), block_angular_speed (rad/s).
    """

    time: float
    block_pos: np.ndarray
    block_quat: np.ndarray
    block_R: np.ndarray
    tilt: float
    hand_pos: np.ndarray
    hand_quat: np.ndarray
    X: np.ndarray
    cup_wrench: np.ndarray
    seal_margin: float
    sealed: bool
    seal_break_time: float | None
    table_contacts: list
    table_normal_force: float
    block_speed: float
    block_angular_speed: float


class _Robot:
    """Robot protocol adapter."""

    def __init__(self, plant: MujocoPlant):
        self._p = plant
        self._last_seq_read = -1
        self.stopped = False

    def read(self) -> RobotState | None:
        s = self._p._robot_state
        if s is None or s.seq == self._last_seq_read:
            return None
        self._last_seq_read = s.seq
        return s

    def command(self, pose_p: np.ndarray, pose_q: np.ndarray) -> bool:
        if self.stopped:
            return False
        p = np.asarray(pose_p, float).reshape(-1)
        q = np.asarray(pose_q, float).reshape(-1)
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            return False
        n = np.linalg.norm(q)
        if abs(n - 1.0) > 1e-3:
            return False
        self._p._target_p = p.copy()
        self._p._target_R = np.asarray(spatial.quat_to_matrix(q / n))
        return True

    def stop(self) -> None:
        self._p._target_p = self._p._hand_p.copy()
        self._p._target_R = self._p._hand_R.copy()
        self.stopped = True

    def resume(self) -> None:
        """Accept motion again (after :meth:`stop`)."""
        self.stopped = False


class _FT:
    """WrenchSensor protocol adapter."""

    def __init__(self, plant: MujocoPlant):
        self._p = plant
        self._last_seq_read = -1

    def read(self) -> WrenchSample | None:
        s = self._p._ft_sample
        if s is None or s.seq == self._last_seq_read:
            return None
        self._last_seq_read = s.seq
        return s

    def tare(self) -> None:
        self._p.sensor_model.tare(self._p._ft_raw)


class _Vacuum:
    """VacuumSensor protocol adapter."""

    def __init__(self, plant: MujocoPlant):
        self._p = plant

    def read(self) -> VacuumSample | None:
        p = self._p
        reading = p._pressure + p._vac_rng.normal(0.0, 50.0)
        return VacuumSample(pressure_pa=float(reading), sealed=bool(reading > 0.5 * p.nominal_pressure), stamp=p.time)


class MujocoPlant:
    """Simulated plant (MuJoCo C engine).  See the module docstring.

    scenario: the experiment; hand_pose: optional start flange pose ``(p (m), q w-first)``,
    default :meth:`Scenario.start_hand_pose`; settle: seconds simulated at construction
    with the hand still, so the block and cup start at rest; the clock is then reset to 0.
    fixture: replace the block by a fixed body (self-supervised collection).
    """

    def __init__(self, scenario: Scenario, hand_pose=None, settle: float = 0.3, fixture: bool = False):

        if not isinstance(scenario, Scenario):
            raise TypeError(f"scenario must be a cupjax.sim.Scenario, got {type(scenario).__name__}")
        self.scenario = sc = scenario
        self.fixture = fixture
        self.model = build_model(sc, fixture=fixture)
        self.data = mujoco.MjData(self.model)
        self._mj = mujoco
        self._bid = -1 if fixture else self.model.body("block").id
        self._site = self.model.site("contact").id
        self._table_gid = self.model.geom("table").id
        self._block_gid = -1 if fixture else self.model.geom("block").id
        self.kp = kernel.kernel_params(sc)
        self._kflat, self._fn = packed_substep(self.kp)
        p0, q0 = sc.start_hand_pose() if hand_pose is None else hand_pose
        self._hand_p = np.asarray(p0, float).copy()
        self._hand_R = np.asarray(spatial.quat_to_matrix(np.asarray(q0, float)))
        self._target_p = self._hand_p.copy()
        self._target_R = self._hand_R.copy()
        self.data.mocap_pos[0] = self._hand_p
        self.data.mocap_quat[0] = np.asarray(q0, float) / np.linalg.norm(q0)
        mujoco.mj_forward(self.model, self.data)
        self._sealed = 1.0
        self.seal_break_time: float | None = None
        self._last: np.ndarray | None = None
        self._k = 0  # physics steps since t = 0
        self._t0_steps = 0
        self.sensor_model = FTSensorModel(seed=int(sc.sensor_seed))
        self._vac_rng = np.random.default_rng(int(sc.sensor_seed) + 7919)
        r = float(sc.seal.radius)
        self.nominal_pressure = float(sc.seal.vacuum_force) / (math.pi * r * r)  # Pa
        self._pressure = self.nominal_pressure
        self._ft_sample: WrenchSample | None = None
        self._ft_raw = np.zeros(6)
        self._ft_seq = 0
        self._robot_state: RobotState | None = None
        self._robot_seq = 0
        self._sensor_every = int(round(sc.sensor_dt / sc.physics_dt))
        self._robot_every = int(round(sc.robot_dt / sc.physics_dt))
        self.robot = _Robot(self)
        self.ft = _FT(self)
        self.vacuum = _Vacuum(self)
        self.steps_total = 0
        if fixture:
            self._fix_qpos = np.concatenate([self.data.xpos[self.model.body("fixture").id],
                                             self.data.xquat[self.model.body("fixture").id]])
        # tare the sensor with the cup free of load (as on hardware, before contact)
        self.sensor_model.tare(np.mean([self.sensor_model.raw(np.zeros(6))[0] for _ in range(200)], axis=0))
        n_settle = int(round(settle / sc.physics_dt))
        for _ in range(n_settle):
            self._physics_step()
        self._t0_steps = self.steps_total
        self._k = 0
        self.seal_break_time = None if self._sealed > 0 else 0.0
        self._emit_robot()
        self._emit_ft()

    # ---------------------------------------------------------------- clock
    @property
    def time(self) -> float:
        """Simulated time since the end of the settle phase (s)."""
        return self._k * float(self.scenario.physics_dt)

    @property
    def dt(self) -> float:
        """Physics step (s)."""
        return float(self.scenario.physics_dt)

    @property
    def control_dt(self) -> float:
        """The scenario's control period (s)."""
        return float(self.scenario.control_dt)

    def advance(self, duration: float) -> None:
        """Simulate ``duration`` seconds (rounded to whole physics steps)."""
        n = int(round(float(duration) / self.dt))
        if n < 0:
            raise ValueError(f"advance: duration must be ≥ 0, got {duration}")
        for _ in range(n):
            self._physics_step()
            self._k += 1
            if self._k % self._sensor_every == 0:
                self._emit_ft()
            if self._k % self._robot_every == 0:
                self._emit_robot()

    # ---------------------------------------------------------------- physics
    def _block_state(self) -> tuple[np.ndarray, np.ndarray]:
        if self.fixture:
            return self._fix_qpos, np.zeros(6)
        return self.data.qpos[:7], self.data.qvel[:6]

    def _physics_step(self) -> None:
        qpos, qvel = self._block_state()
        s = np.concatenate([self._hand_p, self._hand_R.ravel(), self._target_p, self._target_R.ravel(),
                            qpos, qvel, [self._sealed]])
        out = np.asarray(self._fn(self._kflat, s))
        self._last = out
        self._hand_p = out[0:3].copy()
        self._hand_R = out[3:12].reshape(3, 3).copy()
        self.data.mocap_pos[0] = self._hand_p
        self.data.mocap_quat[0] = out[12:16]
        sealed = float(out[29])
        if sealed < self._sealed and self.seal_break_time is None:
            self.seal_break_time = self.time
        self._sealed = sealed
        if not self.fixture:
            self.data.xfrc_applied[self._bid] = out[30:36]
        self._mj.mj_step(self.model, self.data)
        self.steps_total += 1
        target = self.nominal_pressure if self._sealed > 0 else 0.0
        self._pressure += (target - self._pressure) * min(1.0, self.dt / 0.02)

    def _emit_ft(self) -> None:
        flange = self._last[36:42] if self._last is not None else np.zeros(6)
        raw, sat = self.sensor_model.raw(flange)
        fc = float(self.scenario.ft_lowpass_hz)
        if fc > 0:  # the sensor's on-board first-order low-pass (exact discretisation)
            a = 1.0 - math.exp(-2.0 * math.pi * fc * float(self.scenario.sensor_dt))
            self._ft_lp = raw if getattr(self, "_ft_lp", None) is None else self._ft_lp + a * (raw - self._ft_lp)
            raw = self._ft_lp
        self._ft_raw = raw
        self._ft_seq += 1
        self._ft_sample = WrenchSample(wrench=raw - self.sensor_model.offset, stamp=self.time, seq=self._ft_seq,
                                       status=0, saturated=sat)

    def _emit_robot(self) -> None:
        self._robot_seq += 1
        q = self._last[12:16].copy() if self._last is not None else np.asarray(spatial.matrix_to_quat(self._hand_R))
        self._robot_state = RobotState(pose_p=self._hand_p.copy(), pose_q=q, stamp=self.time, seq=self._robot_seq,
                                       running=not self.robot.stopped)

    # ---------------------------------------------------------------- re-engage (collection)
    def reseal(self) -> None:
        """Vacuum back on: the cup seals again at its current pose (collection re-engagement)."""
        self._sealed = 1.0
        self.seal_break_time = None
        self._pressure = self.nominal_pressure

    # ---------------------------------------------------------------- ground truth
    def truth(self) -> Truth:
        """Ground truth now.  **Evaluation / logging only — never for the controller.**"""
        mj = self._mj
        out = self._last
        qpos, qvel = self._block_state()
        R = np.asarray(spatial.quat_to_matrix(qpos[3:7]))
        contacts, fn_total = [], 0.0
        if not self.fixture:
            f6 = np.zeros(6)
            for i in range(self.data.ncon):
                c = self.data.contact[i]
                if {int(c.geom1), int(c.geom2)} != {self._table_gid, self._block_gid}:
                    continue
                mj.mj_contactForce(self.model, self.data, i, f6)
                frame = np.asarray(c.frame).reshape(3, 3)  # rows: normal, tangents (world)
                f_world = frame.T @ f6[:3]
                if int(c.geom1) == self._block_gid:  # force is on geom2 from geom1 → flip
                    f_world = -f_world
                contacts.append((np.asarray(c.pos).copy(), f_world))
                fn_total += float(f6[0])
        return Truth(
            time=self.time,
            block_pos=np.asarray(qpos[:3]).copy(),
            block_quat=np.asarray(qpos[3:7]).copy(),
            block_R=R,
            tilt=float(np.arctan2(R[0, 2], R[2, 2])),
            hand_pos=self._hand_p.copy(),
            hand_quat=np.asarray(spatial.matrix_to_quat(self._hand_R)),
            X=out[16:22].copy(),
            cup_wrench=out[22:28].copy(),
            seal_margin=float(out[28]),
            sealed=bool(self._sealed > 0),
            seal_break_time=self.seal_break_time,
            table_contacts=contacts,
            table_normal_force=fn_total,
            block_speed=float(np.linalg.norm(qvel[:3])),
            block_angular_speed=float(np.linalg.norm(qvel[3:6])),
        )

    def warnings(self) -> dict:
        """MuJoCo's warning counters (name → count); all zero in a healthy run."""
        names = [n for n in self._mj.mjtWarning.__members__ if n != "mjNWARNING"]
        return {n: int(self.data.warning[i].number) for i, n in enumerate(names)}

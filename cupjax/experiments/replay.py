"""Replay of recorded runs through the library's state estimator (paper §5).

Input: a recorded run — robot (flange) poses and wrist wrenches per control step —
either one of the paper's hardware ROS 1 bags (``../shared/data/paper-hardware/runs``,
mm and N·mm, frames in ``docs/replay.md`` §Hardware logs) or the project's own run log
(``cupjax.hw.log``, schema ``cupjax.runlog/1``, SI).  Output: one estimation QP per
recorded step (``cupjax.core.estimate.estimate``), starting from the object at rest on the
table, with a cup model that has ``local_fit(W) -> (K, X')`` (the paper's real
calibration: ``LocalLinearCup.fit(read_paper_json(...))``), and the
estimated tilt beside the paper's own recorded estimate.

Layers:

* imperative shell (numpy, files): :func:`load_bag_run`, :func:`load_log_run` return a
  :class:`HardwareRun` in SI (m, rad, N, N·m; quaternions w-first; task-origin world
  frame), refusing inputs whose topics/keys are missing or whose magnitudes look like
  the wrong unit;
* pure core (JAX): :func:`replay_scan` — a jitted ``lax.scan`` of the estimation step
  over the recorded hand poses and cup wrenches; :func:`start_offset`;
* :func:`replay_run` glues them and returns a JSON-able summary (angles in degrees,
  the only non-SI numbers, named ``*_deg``).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core import estimate as _E
from cupjax.core import observer as _obs
from cupjax.core import qp as _qp
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.controller_params import ControllerParams
from cupjax.core.cup_accuracy import force_error_prior
from cupjax.core.spatial import Pose
from cupjax.core.task import Task, TaskFile
from cupjax.hw.log import load_log
from cupjax.io.bags import list_topics, pair_by_time, read_bag

__all__ = ["HardwareRun", "ReplayTrace", "load_bag_run", "load_log_run", "load_run", "cup_wrench",
           "start_offset", "replay_scan", "replay_run", "observer_params", "HEIGHT_PRIOR", "HEIGHT_NOISE", "BAG_TOPICS"]

#: topics of the paper's closed-loop hardware bags
BAG_TOPICS = {"wrench": "wrench", "robot": "robot position", "object": "object position"}

MM = 1e-3


class HardwareRun(NamedTuple):
    """A recorded run in SI (imperative-shell container of numpy arrays).

    name: a label (the file stem).  source: the file.  kind: ``"bag"`` or ``"runlog"``.
    t: (N,) s since the first step.
    hand_p: (N, 3) m, the robot pose's position in the task-origin (world) frame, or None
      (the open-loop bags carry no pose).  hand_q: (N, 4) its orientation, w-first, or None.
    wrench: (N, 6) (N, N·m), the recorded wrench in **tool axes**; its moment is taken
      about ``wrench_point``: ``"lip"`` (the undeformed cup lip, flange + L along tool z:
      the paper's bags) or ``"flange"`` (the flange origin: the project's run logs).
    paper_p: (N, 3) m, the paper's own object-pose estimate (task-origin frame), or None.
    paper_q: (N, 4) its orientation (w-first), or None.
    meta: JSON-able facts read off the file (frame ids, pairing, stamps).
    """

    name: str
    source: str
    kind: str
    t: np.ndarray
    hand_p: np.ndarray | None
    hand_q: np.ndarray | None
    wrench: np.ndarray
    wrench_point: str
    paper_p: np.ndarray | None
    paper_q: np.ndarray | None
    meta: dict

    @property
    def has_pose(self) -> bool:
        return self.hand_p is not None

    @property
    def steps(self) -> int:
        return int(self.wrench.shape[0])


# ------------------------------------------------------------------------------------------
# unit checks (by magnitude)

def _check_quat(q: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(q, axis=1)
    bad = np.nonzero(~np.isfinite(n) | (np.abs(n - 1.0) > 1e-2))[0]
    if bad.size:
        raise ValueError(f"{what}: quaternion(s) of non-unit norm at step(s) {bad[:10].tolist()} "
                         f"(norms {n[bad[:3]].round(4).tolist()})")
    return q / n[:, None]


def _check_finite(a: np.ndarray, what: str) -> None:
    bad = np.nonzero(~np.all(np.isfinite(a), axis=1))[0]
    if bad.size:
        raise ValueError(f"{what}: NaN/Inf at step(s) {bad[:10].tolist()}")


def check_robot_mm(position_mm: np.ndarray, what: str) -> None:
    """Refuse robot positions (robot base frame) that do not look like millimetres.

    An IRB 120 tool point is 100–600 mm from the base; a median norm below 5 means the
    numbers are metres."""
    med = float(np.median(np.linalg.norm(position_mm, axis=1)))
    if med < 5.0:
        raise ValueError(f"{what}: positions have median norm {med:.4g}, which looks like metres; "
                         "the paper's bags are in mm")


def check_object_mm(position_mm: np.ndarray, half_height_mm: float, what: str) -> None:
    """Refuse object positions (task-origin frame) that do not look like millimetres:
    the first one is the block at rest, its centre ``lz`` mm above the table."""
    z0 = float(position_mm[0, 2])
    if abs(z0 - half_height_mm) > 0.5 * half_height_mm:
        hint = " (this looks like metres; the paper's bags are in mm)" if abs(z0 * 1e3 - half_height_mm) < 0.5 * half_height_mm else ""
        raise ValueError(f"{what}: the first object position has z = {z0:.4g}, expected the block's "
                         f"half height {half_height_mm:.4g} mm above the table{hint}")


def check_wrench_nmm(wrench: np.ndarray, what: str) -> None:
    """Refuse wrenches whose torques do not look like N·mm.

    The moment arm p90|τ| / p90|f| of a cup wrench is millimetres to centimetres: below
    0.5 (mm) the torques are N·m; above 1000 the forces are not N."""
    fn = np.percentile(np.linalg.norm(wrench[:, :3], axis=1), 90)
    tn = np.percentile(np.linalg.norm(wrench[:, 3:], axis=1), 90)
    if fn > 0.5 and tn < 0.5 * fn:
        raise ValueError(f"{what}: torques (p90 {tn:.4g}) are below 0.5 mm × the forces (p90 {fn:.4g} N): "
                         "this looks like N·m; the paper's bags record N·mm")
    if fn > 0.0 and tn > 1000.0 * max(fn, 0.5):
        raise ValueError(f"{what}: torques (p90 {tn:.4g}) exceed 1000 mm × the forces (p90 {fn:.4g}): "
                         "implausible units (forces must be N, torques N·mm)")


# ------------------------------------------------------------------------------------------
# loaders

def load_bag_run(path: str | Path, task_file: TaskFile, *, max_dt: float = 0.05) -> HardwareRun:
    """Load one of the paper's hardware bags into SI (see ``docs/replay.md``).

    Topics: ``wrench`` (WrenchStamped, N and N·mm, tool axes, moment about the cup lip),
    ``robot position`` (PoseStamped, the flange in the robot base frame, mm) and
    ``object position`` (PoseStamped, the paper's estimate of the block centre in the task
    frame, mm).  A bag with ``wrench`` only (the open-loop runs) loads with
    ``hand_p = paper_p = None``.  Topics are paired step by step by header stamp
    (≤ ``max_dt`` s).  The robot position is moved into the task frame by subtracting
    ``task_file.origin`` (the robot base and the task frame are axis-aligned).
    Raises ValueError naming what is missing or mis-scaled.
    """

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag file not found: {path}")
    topics = list_topics(path)
    if BAG_TOPICS["wrench"] not in topics:
        raise ValueError(f"{path}: no {BAG_TOPICS['wrench']!r} topic (WrenchStamped); the bag has "
                         f"{sorted(topics)}")
    has_robot, has_obj = BAG_TOPICS["robot"] in topics, BAG_TOPICS["object"] in topics
    if has_robot != has_obj:
        missing = BAG_TOPICS["object"] if has_robot else BAG_TOPICS["robot"]
        raise ValueError(f"{path}: topic {missing!r} is missing (a closed-loop bag has "
                         f"{sorted(BAG_TOPICS.values())}; the bag has {sorted(topics)})")
    want = [BAG_TOPICS["wrench"]] + ([BAG_TOPICS["robot"], BAG_TOPICS["object"]] if has_robot else [])
    tr = read_bag(path, want)
    w = tr[BAG_TOPICS["wrench"]]
    if len(w.t) == 0:
        raise ValueError(f"{path}: the {BAG_TOPICS['wrench']!r} topic has no messages")
    wr = w.wrench
    _check_finite(wr, f"{path}: topic 'wrench'")
    check_wrench_nmm(wr, f"{path}: topic 'wrench'")
    meta: dict[str, Any] = {"wrench_frame_id": w.frame_id, "wrench_messages": int(len(w.t))}
    hand_p = hand_q = paper_p = paper_q = None
    t = w.t
    if has_robot:
        r, o = tr[BAG_TOPICS["robot"]], tr[BAG_TOPICS["object"]]
        ir, iw = pair_by_time(r.t, w.t, max_dt)
        if ir.size < 2:
            raise ValueError(f"{path}: fewer than 2 robot-pose/wrench pairs within {max_dt} s")
        io, jr = pair_by_time(o.t, r.t[ir], max_dt)
        if io.size != ir.size:
            raise ValueError(f"{path}: {ir.size - io.size} robot pose(s) have no object pose within {max_dt} s")
        ir, iw = ir[jr], iw[jr]
        meta.update(robot_frame_id=r.frame_id, object_frame_id=o.frame_id, robot_messages=int(len(r.t)),
                    object_messages=int(len(o.t)), paired_steps=int(ir.size),
                    max_stamp_gap_robot_wrench_s=float(np.max(np.abs(r.t[ir] - w.t[iw]))),
                    max_stamp_gap_robot_object_s=float(np.max(np.abs(r.t[ir] - o.t[io]))))
        rp, op = r.position[ir], o.position[io]
        _check_finite(rp, f"{path}: topic 'robot position'")
        _check_finite(op, f"{path}: topic 'object position'")
        check_robot_mm(rp, f"{path}: topic 'robot position'")
        check_object_mm(op, float(task_file.task.half_sizes[2]) / MM, f"{path}: topic 'object position'")
        hand_q = _check_quat(r.quat[ir], f"{path}: topic 'robot position'")
        paper_q = _check_quat(o.quat[io], f"{path}: topic 'object position'")
        hand_p = rp * MM - np.asarray(task_file.origin)
        paper_p = op * MM
        wr, t = wr[iw], r.t[ir]
        if task_file.start_p is not None:
            meta["start_minus_actual_start_mm"] = ((rp[0] * MM - task_file.start_p) / MM).round(3).tolist()
    return HardwareRun(path.stem, str(path), "bag", t - t[0], hand_p, hand_q,
                       wr * np.r_[1.0, 1.0, 1.0, MM, MM, MM], "lip", paper_p, paper_q, meta)


def load_log_run(path: str | Path) -> HardwareRun:
    """Load the project's run log (``cupjax.hw.log``, SI): the rows with a finite robot pose
    and wrench.  The pose is the flange in the controller's world (the task frame); the
    wrench is the cup's wrench on the flange at the flange, flange axes."""

    path = Path(path)
    d = load_log(path)
    ok = (np.all(np.isfinite(d["robot_p"]), 1) & np.all(np.isfinite(d["robot_q"]), 1)
          & np.all(np.isfinite(d["wrench"]), 1))
    if ok.sum() < 2:
        raise ValueError(f"{path}: fewer than 2 rows with both a robot pose and a wrench")
    p, q, w = d["robot_p"][ok], d["robot_q"][ok], d["wrench"][ok]
    med = float(np.median(np.linalg.norm(p, axis=1)))
    if med > 5.0:
        raise ValueError(f"{path}: robot_p has median norm {med:.4g}, which looks like mm; run logs are in m")
    q = _check_quat(q, f"{path}: robot_q")
    t = d["t"][ok]
    meta = {"rows": int(len(d["cycle"])), "used_rows": int(ok.sum()), "rate_hz": float(d["rate_hz"])}
    return HardwareRun(path.stem, str(path), "runlog", t - t[0], p, q, w, "flange", None, None, meta)


def load_run(path: str | Path, task_file: TaskFile) -> HardwareRun:
    """:func:`load_bag_run` for ``.bag`` files, :func:`load_log_run` for ``.npz``."""
    path = Path(path)
    if path.suffix == ".npz":
        return load_log_run(path)
    return load_bag_run(path, task_file)


def cup_wrench(task: Task, run: HardwareRun, sign: float = 1.0) -> np.ndarray:
    """W (N, 6) on the cup at C, C axes (N, N·m) from the recorded wrench.

    The tool axes are the flange axes (= C axes).  ``"lip"``: the recorded moment is
    already about C's origin; ``"flange"``: moved there by ``system.flange_to_cup_wrench``.
    ``sign`` = −1 flips the wrench (for the convention study in ``docs/replay.md``)."""
    w = np.asarray(run.wrench, float)
    if run.wrench_point == "flange":
        w = np.asarray(S.flange_to_cup_wrench(task, jnp.asarray(w)))
    elif run.wrench_point != "lip":
        raise ValueError(f"wrench_point must be 'lip' or 'flange', got {run.wrench_point!r}")
    return sign * w


def start_offset(task: Task, cup: Any, hand_p0, hand_q0, W0, g_o0: Pose | None = None) -> np.ndarray:
    """Tool-frame offset δ (3,) (m) that makes the geometric deformation at the first step
    equal the cup model's deformation at the first wrench (translation part).

    With the flange replaced by ``g_h · (I, δ)``, ``X_p`` changes by −δ, so
    ``δ = X_p(g_o0, g_h0) − X'_p(W0)``.  It absorbs what the logs do not pin down: the
    task origin's height and the tool length (see ``docs/replay.md``)."""
    g_o0 = task.initial_object_pose() if g_o0 is None else g_o0
    g_h0 = sp.pose_from_quat(jnp.asarray(hand_p0), jnp.asarray(hand_q0))
    X_geo = S.deformation(task, g_o0, g_h0)
    _, X_knn = cup.local_fit(jnp.asarray(W0))
    return np.asarray(X_geo[:3] - X_knn[:3])


class ReplayTrace(NamedTuple):
    """Per-step output of :func:`replay_scan` (step 0 is the initial state; SI)."""

    tilt: jnp.ndarray  # (N,) rad, about the pivot axis
    g_o_p: jnp.ndarray  # (N, 3) m
    g_o_q: jnp.ndarray  # (N, 4) w-first
    X: jnp.ndarray  # (N, 6) estimated deformation (m, rad)
    X_knn: jnp.ndarray  # (N, 6) the cup model's deformation at W (m, rad)
    status: jnp.ndarray  # (N,) QP status (step 0: SOLVED by definition)
    iterations: jnp.ndarray  # (N,)
    height: jnp.ndarray  # (N, nβ) the height observer's β̂ after each step (m, m/N); (N, 0) without it


#: the controller's height-observer defaults (``ControllerParams.make``): prior std of
#: (δ table height m, ε contact offset m, ξ offset across the edge m, κ compliance m/N), noise m
HEIGHT_PRIOR = (2e-3, 4e-3, 5e-4, 5e-4)
HEIGHT_NOISE = 5e-4


def observer_params(task: Task, cup: Any, *, estimator: str = "energy", weights: _E.EstimatorWeights | None = None,
                    height_prior=HEIGHT_PRIOR, height_noise: float = HEIGHT_NOISE, cup_force_error: Any = "measured"):
    """The parts of :class:`cupjax.core.controller_params.ControllerParams` that the controller's online
    estimator uses (estimation QP + height observer: task, cup, estimator weights and mode,
    contact rank, observer prior and noise, the cup model's force error ``cup_force_error`` as in
    ``ControllerParams.make``); the control-only fields are placeholders, since a replay never
    runs the control QP."""
    z = jnp.zeros(6)
    hp = jnp.asarray(height_prior, float)
    if hp.shape not in ((2,), (3,), (4,)) or not bool(jnp.all(hp > 0)) or not float(height_noise) > 0:
        raise ValueError(f"height_prior must be two to four positive std devs (m, m[, m[, m/N]]) and "
                         f"height_noise > 0 (m); got {height_prior}, {height_noise}")
    return ControllerParams(
        task=task, cup=cup, plan=None, est_weights=_E.EstimatorWeights() if weights is None else weights,
        ctl_weights=None, max_hold=jnp.asarray(0), backoff=jnp.asarray(0.0), wrench_limit=jnp.full(6, jnp.inf),
        preload_lambda=z, preload_X=z, preload_gain=jnp.asarray(1.0), max_preload=jnp.asarray(0),
        height_prior=hp, height_noise=jnp.asarray(float(height_noise)),
        cup_force_error=force_error_prior(cup, cup_force_error), estimator=estimator,
        est_rank=_E.env_velocity_rank(task), init_height="observe")


@partial(jax.jit, static_argnames=("mode", "backend", "eq_rank"))
def replay_scan(task: Task, cup: Any, weights: _E.EstimatorWeights, hand_p, hand_q, W,
                g_o0: Pose | None = None, *, mode: str = "energy", backend: Any = None,
                eq_rank: int | None = None, observer: Any = None) -> ReplayTrace:
    """Run the estimation QP over recorded steps (pure, jitted ``lax.scan``).

    hand_p (N, 3) m, hand_q (N, 4) w-first: flange poses in the world; W (N, 6): cup
    wrench at C in C axes (N, N·m).  Step 0 is the initial state ``g_o0`` (default: at
    rest on the table); each later step t solves the QP with ``(ĝ_o⁽ᵗ⁻¹⁾, g_h⁽ᵗ⁻¹⁾, g_h⁽ᵗ⁾,
    W⁽ᵗ⁾)``.  A failed QP keeps the previous estimate (and its hand pose), like the
    controller's fault logic; its status is recorded.

    observer: None (the bare estimation QP) or :func:`observer_params` — then the step is
    the controller's online estimator (``core.controller.init`` / ``step`` items 1–3
    and the height observer): β̂ learnt from the first wrench at the initial state and
    after every solved step (``core.observer.height_update``), applied to the table height,
    C' on the object, the estimate and its anchors (``core.observer.apply_height``)."""
    g_o0 = task.initial_object_pose() if g_o0 is None else g_o0
    g_h = sp.pose_from_quat(hand_p, hand_q)
    anchors = S.env_points_world(task, g_o0)
    g_h0 = Pose(g_h.R[0], g_h.p[0])
    K0, Xk0 = cup.local_fit(W[0])
    # zero warm start shaped like the estimator's QP (whatever rows estimate.py builds)
    qp0, _, _ = _E.estimation_qp(task, K0, Xk0, W[0], g_o0, g_h0, g_h0, weights, mode, eq_rank, anchors)
    warm0 = _qp.cold_start(qp0)
    f = hand_p.dtype
    nb = 0 if observer is None else observer.height_prior.shape[0]
    beta, info, eta = jnp.zeros(nb, f), jnp.zeros((nb, nb), f), jnp.zeros(nb, f)
    tz, ocp, g_start = jnp.asarray(task.table_z, f), jnp.asarray(task.oc_p, f), g_o0
    if observer is not None:  # controller.init with init_height="observe"
        beta, info, eta = _obs.height_update(observer, task, g_o0, g_h0, Xk0, anchors, beta, info, eta, W[0], K0)
        tz, ocp, g_start, anchors = _obs.apply_height(observer, jnp.zeros(nb, f), beta, g_o0, anchors, W[0])

    def body(carry, x):
        g_o, g_hp, warm, anchors, beta, info, eta, tz, ocp = carry
        gh, w = x
        tk = _qp.replace(task, table_z=tz, oc_p=ocp)
        K, Xk = cup.local_fit(w)
        est = _E.estimate(tk, K, Xk, w, g_o, g_hp, gh, weights, mode, backend, warm, eq_rank, anchors)
        ok = est.ok
        sel = lambda a, b: jax.tree.map(lambda u, v: jnp.where(ok, u, v), a, b)  # noqa: E731
        g_new = sel(est.g_o, g_o)
        if observer is not None:  # controller.step: the observer learns from good steps only
            b1, i1, e1 = _obs.height_update(observer, tk, g_new, gh, Xk, anchors, beta, info, eta, w, K)
            tz1, oc1, go1, an1 = _obs.apply_height(observer, beta, b1, g_new, anchors, w)
            beta, info, eta, tz, ocp, g_new, anchors = sel((b1, i1, e1, tz1, oc1, go1, an1),
                                                           (beta, info, eta, tz, ocp, g_new, anchors))
            tk = _qp.replace(task, table_z=tz, oc_p=ocp)
        carry = (g_new, sel(gh, g_hp), sel(est.solution.warm(), warm), anchors, beta, info, eta, tz, ocp)
        p, q = sp.pose_to_quat(g_new)
        out = (S.tilt_angle(tk, g_new), p, q, S.deformation(tk, g_new, gh), Xk,
               est.solution.status, est.solution.iterations.astype(jnp.int32), beta)
        return carry, out

    xs = (Pose(g_h.R[1:], g_h.p[1:]), W[1:])
    _, (th, p, q, X, Xk, st, it, hb) = jax.lax.scan(
        body, (g_start, g_h0, warm0, anchors, beta, info, eta, tz, ocp), xs)
    tk0 = _qp.replace(task, table_z=tz, oc_p=ocp)
    p0, q0 = sp.pose_to_quat(g_start)
    cat = lambda a0, a: jnp.concatenate([jnp.asarray(a0, a.dtype)[None], a], 0)  # noqa: E731
    return ReplayTrace(cat(S.tilt_angle(tk0, g_start), th), cat(p0, p), cat(q0, q),
                       cat(S.deformation(tk0, g_start, g_h0), X), cat(Xk0, Xk),
                       cat(_qp.SOLVED, st), cat(0, it), cat(beta, hb))


def _deg(a) -> list:
    return [None if not np.isfinite(v) else round(float(v), 4) for v in np.degrees(np.asarray(a))]


def paper_tilt(task: Task, run: HardwareRun) -> np.ndarray | None:
    """The paper's recorded tilt (rad) per step, about the task's pivot axis."""
    if run.paper_p is None:
        return None
    g = sp.pose_from_quat(jnp.asarray(run.paper_p), jnp.asarray(run.paper_q))
    return np.asarray(S.tilt_angle(task, g))


def replay_run(task_file: TaskFile, cup: Any, run: HardwareRun, *, estimator: str = "energy",
               weights: _E.EstimatorWeights | None = None, backend: Any = None, align_start: bool = True,
               wrench_sign: float = 1.0, per_step: bool = False, observe: bool = False,
               height_prior=HEIGHT_PRIOR, height_noise: float = HEIGHT_NOISE) -> dict:
    """Replay ``run`` through the estimator and summarise (JSON-able; angles in degrees).

    align_start: apply :func:`start_offset` to the recorded flange poses (default; the
    offset is reported in mm).  observe: run the controller's height observer with the
    estimation QP (:func:`observer_params`; prior std m, m, m, m/N and noise m as the
    controller's).  Without poses (open-loop bags) the estimator cannot run: the summary
    reports the wrench trajectory and says so."""
    task = task_file.task
    W = cup_wrench(task, run, wrench_sign)
    out: dict[str, Any] = {"run": run.name, "source": run.source, "kind": run.kind, "steps": run.steps,
                           "estimator": estimator, "observer": bool(observe), "pose_available": run.has_pose,
                           "meta": run.meta}
    wn = np.linalg.norm(W[:, :3], axis=1)
    out["wrench_summary"] = {"peak_force_N": float(wn.max()), "mean_fz_N": float(W[:, 2].mean()),
                             "peak_abs_torque_Nm": float(np.abs(W[:, 3:]).max()),
                             "duration_s": float(run.t[-1])}
    if not run.has_pose:
        out.update(estimated_final_angle_deg=None, paper_final_angle_deg=None, max_abs_difference_deg=None,
                   note="this log carries no robot or object pose (open-loop run): the estimator cannot be "
                        "replayed; only the wrench trajectory is reported")
        if per_step:
            out["per_step"] = {"t_s": np.round(run.t, 4).tolist(), "wrench": np.round(W, 6).tolist()}
        return out
    weights = _E.EstimatorWeights() if weights is None else weights
    hp, hq = np.asarray(run.hand_p, float), np.asarray(run.hand_q, float)
    delta = np.zeros(3)
    if align_start:
        delta = start_offset(task, cup, hp[0], hq[0], W[0])
        R = np.asarray(sp.quat_to_matrix(jnp.asarray(hq)))
        hp = hp + R @ delta
    out["start_offset_mm"] = (delta / MM).round(3).tolist()
    rank = _E.env_velocity_rank(task)
    obs = observer_params(task, cup, estimator=estimator, weights=weights, height_prior=height_prior,
                          height_noise=height_noise) if observe else None
    tr = replay_scan(task, cup, weights, jnp.asarray(hp), jnp.asarray(hq), jnp.asarray(W),
                     mode=estimator, backend=backend, eq_rank=rank, observer=obs)
    tr = jax.device_get(tr)
    est = np.asarray(tr.tilt)
    pap = paper_tilt(task, run)
    out["estimated_final_angle_deg"] = round(float(np.degrees(est[-1])), 4)
    out["max_step_jump_deg"] = round(float(np.degrees(np.max(np.abs(np.diff(est))))), 4) if est.size > 1 else 0.0
    if observe:
        out["height_estimate_mm"] = (np.asarray(tr.height)[-1] * 1e3).round(4).tolist()
    out["qp_failures"] = int(np.sum(np.asarray(tr.status)[1:] != _qp.SOLVED))
    out["hand_rotation_final_deg"] = round(float(np.degrees(np.linalg.norm(
        np.asarray(sp.so3_log(jnp.asarray(sp.quat_to_matrix(hq[-1]) @ sp.quat_to_matrix(hq[0]).T)))))), 4)
    if pap is not None:
        diff = est - pap
        out["paper_final_angle_deg"] = round(float(np.degrees(pap[-1])), 4)
        out["max_abs_difference_deg"] = round(float(np.degrees(np.max(np.abs(diff)))), 4)
        out["final_difference_deg"] = round(float(np.degrees(diff[-1])), 4)
        # the paper's code logs at step t the estimate it made *before* moving, i.e. for the
        # robot pose of step t − 1 (docs/replay.md §Timing): compare ours at t − 1 with it
        lag = est[:-1] - pap[1:]
        out["max_abs_difference_lagged_deg"] = round(float(np.degrees(np.max(np.abs(lag)))), 4) if lag.size else None
    else:
        out["paper_final_angle_deg"] = out["max_abs_difference_deg"] = None
    if per_step:
        out["per_step"] = {
            "t_s": np.round(run.t, 4).tolist(),
            "estimated_angle_deg": _deg(est),
            "paper_angle_deg": _deg(pap) if pap is not None else None,
            "wrench": np.round(W, 6).tolist(),
            "X_mm_deg": np.round(np.asarray(tr.X) * np.r_[1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi], 4).tolist(),
            "X_knn_mm_deg": np.round(np.asarray(tr.X_knn) * np.r_[1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi], 4).tolist(),
            "qp_status": np.asarray(tr.status).astype(int).tolist(),
        }
    return out


def plot_replay(summary: dict, path: str | Path) -> Path:
    """PNG: our estimated tilt vs the paper's per step, and the cup wrench per axis.
    Needs ``summary`` from :func:`replay_run` with ``per_step=True``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ps = summary["per_step"]
    W = np.asarray(ps["wrench"])
    steps = np.arange(len(W))
    fig, axs = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    ax = axs[0]
    if "estimated_angle_deg" in ps:
        ax.plot(steps, ps["estimated_angle_deg"], label=f"cupjax ({summary['estimator']})")
        if ps.get("paper_angle_deg") is not None:
            ax.plot(steps, ps["paper_angle_deg"], "--", label="paper's recorded estimate")
        ax.set_ylabel("tilt (deg)"), ax.legend(), ax.grid(alpha=0.3)
    else:
        ax.text(0.5, 0.5, "no pose in this log: estimator not replayed", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_title(summary["run"])
    for i, lab in enumerate("xyz"):
        axs[1].plot(steps, W[:, i], label=f"f{lab}")
        axs[2].plot(steps, W[:, 3 + i] * 1e3, label=f"τ{lab}")
    axs[1].set_ylabel("cup force (N, C axes)"), axs[1].legend(), axs[1].grid(alpha=0.3)
    axs[2].set_ylabel("cup torque (N·mm, about C)"), axs[2].legend(), axs[2].grid(alpha=0.3)
    axs[2].set_xlabel("step")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

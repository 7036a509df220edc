"""Why the metal block does not tilt on the fitted plant: the control QPs, the wrenches that tip it,
and the real cup's (docs/plant.md §3c, "The metal block is not tilted").

    python scripts/metal_fitted_diagnosis.py [--part qp,region,real] [--seed 0]
        [--stiffness-from deformation] [--samples 400000]

Three parts, each a diagnostic that may read the plant's truth (never the controller's input):

* ``qp``: runs ``cupjax tilt --plant-cup fitted --block metal`` with these options, captures the
  inputs of every control QP the step builds (a host callback around
  ``cupjax.core.control.control``; nothing of the controller changes) and, for each one that is
  not SOLVED, rebuilds it and asks an LP (scipy's HiGHS, zero cost) whether its rows are
  consistent at all, with all rows, without each inequality group (the pivot contacts' friction
  octagons and normal rows, the seal rows, the hand-step bounds ``v_bound``) and without the goal
  rows; then the least factor on ``v_bound`` and the least uniform relaxation of the seal rows
  (N, in the seal's scaled space) that make it consistent.
* ``region``: draws ``--samples`` deformations X uniformly (z −21.5…−4 mm, x ±6 mm, y ±3 mm,
  bending 0–45° in any direction, torsion ±1°), evaluates the fitted plant law's wrench on the
  object (``cup_law.object_wrench``), and counts those that tip the block about its pivot edge
  (cup + gravity moment about the edge ≥ 0) with the pivot forces inside the table's friction
  octagon (μ = 1) and above ``f_min``, inside the controller's identified ring less its control
  margin, and inside the plant's true ring; the largest net moment each allows.
* ``real``: the same test on the paper's 1357 real calibration wrenches (``cup_calibration.json``,
  at 24 orientations of the cup about its axis; as recorded and with the recording's constant
  torque bias removed, ``recording_torque_bias_Nm`` of ``data/plant_cup``), the fitted law at the same X, and the sign of
  the shear–bending coupling in both; and the real heavy runs' wrench at the first steps of
  their tilt (``runs/heavy_*.bag``, the wrench on the cup in tool axes, ``λ_c ≈ −W`` at small X).
  Skipped when ``../shared/data/paper-hardware`` is absent.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from unittest import mock

import numpy as np

import cupjax

cupjax.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cupjax.core import contacts as _contacts  # noqa: E402
from cupjax.core import control as _control  # noqa: E402
from cupjax.core import qp as _qp  # noqa: E402
from cupjax.core import seal as _seal  # noqa: E402
from cupjax.core import system as S  # noqa: E402
from cupjax.core.estimate import env_velocity_rows  # noqa: E402
from cupjax.core.spatial import Pose  # noqa: E402
from cupjax.experiments.config import TiltConfig, make_controller, make_scenario  # noqa: E402
from cupjax.sim import cup_fitted, cup_law  # noqa: E402

HW = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "paper-hardware"


def tip_test(task, f_min: float):
    """``lam_c (6,) -> (net moment about the pivot edge (N·m, ≥ 0 tips), pivot friction and normal ok)``."""
    nf = 3 * task.n_contacts
    g_o = task.initial_object_pose()
    T, G = S.object_wrench_map(task, g_o), S.gravity_wrench(task, g_o)
    axis, piv = g_o.R @ S.pivot_axis(task), g_o.p + g_o.R @ task.env_points[0]
    oct_ = _contacts.friction_octagon(task.mu)

    def f(lam_c):
        w = T[:, nf:] @ lam_c + G
        moment = jnp.dot(w[3:] + jnp.cross(g_o.p - piv, w[:3]), axis)
        fc = jnp.linalg.lstsq(T[:, :nf], -w)[0].reshape(-1, 3)
        return moment, (jnp.max(fc @ oct_.T) <= 0) & (jnp.min(fc[:, 2]) >= f_min)

    return jax.jit(jax.vmap(f))


def _lp_feasible(A_eq, b_eq, C, lo, hi) -> bool:
    from scipy.optimize import linprog

    up, lw = np.isfinite(hi), np.isfinite(lo)
    A_ub = np.concatenate([C[up], -C[lw]])
    b_ub = np.concatenate([hi[up], -lo[lw]])
    n = C.shape[1]
    return linprog(np.zeros(n), A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq, bounds=[(None, None)] * n,
                   method="highs").status == 0


def _least(feasible, a: float, z: float, geometric: bool) -> float:
    """The least value in [a, z] at which ``feasible`` holds (bisection, geometric or arithmetic; inf if not at z)."""
    if not feasible(z):
        return float("inf")
    for _ in range(24):  # to 3e-6 of [0, 50] N and 2.5e-7 of the factor's log
        m = (a * z) ** 0.5 if geometric else 0.5 * (a + z)
        a, z = (a, m) if feasible(m) else (m, z)
    return z


def analyse(A, b, C, lo, hi, rows: dict, n_goal: int):
    """For one control QP's rows: the inequality groups whose removal makes them consistent, whether
    they are consistent without the first ``n_goal`` equalities (the goal), the least factor on the
    ``v_bound`` rows and the least uniform relaxation of the ``seal`` rows (N) that make them so."""
    without = [nm for nm, rr in rows.items()
               if rr.size and _lp_feasible(A, b, np.delete(C, rr, 0), np.delete(lo, rr), np.delete(hi, rr))]
    no_goal = _lp_feasible(A[n_goal:], b[n_goal:], C, lo, hi)
    vb, sr = rows["v_bound"], rows["seal"]

    def v_ok(f):
        lo2, hi2 = lo.copy(), hi.copy()
        lo2[vb] *= f
        hi2[vb] *= f
        return _lp_feasible(A, b, C, lo2, hi2)

    def s_ok(d):
        hi2 = hi.copy()
        hi2[sr] += d
        return _lp_feasible(A, b, C, lo, hi2)

    return without, no_goal, _least(v_ok, 1.0, 64.0, True), _least(s_ok, 0.0, 50.0, False)


def part_qp(cfg: TiltConfig) -> None:
    from cupjax.experiments.tilt import run_tilt

    sc = make_scenario(cfg)
    params = make_controller(cfg, sc)
    calls: list = []
    orig = _control.control

    def spy(task, K, W, g_o, g_h, R_h0, S_v, v_goal, lam_prev, weights, finger="cup", backend=None, init=None,
            eq_rank=None, anchors=None):
        res = orig(task, K, W, g_o, g_h, R_h0, S_v, v_goal, lam_prev, weights, finger, backend, init, eq_rank, anchors)
        an = anchors if anchors is not None else jnp.zeros(0)
        jax.debug.callback(lambda *a: calls.append([np.asarray(x) for x in a]), K, W, g_o.p, g_o.R, g_h.p, g_h.R,
                           R_h0, S_v, v_goal, lam_prev, task.table_z, task.oc_p, an, res.solution.status)
        return res

    with mock.patch.object(_control, "control", spy):
        r = run_tilt(cfg, cup=params.cup)
    s = r.summary()
    print(f"tilt: final {s['final_angle_deg']:.2f}°, estimate {s['estimated_final_angle_deg']:.2f}°, "
          f"{s['qp_failures']} QP failures, {s['stop_reason'] or 'ran'} after {s['steps']} steps")
    names = {0: "UNSOLVED", 1: "SOLVED", 2: "DUAL_INFEASIBLE", 3: "PRIMAL_INFEASIBLE", 4: "INVALID"}
    st = [int(c[-1]) for c in calls[1:]]  # calls[0]: the compile call
    print("control QP status per step:", " ".join(str(x) for x in st))
    print("counts:", {names[k]: st.count(k) for k in sorted(set(st))})
    w = params.ctl_weights
    for k, c in enumerate(calls[1:]):
        K, W, gp, gR, hp, hR, R_h0, S_v, v_goal, lam_prev, tz, ocp, an, status = c
        if int(status) == 1:
            continue
        task = _qp.replace(params.task, table_z=jnp.asarray(tz), oc_p=jnp.asarray(ocp))
        g_o, g_h = Pose(jnp.asarray(gR), jnp.asarray(gp)), Pose(jnp.asarray(hR), jnp.asarray(hp))
        anc = jnp.asarray(an) if an.size else None
        qp = _control.control_qp(task, jnp.asarray(K), jnp.asarray(W), g_o, g_h, jnp.asarray(R_h0), jnp.asarray(S_v),
                                 jnp.asarray(v_goal), jnp.asarray(lam_prev), w, "cup", None, anc)
        A, b, C, lo, hi = (np.asarray(x) for x in (qp.A_eq, qp.b_eq, qp.C, qp.l, qp.u))
        groups = [("env-velocity", env_velocity_rows(task, g_o, anc)[2].shape[0])]
        for i in range(task.n_contacts):
            groups += [(f"friction{i}", 8), (f"normal{i}", 1)]
        groups += [("seal", _seal.constraints(task.seal)[0].shape[0]), ("v_bound", 6)]
        idx = np.cumsum([0] + [m for _, m in groups])
        if idx[-1] != C.shape[0]:
            raise SystemExit(f"control QP of step {k} has {C.shape[0]} inequality rows, the groups {idx[-1]}")
        rows = {nm: np.arange(idx[i], idx[i + 1]) for i, (nm, _) in enumerate(groups)}
        without, no_goal, v_fac, s_rel = analyse(A, b, C, lo, hi, rows, S_v.shape[0])
        print(f"step {k:2d} {names[int(status)]:17s} rows consistent: {_lp_feasible(A, b, C, lo, hi)}; "
              f"consistent without: {', '.join(without) or '(no single group)'}; without the goal rows: {no_goal}; "
              f"least v_bound factor {v_fac:.2f}, least seal relaxation {s_rel:.3f} N")


def _region_task(cfg: TiltConfig):
    sc = make_scenario(cfg)
    params = make_controller(cfg, sc)
    return sc, params


def part_region(cfg: TiltConfig, n: int, seed: int) -> None:
    sc, params = _region_task(cfg)
    task, margin_c = params.task, float(params.ctl_weights.seal_margin)
    P = sc.true_cup()
    test = tip_test(task, float(params.ctl_weights.f_min))
    rng = np.random.default_rng(seed)
    bend, ph = np.radians(rng.uniform(0, 45, n)), rng.uniform(0, 2 * np.pi, n)
    X = np.stack([rng.uniform(-0.006, 0.006, n), rng.uniform(-0.003, 0.003, n), rng.uniform(-0.0215, -0.004, n),
                  bend * np.cos(ph), bend * np.sin(ph), np.radians(rng.uniform(-1, 1, n))], 1)
    lam = np.asarray(jax.jit(jax.vmap(lambda x: cup_law.object_wrench(P, x)))(jnp.asarray(X)))
    mom, fric = map(np.asarray, test(jnp.asarray(lam)))
    m_id = np.asarray(jax.vmap(lambda v: _seal.margin(task.seal, v))(jnp.asarray(lam)))
    m_pl = np.asarray(jax.vmap(lambda v: _seal.margin(sc.seal, v))(jnp.asarray(lam)))
    print(f"gravity's moment about the pivot edge: {float(-test(jnp.zeros((1, 6)))[0][0]):.4f} N·m")
    print(f"fitted law, {n} deformations: tip the block {int((mom >= 0).sum())}, with the table's friction "
          f"{int(((mom >= 0) & fric).sum())}")
    for name, inside in ((f"identified ring less its {margin_c:.3f} N margin", m_id > margin_c),
                         ("plant's true ring (diagnostic)", m_pl > 0)):
        sel = (mom >= 0) & fric & inside
        j = int(np.argmax(np.where(fric & inside, mom, -np.inf)))
        print(f"  inside the {name}: {int(sel.sum())} tip it; largest net moment {mom[j]:+.4f} N·m at X = "
              f"{np.round(X[j, :3] * 1e3, 2)} mm, {np.round(np.degrees(X[j, 3:]), 1)}°, λ_c = {np.round(lam[j], 3)}")
        if sel.sum():
            Xs = X[sel]
            print(f"    their X: z {Xs[:, 2].min() * 1e3:.2f}…{Xs[:, 2].max() * 1e3:.2f} mm, x {Xs[:, 0].min() * 1e3:.2f}…"
                  f"{Xs[:, 0].max() * 1e3:.2f} mm, bending {np.degrees(np.hypot(Xs[:, 3], Xs[:, 4])).min():.1f}…"
                  f"{np.degrees(np.hypot(Xs[:, 3], Xs[:, 4])).max():.1f}°; λ_c min {np.round(lam[sel].min(0), 3)}, "
                  f"max {np.round(lam[sel].max(0), 3)}")
    cX, cW = jnp.asarray(params.cup.X), jnp.asarray(params.cup.W)  # the controller's own collection
    cm, cf = map(np.asarray, test(jax.vmap(lambda x, w: S.cup_wrench_map(x) @ w)(cX, cW)))
    print(f"the controller's collection ({len(cm)} samples): tip the block {int((cm >= 0).sum())}, with the table's "
          f"friction {int(((cm >= 0) & cf).sum())}")
    # a collection aimed at the sliver: z −9…−7 mm, |x|, |y| ≤ 5 mm, bending 0–45°; per 10⁴ samples kept (sealed)
    bend, ph = np.radians(rng.uniform(0, 45, n)), rng.uniform(0, 2 * np.pi, n)
    X = np.stack([rng.uniform(-0.005, 0.005, n), rng.uniform(-0.005, 0.005, n), rng.uniform(-0.009, -0.007, n),
                  bend * np.cos(ph), bend * np.sin(ph), np.radians(rng.uniform(-1, 1, n))], 1)
    lam = jnp.asarray(jax.jit(jax.vmap(lambda x: cup_law.object_wrench(P, x)))(jnp.asarray(X)))
    mom, fric = map(np.asarray, test(lam))
    m_id = np.asarray(jax.vmap(lambda v: _seal.margin(task.seal, v))(lam))
    m_pl = np.asarray(jax.vmap(lambda v: _seal.margin(sc.seal, v))(lam))
    kept = int((m_pl > 0).sum())
    print(f"aimed box (z −9…−7 mm, x, y ±5 mm, bending ≤ 45°): {kept / n:.2f} of the draws sealed; per 10⁴ kept, "
          f"{1e4 * ((mom >= 0) & fric & (m_id > margin_c)).sum() / kept:.1f} tip the block inside the identified ring "
          f"less its margin, {1e4 * ((mom >= 0) & fric & (m_pl > 0)).sum() / kept:.1f} inside the true ring")


def part_real(cfg: TiltConfig) -> None:
    cal = HW / "calibration" / "cup_calibration.json"
    if not cal.exists():
        print(f"real: skipped ({cal} absent)")
        return
    from cupjax.core.seal_id import contact_wrenches
    from cupjax.io.bags import read_bag
    from cupjax.io.datasets import read_paper_json

    sc, params = _region_task(cfg)
    test = tip_test(params.task, float(params.ctl_weights.f_min))
    P = sc.true_cup()
    ds = read_paper_json(cal)
    X = jnp.asarray(ds.X)
    real = np.asarray(contact_wrenches(ds.X, ds.W))
    # the recording's constant torque offset, fitted with the law (docs/plant.md §3b) and kept
    # in the shipped checkpoint's metadata; it is the sensor's, not the cup's
    bias = np.concatenate([np.zeros(3), cup_fitted.load(with_meta=True)[1]["recording_torque_bias_Nm"]])
    unbiased = np.asarray(contact_wrenches(ds.X, jnp.asarray(np.asarray(ds.W) - bias)))
    law = np.asarray(jax.vmap(lambda x: cup_law.object_wrench(P, x))(X))
    print(f"the recording's torque bias (removed in the second set): {np.round(bias[3:], 4)} N·m")
    for name, lam in (("real calibration, as recorded", real),
                      ("real calibration, the recording's torque bias removed", unbiased),
                      ("fitted law at the same X", law)):
        best = (-np.inf, 0, 0.0)
        for a in np.radians(np.arange(0, 360, 15)):
            c, s_ = np.cos(a), np.sin(a)
            R = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
            lr = np.concatenate([lam[:, :3] @ R.T, lam[:, 3:] @ R.T], 1)
            mom, fric = map(np.asarray, test(jnp.asarray(lr)))
            best = max(best, (float(np.max(np.where(fric, mom, -np.inf))), int(((mom >= 0) & fric).sum()),
                              float(np.degrees(a))))
        print(f"{name}: {len(lam)} wrenches, at the best of 24 cup orientations ({best[2]:.0f}°) {best[1]} tip the "
              f"block within the table's friction; largest net moment {best[0]:+.4f} N·m")
        for thr in (1.5, 2.0):
            sx, sy = np.abs(lam[:, 0]) >= thr, np.abs(lam[:, 1]) >= thr
            # a tipping pair: shear f_x > 0 with bending τ_y < 0 (f_x τ_y < 0); about the other axis f_y τ_x > 0
            print(f"  |f_x| ≥ {thr} N: {int(sx.sum())}, of them f_x τ_y < 0 (shear and bending tip together): "
                  f"{int((lam[sx, 0] * lam[sx, 4] < 0).sum())};  |f_y| ≥ {thr} N: {int(sy.sum())}, f_y τ_x > 0: "
                  f"{int((lam[sy, 1] * lam[sy, 3] > 0).sum())}")
    bags = sorted((HW / "runs").glob("heavy_*.bag"))
    for b in bags:
        d = read_bag(b)
        w, o = d["wrench"], d["object position"]
        q = np.asarray(o.quat)
        ang = 2 * np.degrees(np.arccos(np.clip(np.abs(q @ q[0]), 0, 1)))
        k = int(np.argmax(ang > 1.0))
        j = min(int(np.searchsorted(np.asarray(w.t), np.asarray(o.t)[k])), len(w.t) - 1)
        lam_c = -np.concatenate([np.asarray(w.force)[j], np.asarray(w.torque)[j] * 1e-3])  # N·mm → N·m
        mom = float(np.asarray(test(jnp.asarray(lam_c[None])))[0][0])
        print(f"{b.name}: at {ang[k]:.2f}° of tilt λ_c ≈ −W = {np.round(lam_c, 4)} (N, N·m); net moment about the "
              f"pivot edge {mom:+.4f} N·m")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", default="qp,region,real", help="comma-separated parts: qp, region, real")
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the tilt (integer)")
    ap.add_argument("--stiffness-from", default="deformation", choices=("wrench", "deformation"),
                    help="the controller's stiffness source (as cupjax tilt)")
    ap.add_argument("--samples", type=int, default=400000, help="deformations drawn in the region part (count)")
    a = ap.parse_args(argv)
    parts = {p.strip() for p in a.part.split(",") if p.strip()}
    if not parts <= {"qp", "region", "real"} or a.samples < 1:
        ap.error(f"--part takes qp, region, real; got {a.part!r}; --samples must be ≥ 1, got {a.samples}")
    cfg = dataclasses.replace(TiltConfig(), plant_cup="fitted", block="metal", stiffness_from=a.stiffness_from,
                              seed=int(a.seed))
    if "qp" in parts:
        part_qp(cfg)
    if "region" in parts:
        part_region(cfg, int(a.samples), 0)
    if "real" in parts:
        part_real(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

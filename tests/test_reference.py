"""The numpy + CVXOPT reference step vs the JAX step (an independent implementation), and the
``cupjax bench`` pipeline end to end in a tiny configuration (not timed)."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from cupjax.benchmarks import controller as B
from cupjax.core import controller as C
from cupjax.core import spatial as sp
from cupjax.core import system as S

pytest.importorskip("cvxopt")
from cupjax.experiments import reference as R  # noqa: E402


@pytest.fixture(scope="module")
def inputs():
    return B.synthetic_inputs(n_steps=5, n_samples=400, k=20)


def _cmd(c):
    return np.concatenate([np.asarray(c["p"]), np.asarray(c["q"])])


# one configuration keeps the suite fast (each is a cold compile of the whole step); the
# bench CLI test below runs the interior-point step against nothing but itself
@pytest.mark.parametrize("estimator,backend", [("energy", "boxosqp")])
def test_reference_matches_jax_step(inputs, estimator, backend):
    params = B.make_params(inputs, backend=backend)
    params = C.ControllerParams.make(params.task, params.cup, params.plan, estimator=estimator, backend=backend)
    states, obss = B.unpack(inputs, params)
    ref = R.ReferenceController(params)
    step = jax.jit(C.step)
    n_run = 0
    for s, o in zip(states, obss):
        _, cmd, info = step(params, s, o)
        c, ri = ref.step(jax.device_get(s), jax.device_get(o))
        assert c["mode"] == int(cmd.mode)
        n_run += c["mode"] == C.RUN
        np.testing.assert_allclose(_cmd(c), np.r_[np.asarray(cmd.p), np.asarray(cmd.q)], atol=1e-4, rtol=0)
        # the pieces agree much more tightly than the command tolerance
        np.testing.assert_allclose(ri["K"], np.asarray(info.K), rtol=1e-6, atol=1e-6 * np.abs(ri["K"]).max())
        np.testing.assert_allclose(ri["X_knn"], np.asarray(info.X_knn), atol=1e-8)
        np.testing.assert_allclose(ri["v"], np.asarray(info.v), atol=1e-6)
        assert abs(ri["tilt"] - float(info.tilt)) < 1e-7
    assert n_run == len(states)  # every step really solved both QPs (no hold fallback compared)


@pytest.mark.parametrize("coords", ["physical", "conjugate"])
@pytest.mark.parametrize("stiffness_from", ["wrench", "deformation"])
def test_reference_cup_fit_matches_the_local_linear_cup(inputs, coords, stiffness_from):
    """The reference's kNN + SPD fit (numpy) against ``LocalLinearCup.local_fit`` for both
    stiffness sources (the wrench-space neighbours' fit; the fit of the samples nearest to X')."""
    from cupjax.core.cup import CupDataset, LocalLinearCup

    base = B.make_params(inputs, backend="interior")
    ds = CupDataset(np.asarray(base.cup.X), np.asarray(base.cup.W))
    cup = LocalLinearCup.fit(ds, k=20, coords=coords, stiffness_from=stiffness_from)
    rc = R.ReferenceController(C.ControllerParams.make(base.task, cup, base.plan, backend="interior")).cup
    rng = np.random.default_rng(0)
    W = np.asarray(cup.W)[::37][:8] * (1 + 0.05 * rng.standard_normal((8, 6)))
    K, X = jax.jit(cup.local_fit)(W)
    for i, w in enumerate(W):
        K_ref, X_ref = rc.fit(w, rc.knn(w))
        np.testing.assert_allclose(X_ref, np.asarray(X[i]), atol=1e-9)
        np.testing.assert_allclose(K_ref, np.asarray(K[i]), rtol=1e-7, atol=1e-7 * np.abs(K_ref).max())
    if stiffness_from == "deformation":  # a different K from the wrench-space one: the test can tell them apart
        other = LocalLinearCup.fit(ds, k=20, coords=coords, stiffness_from="wrench")
        assert not np.allclose(np.asarray(other.local_fit(W)[0]), np.asarray(K), rtol=1e-3)


@pytest.mark.parametrize("ball", ["root", "exit"])
def test_reference_conjugate_solve_matches_the_homotopy_path(ball, solve_inputs):
    """The reference's conjugate solve (Newton with a finite-difference Jacobian; past the clip
    ball its own continuation of the homotopy path and bordered Newton) against
    ``cup.conjugate_solve``: the same root inside the ball, the same exit point outside it (not
    the radial clip of the root, which lies elsewhere for a nonlinear G)."""
    from cupjax.core.cup import conjugate_solve

    args = solve_inputs()
    root = np.asarray(conjugate_solve(*args, 1e3).u)
    L = 1e3 if ball == "root" else 0.5 * float(np.linalg.norm(root))
    sol = conjugate_solve(*args, L)
    assert not bool(sol.unsolved) and bool(sol.clipped) == (ball == "exit")
    u_ref, clipped = R._conjugate_solve(*(np.asarray(a) for a in args), L)
    assert clipped == (ball == "exit")
    np.testing.assert_allclose(u_ref, np.asarray(sol.u), atol=1e-10 * np.linalg.norm(root), rtol=0)
    if ball == "exit":  # the exit point is not the radial clip of the root
        assert np.max(np.abs(root * L / np.linalg.norm(root) - u_ref)) > 1e-3 * L


def test_closed_form_maps_match_autodiff():
    rng = np.random.default_rng(3)
    task = B._task_from({"task_mass": 0.5, "task_half_sizes": [0.03, 0.04, 0.02],
                         "task_cup_position": [0.01, -0.005, 0.02], "task_gripper_length": 0.12, "task_mu": 0.8})
    geo = R._Geo(task)
    for _ in range(5):
        g_o = sp.Pose(np.asarray(sp.so3_exp(rng.normal(size=3) * 0.5)), rng.normal(size=3) * 0.05)
        g_h = sp.Pose(np.asarray(sp.so3_exp(rng.normal(size=3) * 0.5)), rng.normal(size=3) * 0.05)
        X, J = R.deformation_jacobian(geo, np.asarray(g_o.R), np.asarray(g_o.p), np.asarray(g_h.R), np.asarray(g_h.p))
        np.testing.assert_allclose(X, np.asarray(S.deformation(task, g_o, g_h)), atol=1e-12)
        np.testing.assert_allclose(J, np.asarray(S.deformation_jacobian(task, g_o, g_h)), atol=1e-10)
        np.testing.assert_allclose(R._gravity_gradient(geo, np.asarray(g_o.R)), np.asarray(S.gravity_gradient(task, g_o)),
                                   atol=1e-10)
        np.testing.assert_allclose(R._object_wrench_map(geo, np.asarray(g_o.R)),
                                   np.asarray(S.object_wrench_map(task, g_o)), atol=1e-12)
        W = rng.normal(size=6)
        Ks = rng.normal(size=(6, 6))
        Ks = Ks @ Ks.T
        np.testing.assert_allclose(R._contact_wrench_stiffness(X, W, Ks),
                                   np.asarray(S.contact_wrench_stiffness(X, W, Ks)), atol=1e-10)
        np.testing.assert_allclose(R._conjugate_force_map(X), np.asarray(S.conjugate_force_map(X)), atol=1e-12)
    # SO(3) near 0 and near π
    for w in [np.zeros(3), np.array([1e-9, 0, 0]), np.array([0.0, np.pi - 1e-7, 0.0]), rng.normal(size=3)]:
        Rm = np.asarray(sp.so3_exp(w))
        np.testing.assert_allclose(R.so3_exp(w), Rm, atol=1e-12)
        np.testing.assert_allclose(R.so3_exp(R.so3_log(Rm)), Rm, atol=1e-9)
        np.testing.assert_allclose(R.matrix_to_quat(Rm), np.asarray(sp.matrix_to_quat(Rm)), atol=1e-9)


def test_cvxopt_qp_against_closed_form():
    # min ½|x − c|²  s.t.  x0 + x1 = 1 (twice: a redundant row),  x ≤ 0.2 componentwise
    c = np.array([1.0, 0.0, 0.5])
    P, q = np.eye(3), -c
    A = np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]])
    b = np.array([1.0, 2.0])
    Cm = np.eye(3)
    x, ok, _ = R.solve_qp_cvxopt(P, q, A, b, Cm, np.full(3, -np.inf), np.full(3, 0.8), np.ones(3), eq_rank=1)
    assert ok
    np.testing.assert_allclose(x, [0.8, 0.2, 0.5], atol=1e-7)
    # infeasible: x0 + x1 = 1 with x ≤ 0.2
    _, ok, _ = R.solve_qp_cvxopt(P, q, A, b, Cm, np.full(3, -np.inf), np.full(3, 0.2), np.ones(3), eq_rank=1)
    assert not ok


@pytest.mark.slow
def test_run_bench_tiny(inputs):
    # no vmap here (the CLI test below runs one): compiling it is the slow part
    res = B.run_bench(inputs, n_steps=5, backends=("boxosqp", "boxosqp-jaxopt"), batches=(), components=True,
                      ref_steps=3, progress=False, batch_backends=("boxosqp",))
    for key in ("step_ms_median", "step_ms_p99", "reference_ms_median", "speedup", "compile_s", "max_command_diff",
                "machine", "backends", "batched", "components", "loadavg_start", "loadavg_end"):
        assert key in res
    assert res["max_command_diff"] <= 1e-4 and res["commands_match"]
    assert not res["recompiled"]
    spec = res["backends"]["boxosqp"]["specialized"]  # controller.specialize: parameters baked in
    # BoxOSQP stops on its residuals (tol 1e-8 in normalised units), so the same QP computed in
    # another order (constants folded) stops at another iterate: 2.3e-10 m apart measured
    # (the interior point agrees to about 1e-15; tests/test_controller.py checks it to 1e-10)
    assert spec["max_command_diff_vs_step"] <= 1e-9 and not spec["recompiled"]
    assert res["specialized_ms_median"] > 0 and res["specialized_speedup"] > 0
    assert res["batched"] == {"boxosqp": {}}
    assert res["machine"]["x64"] is True
    # the two BoxOSQP iterations make the same commands; their steps were also timed round-robin
    assert res["backends"]["boxosqp-jaxopt"]["max_command_diff_vs_reference"] <= 1e-4
    assert res["interleaved_vs_first"]["boxosqp"] == 1.0 and res["interleaved_vs_first"]["boxosqp-jaxopt"] > 0
    assert res["backends"]["boxosqp-jaxopt"]["specialized"]["interleaved"]["n"] == 5
    assert set(res["components"]) >= {"knn", "spd_fit", "est_qp", "ctl_qp", "assembly_and_fault_logic"}
    json.dumps(res)  # JSON-able


@pytest.mark.slow
def test_cli_inputs_file_without_the_reference_extra(inputs, tmp_path):
    """`cupjax bench --inputs FILE --skip-reference` runs without cvxopt (the `reference` extra)."""
    path = B.save_inputs(inputs, tmp_path / "inputs.npz")
    out = tmp_path / "res.json"
    code = ("import sys; sys.modules['cvxopt'] = None\n"
            "from cupjax.cli import main\n"
            f"raise SystemExit(main(['bench', '--inputs', {str(path)!r}, '--skip-reference', '--skip-components',"
            f" '--steps', '3', '--backend', 'boxosqp', '--batch', '1', '--no-cold-compile', '--json',"
            f" '--out', {str(out)!r}]))")
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert "reference" not in res and res["inputs"]["recorded_steps"] == 5
    assert res["backends"]["boxosqp"]["n"] == 3 and res["backends"]["boxosqp"]["all_good"]
    b1 = res["batched"]["boxosqp"]["1"]
    assert b1["steps_per_s"] > 0 and b1["temp_bytes_per_step"] > 0


def test_time_interleaved_times_every_call_round_robin():
    """Call i of every name runs before call i + 1 of any (the ratios then see the same load)."""
    order = []

    def fn(name):
        return lambda x: order.append((name, x)) or np.zeros(1)

    ms = B.time_interleaved({"a": (fn("a"), [(0,), (1,)]), "b": (fn("b"), [(0,), (1,)])}, n=3, warmup=1)
    assert order == [("a", 0), ("b", 0)] + [(nm, i % 2) for i in range(3) for nm in ("a", "b")]
    assert set(ms) == {"a", "b"} and all(v.shape == (3,) and np.all(v >= 0) for v in ms.values())


def test_time_calls_runs_before_each_timed_call_untimed():
    """``before`` runs once before every timed call (not the warm-up ones) and outside the timed
    interval: a 20 ms ``before`` leaves a no-op call's times far below 20 ms."""
    import time

    order = []
    ms = B.time_calls(lambda x: order.append(("call", x)) or np.zeros(1), [(0,), (1,)], n=3, warmup=2,
                      before=lambda: order.append(("before",)) or time.sleep(0.02))
    assert order == [("call", 0), ("call", 1)] + [e for i in range(3) for e in (("before",), ("call", i % 2))]
    assert ms.shape == (3,) and np.all(ms < 10.0)


def test_evict_caches_writes_its_buffer_and_checks_its_size(capsys):
    """The eviction writes every 64th byte of a buffer of the given size; a size ≤ 0 is refused, and
    the bench's option says so in one line naming it."""
    ev = B.evict_caches(1.0)
    buf = next(c.cell_contents for c in ev.__closure__ if isinstance(c.cell_contents, np.ndarray))
    assert buf.nbytes == 2**20
    ev()
    ev()
    assert buf[::64].min() == 2 and buf.sum() == 2 * (2**20 // 64)
    with pytest.raises(ValueError, match="evict-cache-mb"):
        B.evict_caches(0.0)
    assert B.main(evict_cache_mb=-1.0, skip_reference=True) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--evict-cache-mb" in err[0] and "-1.0" in err[0]


def test_recorded_stiffness_source_reaches_the_benchs_controller(inputs, tmp_path, capsys):
    """A recording carries its controller's stiffness source (``record_inputs`` stores the main
    job's, ``TiltConfig().stiffness_from``); one without it was made with the wrench-space fit.
    ``--plant-cup`` / ``--stiffness-from`` choose a recording, so they are refused with ``--inputs``."""
    from cupjax.experiments.config import TiltConfig

    assert "stiffness_from" not in inputs and B.make_params(inputs).cup.stiffness_from == "wrench"
    for sf in ("wrench", "deformation"):
        assert B.make_params(dict(inputs, stiffness_from=np.asarray(sf))).cup.stiffness_from == sf
    assert B.MAIN.stiffness_from == TiltConfig().stiffness_from
    path = tmp_path / "in.npz"
    B.save_inputs(inputs, path)
    assert B.main(inputs=path, plant_cup="analytic", skip_reference=True) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--plant-cup" in err[0] and "--inputs" in err[0]


def test_load_inputs_rejects_other_files(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, a=np.zeros(3))
    with pytest.raises(ValueError, match="not a cupjax bench inputs file"):
        B.load_inputs(p)

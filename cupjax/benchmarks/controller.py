"""``cupjax bench``: speed of the jitted estimation–control step vs numpy + CVXOPT, per component,
per QP backend, batched (vmap), with a compile-once check.

Inputs (one process, the same for every measurement):

* a closed-loop tilt on the MuJoCo plant (the wooden cube, ``--tilt-steps`` control
  steps): each cycle's :class:`~cupjax.core.controller.Observation` and the controller
  :class:`~cupjax.core.controller.State` it was applied to (``--save-inputs`` writes them
  with the task, plan and cup dataset to an npz; ``--inputs`` replays such a file,
  then neither MuJoCo nor, with ``--skip-reference``, CVXOPT is imported: the GPU path);
* the cup dataset: ``data/cup_dataset`` if it holds ≥ ``--n-samples`` samples, else
  ``--n-samples`` samples resampled (with replacement) from the paper's calibration data
  with Gaussian jitter of ``--jitter`` × each column's standard deviation (seed 0);
* ``k`` neighbours.

Every timed call blocks until its result is ready.  Steps replay the recorded
(state, observation) pairs cyclically.
"""

from __future__ import annotations

import dataclasses
import glob
import gzip
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from tqdm import tqdm

from cupjax.core import control as CT
from cupjax.core import controller as C
from cupjax.core import estimate as E
from cupjax.core import qp as Q
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.controller import ControllerParams
from cupjax.core.cup import CupDataset, LocalLinearCup, smallest_k
from cupjax.core.plan import TiltPlan, tilt_goal
from cupjax.core.task import box_task
from cupjax.experiments.config import (
    PLANT_CUP_HELP,
    STIFFNESS_FROM_HELP,
    TiltConfig,
    controller_dataset,
    controller_seal,
    height_prior_si,
    make_scenario,
    make_task,
)
from cupjax.experiments.reference import ReferenceController
from cupjax.extras import MissingExtra, require
from cupjax.io.datasets import load_dataset, read_dataset
from cupjax.io.results import OUT_HELP, Results
from cupjax.paths import shipped_dataset
from cupjax.sim import MujocoPlant

SUMMARY = "speed of the jitted control step (ms) vs numpy+CVXOPT, per component, per backend, vmap throughput"



# ---------------------------------------------------------------------------------------------
# inputs


def _pack_inputs(inputs: dict, states: list, obss: list) -> dict:
    """Stack recorded controller states and observations into the npz-able inputs dict."""


    flat = [jax.tree_util.tree_flatten_with_path(s)[0] for s in states]
    names = [jax.tree_util.keystr(path) for path, _ in flat[0]]
    for i in range(len(names)):
        inputs[f"state_{i}"] = np.stack([np.asarray(f[i][1]) for f in flat])
    inputs["n_state_leaves"] = len(names)
    inputs["state_names"] = np.asarray(names)  # leaf key paths: replay survives new State fields
    for name in C.Observation._fields:
        inputs[f"obs_{name}"] = np.stack([np.asarray(getattr(o, name)) for o in obss])
    return inputs


def synth_dataset(n: int, jitter: float = 0.02, seed: int = 0, source: Path | None = None):
    """``n`` samples resampled with replacement from ``source`` (any file of
    :func:`cupjax.io.datasets.read_dataset`, e.g. the paper's ``cup_calibration.json``; default
    the shipped dataset), each column jittered by ``jitter`` × its standard deviation
    (Gaussian).  Returns (X, W, meta)."""

    src = Path(source) if source is not None else shipped_dataset()
    ds = read_dataset(src, option="source")
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, ds.n, n)
    Xs = X[idx] + jitter * X.std(0) * rng.standard_normal((n, 6))
    Ws = W[idx] + jitter * W.std(0) * rng.standard_normal((n, 6))
    meta = {"source": str(src), "n_source": ds.n, "resampled": n, "jitter_std_fraction": jitter, "seed": seed}
    return Xs, Ws, meta


def choose_dataset(n: int, jitter: float, path: Path | None = None):
    """The collection ``path`` (default ``data/cup_dataset``) if it exists with ≥ n samples,
    else :func:`synth_dataset`."""

    shipped = shipped_dataset() if path is None else Path(path)
    if shipped.exists():
        try:
            ds = load_dataset(shipped)
            if ds.n >= n:
                return np.asarray(ds.X), np.asarray(ds.W), {"source": str(shipped), "n": ds.n}
        except Exception:  # fall back to the synthetic one, said so in the meta
            pass
    return synth_dataset(n, jitter)


def _task_from(d: dict):

    return box_task(mass=float(d["task_mass"]), half_sizes=tuple(np.asarray(d["task_half_sizes"], float)),
                    cup_position=tuple(np.asarray(d["task_cup_position"], float)),
                    gripper_length=float(d["task_gripper_length"]), table_z=0.0, mu=float(d["task_mu"]))


MAIN = TiltConfig()  # the main job's configuration (`cupjax tilt` with its defaults): the bench's default


def split_spec(name: str) -> tuple[str, str]:
    """``"BACKEND[@COORDS]"`` → (backend spec, cup coordinates); COORDS defaults to the main job's
    (``TiltConfig().cup_coords``).  ValueError naming the option otherwise."""
    b, _, c = str(name).partition("@")
    c = c or MAIN.cup_coords
    if c not in ("physical", "conjugate"):
        raise ValueError(f"--backend {name!r}: cup coordinates after '@' must be 'physical' or 'conjugate', got {c!r}")
    return b, c


def default_backends() -> tuple[str, ...]:
    """The main job's controller first (its QP backend and cup coordinates), then the other
    QP backend, then the interior point in the other cup coordinates."""
    other_b = "interior" if MAIN.backend == "boxosqp" else "boxosqp"
    other_c = "physical" if MAIN.cup_coords == "conjugate" else "conjugate"
    return (MAIN.backend, other_b, f"interior@{other_c}")


def make_params(inputs: dict, backend: Any = MAIN.backend, coords: str | None = None):
    """ControllerParams of the main job's configuration (``TiltConfig()``: estimator, cup
    coordinates, stiffness source, height observer and its prior) from an inputs dict (task
    numbers, plan, dataset, k), with QP ``backend`` and cup ``coords`` (default:
    ``inputs["cup_coords"]``, else the main job's).  The stiffness source is
    ``inputs["stiffness_from"]``; a recording without it was made with the wrench-space fit.

    The controller's height correction is ``inputs["init_height"]`` (default the main job's,
    ``"observe"``: the height observer only updates the *next* state, and the numpy +
    CVXOPT reference reads the table height and C' it has set from the replayed state, so the
    commands compare like with like in every mode)."""
    coords = str(inputs.get("cup_coords", MAIN.cup_coords)) if coords is None else coords
    cup = LocalLinearCup.fit(CupDataset(inputs["ds_X"], inputs["ds_W"]), k=int(inputs["k"]), coords=coords,
                             stiffness_from=str(inputs.get("stiffness_from", "wrench")))
    plan = TiltPlan.make(goal_deg=float(inputs["goal_deg"]), rate_deg=float(inputs["rate_deg"]))
    kw = {"height_prior": height_prior_si(MAIN.height_prior_mm)}
    names = np.asarray(inputs.get("state_names", [])).tolist()
    if ".height" in names:  # a recording made with the two-unknown height observer replays with it
        nb = int(np.shape(inputs[f"state_{names.index('.height')}"])[-1])
        kw["height_prior"] = kw["height_prior"][:nb]
    return ControllerParams.make(_task_from(inputs), cup, plan, backend=backend, estimator=MAIN.estimator,
                                 init_height=str(inputs.get("init_height", MAIN.init_height)), **kw)


def record_inputs(n_steps: int, n_samples: int, k: int, jitter: float = 0.02, progress: bool = True,
                  plant_cup: str | None = None, stiffness_from: str | None = None) -> dict:
    """Drive the main job's plant (``TiltConfig()``: the wooden cube) in closed loop with the main
    job's jitted step (its backend, cup coordinates and height observer) for ``n_steps`` cycles;
    record every (state, observation) pair the step saw.  ``plant_cup`` / ``stiffness_from``
    (None: the main job's) choose another plant cup law (and the collection the controller
    learns from, :func:`~cupjax.experiments.config.controller_dataset`) and stiffness source.
    Deterministic (the plant's sensor noise is seeded).  Needs MuJoCo."""

    cfg = dataclasses.replace(MAIN, **{k_: v for k_, v in (("plant_cup", plant_cup), ("stiffness_from", stiffness_from))
                                       if v is not None})
    dataset = controller_dataset(cfg)
    X, W, meta = choose_dataset(n_samples, jitter, dataset)
    sc = make_scenario(cfg)
    task = make_task(sc, controller_seal(cfg), dataset=dataset)
    inputs = {
        "task_mass": float(task.mass), "task_half_sizes": np.asarray(task.half_sizes),
        "task_cup_position": np.asarray(task.oc_p), "task_gripper_length": float(task.gripper_length),
        "task_mu": float(task.mu), "goal_deg": float(MAIN.goal_deg), "rate_deg": float(MAIN.rate_deg), "k": int(k),
        "ds_X": X, "ds_W": W, "dataset_meta": json.dumps(meta), "cup_coords": cfg.cup_coords,
        "stiffness_from": cfg.stiffness_from,
    }
    params = make_params(inputs)
    plant = MujocoPlant(sc)
    # a wrapper of its own, so that this compilation is not reused by the timed jax.jit(C.step)
    step = jax.jit(lambda p, s, o: C.step(p, s, o))

    def obs_now(last_w):
        r, w, v = plant.robot.read(), plant.ft.read(), plant.vacuum.read()
        w = last_w if w is None else w
        return C.Observation.make(r.pose_p, r.pose_q, np.asarray(w.wrench, float),
                                  bool(not w.saturated and w.status == 0), True if v is None else bool(v.sealed)), w

    obs, last_w = obs_now(None)
    state = jax.jit(C.init)(params, obs)
    states, obss = [], []
    it = range(n_steps)
    if progress:

        it = tqdm(it, desc="record tilt (MuJoCo)", unit="step", leave=False)
    for _ in it:
        states.append(jax.device_get(state))
        obss.append(jax.device_get(obs))
        state, cmd, _info = step(params, state, obs)
        if bool(cmd.valid):
            plant.robot.command(np.asarray(cmd.p), np.asarray(cmd.q))
        plant.advance(float(sc.control_dt))
        obs, last_w = obs_now(last_w)
    return _pack_inputs(inputs, states, obss)


def synthetic_inputs(n_steps: int = 5, n_samples: int = 500, k: int = 20, seed: int = 0,
                     compression_m: float = 0.003) -> dict:
    """Inputs without MuJoCo or hardware data (tests, quick checks): a linear cup
    ``W = K X`` (the stiffness of ``system.LinearCup.default``, no vacuum term) sampled with noise around the
    operating point, the wooden cube, and a synthetic closed loop in which the object
    follows the controller's estimate and the wrist reads the linear cup's wrench at
    the resulting deformation (compressed by ``compression_m`` (m) at the start)."""


    rng = np.random.default_rng(seed)
    lin = S.LinearCup(S.LinearCup.default().K, np.zeros(6))  # no vacuum pull: a pressed cup pushes
    K, W0 = np.asarray(lin.K), np.asarray(lin.W0)
    X0 = np.array([0.0, 0.0, -compression_m, 0.0, 0.0, 0.0])
    Xs = X0 + rng.standard_normal((n_samples, 6)) * np.array([2e-3, 2e-3, 2e-3, 0.1, 0.1, 0.004])
    Ws = Xs @ K.T + W0
    Ws = Ws + rng.standard_normal(Ws.shape) * 0.02 * Ws.std(0)
    inputs = {"task_mass": 0.108, "task_half_sizes": np.full(3, 0.0384), "task_cup_position": np.array([0.0, 0.0, 0.0384]),
              "task_gripper_length": 0.124, "task_mu": 1.0, "goal_deg": 60.0, "rate_deg": 1.0, "k": int(k),
              "ds_X": Xs, "ds_W": Ws,
              "dataset_meta": json.dumps({"source": "synthetic linear cup (system.LinearCup.default) + 2% noise",
                                          "n": n_samples, "seed": seed})}
    params = make_params(inputs)
    task = params.task
    g_o = task.initial_object_pose()

    def observe(g_o, g_h):
        X = np.asarray(S.deformation(task, g_o, g_h))
        w = np.asarray(S.cup_to_flange_wrench(task, lin.wrench(X)))
        p, q = sp.pose_to_quat(g_h)
        return C.Observation.make(p, q, w)

    # the hand that puts the undeformed cup frame at C' ∘ deformation_pose(X0)⁻¹
    gc = S.contact_frame(task, g_o)
    g_C = sp.pose_compose(gc, sp.pose_inverse(sp.deformation_pose(X0)))
    g_h = sp.pose_compose(g_C, sp.Pose(np.eye(3), np.array([0.0, 0.0, -float(task.gripper_length)])))
    obs = observe(g_o, g_h)
    step = jax.jit(C.step)  # (shares its compilation with later untimed uses: fine here)
    state = jax.jit(C.init)(params, obs)
    states, obss = [], []
    for _ in range(n_steps):
        states.append(jax.device_get(state))
        obss.append(jax.device_get(obs))
        state, cmd, _ = step(params, state, obs)
        g_h = sp.pose_from_quat(cmd.p, cmd.q)
        obs = observe(state.g_o, g_h)
    return _pack_inputs(inputs, states, obss)


def save_inputs(inputs: dict, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **{k: np.asarray(v) for k, v in inputs.items()})
    return path


def load_inputs(path: Path) -> dict:
    with np.load(Path(path), allow_pickle=False) as f:
        d = {k: f[k] for k in f.files}
    need = ["ds_X", "ds_W", "k", "n_state_leaves", "obs_p", "task_mass"]
    missing = [k for k in need if k not in d]
    if missing:
        raise ValueError(f"{path}: not a cupjax bench inputs file (missing {missing})")
    d["dataset_meta"] = str(d.get("dataset_meta", "{}"))
    return d


def unpack(inputs: dict, params) -> tuple[list, list]:
    """Per-step (State, Observation) pytrees (device arrays) from an inputs dict."""


    T = int(inputs["obs_p"].shape[0])
    obs0 = C.Observation.make(inputs["obs_p"][0], inputs["obs_q"][0], inputs["obs_wrench"][0])
    template = C.init(params, obs0)
    flat0, treedef = jax.tree_util.tree_flatten_with_path(template)
    names0 = [jax.tree_util.keystr(path) for path, _ in flat0]
    n = int(inputs["n_state_leaves"])
    if "state_names" in inputs:  # by name; a State field the recording lacks keeps init's value
        rec = {str(nm): i for i, nm in enumerate(np.asarray(inputs["state_names"]).tolist())}
        src = [rec.get(nm) for nm in names0]
        unknown = sorted(set(rec) - set(names0))
        if unknown:
            raise ValueError(f"inputs hold state fields {unknown} that this controller's State lacks")
    elif n == len(names0):  # older files: positional
        src = list(range(n))
    else:
        raise ValueError(f"inputs hold {n} unnamed state leaves, this controller's State has {len(names0)}: "
                         "record them again (--save-inputs)")
    states, obss = [], []
    for t in range(T):
        leaves = [jnp.asarray(l0 if i is None else inputs[f"state_{i}"][t], dtype=l0.dtype)
                  for i, (_, l0) in zip(src, flat0)]
        states.append(jax.tree.unflatten(treedef, leaves))
        obss.append(C.Observation.make(inputs["obs_p"][t], inputs["obs_q"][t], inputs["obs_wrench"][t],
                                       bool(inputs["obs_wrench_valid"][t]), bool(inputs["obs_sealed"][t])))
    return states, obss


def stack_batch(states: list, obss: list, B: int):
    """B (state, obs) pairs taken cyclically from the recording, stacked on a leading axis."""

    idx = np.arange(B) % len(states)
    st = jax.tree.map(lambda *xs: jnp.stack(xs)[idx], *states)
    ob = jax.tree.map(lambda *xs: jnp.stack(xs)[idx], *obss)
    return st, ob


# ---------------------------------------------------------------------------------------------
# timing helpers


def _stats(ms: np.ndarray) -> dict:
    ms = np.asarray(ms, float)
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(np.mean(ms)), "min_ms": float(np.min(ms)), "n": int(ms.size)}


def evict_caches(mb: float):
    """A callable that writes one byte in every 64-byte line of a fresh ``mb`` MB buffer, which
    evicts a CPU cache hierarchy smaller than that from the previous call's data and code (what
    a live loop's step finds after the plant or the host has run).  ValueError unless mb > 0."""
    if not mb > 0:
        raise ValueError(f"--evict-cache-mb must be > 0 (MB), got {mb}")
    buf = np.zeros(int(mb * 2**20), np.uint8)

    def evict():
        buf[::64] += 1

    return evict


def time_calls(fn, args_list: list, n: int, warmup: int = 20, desc: str | None = None, progress: bool = False,
               before=None):
    """Call ``fn(*args_list[i % len])`` n times after ``warmup`` calls; each call blocks until
    ready.  ``before()``, if given, runs (untimed) before every timed call, e.g.
    :func:`evict_caches`.  Returns the per-call wall times (ms)."""
    return time_interleaved({desc: (fn, args_list)}, n, warmup=warmup, progress=progress, before=before,
                            desc=desc, unit="call")[desc]


def time_interleaved(calls: dict, n: int, warmup: int = 20, progress: bool = False, before=None,
                     desc: str | None = "interleaved", unit: str = "round") -> dict:
    """The calls of ``calls = {name: (fn, args_list)}`` timed round-robin: call i of every name
    runs before call i + 1 of any, so a load that drifts during the run (another job on a shared
    machine) weighs on every name alike and their ratios stay comparable.  ``before()``, if
    given, runs (untimed) before every timed call.  Returns the per-call wall times (ms) per name."""

    for fn, args in calls.values():
        for i in range(warmup):
            jax.block_until_ready(fn(*args[i % len(args)]))
    out = {name: np.empty(n) for name in calls}
    it = range(n)
    if progress:

        it = tqdm(it, desc=desc, unit=unit, leave=False, mininterval=0.5)
    tick = time.perf_counter
    for i in it:
        for name, (fn, args) in calls.items():
            a = args[i % len(args)]
            if before is not None:
                before()
            t0 = tick()
            jax.block_until_ready(fn(*a))
            out[name][i] = (tick() - t0) * 1e3
    return out


def count_kernels(fn, args_list: list, reps: int = 20) -> dict:
    """XLA CPU kernels ("thunks") executed per call of the jitted ``fn``, from a profiler
    trace of ``reps`` calls (leaf thunk events; while/cond wrappers, dispatch and waits are
    not counted), plus the numbers of argument and result buffers.  The count does not
    depend on the load (unlike the times); loops count their iterations.  CPU only: on
    other backends, or without the profiler's trace, returns the buffer counts alone."""


    a0 = args_list[0]
    out = {"argument_buffers": len(jax.tree_util.tree_leaves(a0)),
           "result_buffers": len(jax.tree_util.tree_leaves(jax.eval_shape(fn, *a0)))}
    if jax.default_backend() != "cpu":
        return out
    skip = ("ThunkExecutor", "PjitFunction", "CommonPjRt", "$", "Handle", "Parse", "Allocate", "end:", "Wait",
            "while", "cond", "ThreadpoolListener", "PythonRefManager", "DevicePut")
    try:
        for i in range(5):
            jax.block_until_ready(fn(*args_list[i % len(args_list)]))
        with tempfile.TemporaryDirectory() as d:
            jax.profiler.start_trace(d, create_perfetto_trace=True)
            try:
                for i in range(reps):
                    jax.block_until_ready(fn(*args_list[i % len(args_list)]))
            finally:
                jax.profiler.stop_trace()
            f = glob.glob(d + "/**/*.trace.json.gz", recursive=True)[0]
            ev = [e for e in json.load(gzip.open(f))["traceEvents"] if e.get("ph") == "X"]
        out["kernels_per_call"] = sum(not e["name"].startswith(skip) for e in ev) / reps
    except Exception as e:  # no profiler plugin / trace format changed
        out["kernel_count_error"] = f"{type(e).__name__}: {e}"
    return out


class _CompileCounter:
    """Counts XLA backend compilations (jax.monitoring duration events) while enabled."""

    def __init__(self):

        self.count = 0
        self.on = False

        def listener(event, duration, **kw):
            if self.on and event == "/jax/core/compile/backend_compile_duration":
                self.count += 1

        jax.monitoring.register_event_duration_secs_listener(listener)


def machine_info() -> dict:

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        aff = sorted(os.sched_getaffinity(0))
    except AttributeError:
        aff = None
    dev = jax.devices()[0]
    return {"cpu_model": cpu, "cores": os.cpu_count(), "affinity": aff, "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__, "x64": bool(jax.config.read("jax_enable_x64")),
            "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "async_dispatch": bool(jax.config.read("jax_cpu_enable_async_dispatch"))}


def pin_process(core: int) -> None:
    """Pin the process (every existing thread; later threads inherit) to one CPU core."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {core})
        except OSError:
            pass


# ---------------------------------------------------------------------------------------------
# the benchmark


def _cmd_np(cmd) -> np.ndarray:
    return np.concatenate([np.asarray(cmd.p), np.asarray(cmd.q)])


def _components(params, states, obss, n: int, progress: bool) -> dict:
    """Each component jitted alone on the same inputs (per recorded step)."""


    task = params.task

    def pre(st, ob):
        g_h = sp.pose_from_quat(ob.p, ob.q)
        W = jnp.where(ob.wrench_valid, S.flange_to_cup_wrench(task, ob.wrench), st.W_prev)
        return g_h, W

    knn = jax.jit(lambda cup, W: cup.neighbours(W)[0])
    fit = jax.jit(lambda cup, W, idx: cup._one(W, idx)[:2])

    def est_build(p, st, g_h, W, K, Xk):
        return E.estimation_qp(p.task, K, Xk, W, st.g_o, st.g_h_prev, g_h, p.est_weights, p.estimator, p.est_rank,
                               st.anchors)[0]

    def ctl_inputs(p, st, g_h, est_sol):
        v_o = jnp.where(jnp.all(jnp.isfinite(est_sol.x)), est_sol.x, 0.0)
        g_o = sp.retract(st.g_o, v_o)
        S_v, v_goal, _ = tilt_goal(p.plan, p.task, st.t, g_o)
        return g_o, S_v, v_goal

    def ctl_build(p, st, g_h, W, K, g_o, S_v, v_goal):
        return CT.control_qp(p.task, K, W, g_o, g_h, st.R_h0, S_v, v_goal, st.lam_prev, p.ctl_weights, p.finger,
                             p.ctl_rank, st.anchors)

    est_b = jax.jit(est_build)
    ctl_b = jax.jit(ctl_build)
    solve_e = jax.jit(lambda qp, warm: Q.solve(qp, params.est_backend, warm))
    solve_c = jax.jit(lambda qp, warm: Q.solve(qp, params.ctl_backend, warm))
    est_full = jax.jit(lambda p, st, g_h, W, K, Xk: E.estimate(
        p.task, K, Xk, W, st.g_o, st.g_h_prev, g_h, p.est_weights, p.estimator, p.est_backend, st.est_warm,
        p.est_rank, st.anchors).g_o)
    ctl_full = jax.jit(lambda p, st, g_h, W, K, g_o, S_v, v_goal: CT.control(
        p.task, K, W, g_o, g_h, st.R_h0, S_v, v_goal, st.lam_prev, p.ctl_weights, p.finger, p.ctl_backend,
        st.ctl_warm, p.ctl_rank, st.anchors).g_h_cmd)
    cup = params.cup
    rows = {k: [] for k in ("knn", "spd", "eb", "es", "cb", "cs", "ef", "cf")}
    for st, ob in zip(states, obss):
        g_h, W = jax.jit(pre)(st, ob)
        idx = knn(cup, W)
        K, Xk = fit(cup, W, idx)
        eqp = est_b(params, st, g_h, W, K, Xk)
        esol = solve_e(eqp, st.est_warm)
        g_o, S_v, v_goal = jax.jit(ctl_inputs)(params, st, g_h, esol)
        cqp = ctl_b(params, st, g_h, W, K, g_o, S_v, v_goal)
        rows["knn"].append((cup, W))
        rows["spd"].append((cup, W, idx))
        rows["eb"].append((params, st, g_h, W, K, Xk))
        rows["es"].append((eqp, st.est_warm))
        rows["cb"].append((params, st, g_h, W, K, g_o, S_v, v_goal))
        rows["cs"].append((cqp, st.ctl_warm))
        rows["ef"].append((params, st, g_h, W, K, Xk))
        rows["cf"].append((params, st, g_h, W, K, g_o, S_v, v_goal))
    fns = {"knn": knn, "spd": fit, "eb": est_b, "es": solve_e, "cb": ctl_b, "cs": solve_c, "ef": est_full,
           "cf": ctl_full}
    names = {"knn": "knn", "spd": "spd_fit", "eb": "est_qp_build", "es": "est_qp_solve", "cb": "ctl_qp_build",
             "cs": "ctl_qp_solve", "ef": "est_qp", "cf": "ctl_qp"}
    out = {}
    for key, fn in fns.items():
        out[names[key]] = _stats(time_calls(fn, rows[key], n, warmup=10, desc=names[key], progress=progress))
    # levers on the kNN that need no library change: lax.top_k, and float32 distances (blocked)


    cup_topk = dataclasses.replace(cup, knn="top_k")
    wt32 = (jnp.asarray(cup.W) * cup.dist_weight).T.astype(jnp.float32)

    def knn32(wt, dw, W):
        q = (W * dw).astype(jnp.float32)
        d2 = sum((wt[a] - q[a]) ** 2 for a in range(6))
        return smallest_k(d2, cup.k)

    k32 = jax.jit(knn32)
    out["knn_lever_top_k"] = _stats(time_calls(knn, [(cup_topk, r[1]) for r in rows["knn"]], n, warmup=10,
                                               desc="knn top_k", progress=progress))
    out["knn_lever_float32"] = _stats(time_calls(k32, [(wt32, cup.dist_weight, r[1]) for r in rows["knn"]], n,
                                                 warmup=10, desc="knn f32", progress=progress))
    same = [set(np.asarray(k32(wt32, cup.dist_weight, r[1])).tolist()) == set(np.asarray(knn(cup, r[1])).tolist())
            for r in rows["knn"]]
    out["knn_lever_float32"]["same_neighbours_fraction"] = float(np.mean(same))
    return out


def components_batched(params, states, obss, B: int, n: int = 20, progress: bool = False) -> dict:
    """Each component as ``jax.jit(jax.vmap(component))`` over ``B`` independent steps (the
    recorded ones, cyclically), on the intermediate values of the batched step: distances,
    the kNN selection, the whole kNN, the SPD fit (two 6×6 ``eigh``), the estimation QP
    (build + solve), the control QP (build + solve) and, inside it, the null-space
    reduction.  Per component: median / min call (ms) over ``n`` calls and the share of the
    sum of the medians.  Where a GPU spends its time in the batched step (``--components-batch``)."""


    task, cup = params.task, params.cup
    st, ob = stack_batch(states, obss, int(B))

    def pre(st, ob):
        g_h = sp.pose_from_quat(ob.p, ob.q)
        return g_h, jnp.where(ob.wrench_valid, S.flange_to_cup_wrench(task, ob.wrench), st.W_prev)

    def dist(Wq):
        wt = (cup.W * cup.dist_weight).T
        qs = Wq * cup.dist_weight
        return sum((wt[a] - qs[a]) ** 2 for a in range(6))

    def est(st, g_h, W, K, Xk):
        qp = E.estimation_qp(task, K, Xk, W, st.g_o, st.g_h_prev, g_h, params.est_weights, params.estimator,
                             params.est_rank, st.anchors)[0]
        return qp, Q.solve(qp, params.est_backend, st.est_warm)

    def ctl_in(st, esol):
        g_o = sp.retract(st.g_o, jnp.where(jnp.all(jnp.isfinite(esol.x)), esol.x, 0.0))
        S_v, v_goal, _ = tilt_goal(params.plan, task, st.t, g_o)
        return g_o, S_v, v_goal

    def ctl_qp(st, g_h, W, K, g_o, S_v, v_goal):
        return CT.control_qp(task, K, W, g_o, g_h, st.R_h0, S_v, v_goal, st.lam_prev, params.ctl_weights,
                             params.finger, params.ctl_rank, st.anchors)

    V = lambda f: jax.jit(jax.vmap(f))
    g_h, W = V(pre)(st, ob)
    d2 = V(dist)(W)
    idx = V(lambda Wq: cup.neighbours(Wq)[0])(W)
    K, Xk = V(lambda Wq, i: cup._one(Wq, i)[:2])(W, idx)
    eqp, esol = V(est)(st, g_h, W, K, Xk)
    g_o, S_v, v_goal = V(ctl_in)(st, esol)
    cqp = V(ctl_qp)(st, g_h, W, K, g_o, S_v, v_goal)
    cases = {
        "distances": (V(dist), (W,)),
        "knn_select": (V(lambda d: smallest_k(d, cup.k)), (d2,)),
        "knn": (V(lambda Wq: cup.neighbours(Wq)[0]), (W,)),
        "spd_fit": (V(lambda Wq, i: cup._one(Wq, i)[:2]), (W, idx)),
        "est_qp": (V(lambda *a: est(*a)[1].x), (st, g_h, W, K, Xk)),
        "ctl_qp_build": (V(ctl_qp), (st, g_h, W, K, g_o, S_v, v_goal)),
        "ctl_qp_reduce": (V(lambda qp: tuple(Q.reduce_qp(qp))[:-1]), (cqp,)),
        "ctl_qp_solve": (V(lambda qp, w: Q.solve(qp, params.ctl_backend, w).x), (cqp, st.ctl_warm)),
    }
    out = {}
    for name, (fn, args) in cases.items():
        out[name] = _stats(time_calls(fn, [args], n, warmup=2, desc=f"vmap {name} B={B}", progress=progress))
    tot = sum(v["median_ms"] for v in out.values())
    for v in out.values():
        v["share_of_sum"] = v["median_ms"] / tot
    out["batch"] = int(B)
    return out


def _cost(compiled) -> dict:
    res = {}
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        res["flops"] = float(ca.get("flops", float("nan")))
        res["bytes_accessed"] = float(ca.get("bytes accessed", float("nan")))
    except Exception as e:  # not every backend reports
        res["cost_analysis_error"] = str(e)
    try:
        res["hlo_instructions"] = sum(" = " in ln for ln in compiled.as_text().splitlines())
    except Exception:
        pass
    try:
        ma = compiled.memory_analysis()
        res.update({"temp_bytes": int(ma.temp_size_in_bytes), "argument_bytes": int(ma.argument_size_in_bytes),
                    "output_bytes": int(ma.output_size_in_bytes)})
    except Exception as e:
        res["memory_analysis_error"] = str(e)
    return res


def run_bench(inputs: dict, *, n_steps: int = 1000, backends=None, levers=(),
              batches=(1, 64, 1024), skip_reference: bool = False, components: bool = True,
              progress: bool = True, ref_steps: int | None = None, cmd_tol: float = 1e-6,
              batch_backends=None, kernels: bool = True, components_batch: tuple[int, ...] = (),
              interleave: bool = True, evict_mb: float = 0.0) -> dict:
    """All measurements on one set of inputs; returns the JSON-able result dict.

    backends: ``"BACKEND[@COORDS]"`` specs (default :func:`default_backends`: the main job's first).
    kernels: also count the XLA CPU kernels per step (:func:`count_kernels`).
    interleave: with more than one backend, also time their specialised steps round-robin
    (:func:`time_interleaved`, ``n_steps`` rounds): ``interleaved`` in each backend's entry and
    ``interleaved_vs_first`` (each one's median over the first's).
    evict_mb: if > 0, also time each specialised step with the caches evicted before every call
    (:func:`evict_caches` of that many MB): ``cold`` in each backend's ``specialized`` entry."""
    backends = default_backends() if backends is None else tuple(backends)
    evict = evict_caches(evict_mb) if evict_mb else None


    res: dict[str, Any] = {"machine": machine_info(), "loadavg_start": list(os.getloadavg())}
    res["inputs"] = {"recorded_steps": int(inputs["obs_p"].shape[0]), "dataset_samples": int(inputs["ds_X"].shape[0]),
                     "k": int(inputs["k"]), "dataset": json.loads(str(inputs["dataset_meta"]) or "{}")}
    counter = _CompileCounter()
    per_backend: dict[str, Any] = {}
    commands: dict[str, list] = {}
    base = None
    params_by: dict[str, Any] = {}
    specialized: dict[str, Any] = {}
    for name in list(backends) + list(levers):
        bname, coords = split_spec(name)
        params = make_params(inputs, backend=Q.parse_backend(bname), coords=coords)
        params_by[name] = params
        states, obss = unpack(inputs, params)
        base = base or (params, states, obss)
        step = jax.jit(C.step)
        t0 = time.perf_counter()
        jax.block_until_ready(step(params, states[0], obss[0]))
        compile_s = time.perf_counter() - t0
        args = [(params, s, o) for s, o in zip(states, obss)]
        outs = [jax.device_get(step(*a)) for a in args]
        cache0 = step._cache_size()
        counter.on, counter.count = True, 0
        ms = time_calls(step, args, n_steps, warmup=50, desc=f"step [{name}]", progress=progress)
        counter.on = False
        cache1 = step._cache_size()
        info = [o[2] for o in outs]
        commands[name] = [_cmd_np(o[1]) for o in outs]
        compiled = step.lower(*args[0]).compile()
        per_backend[name] = {
            **_stats(ms), "compile_s": compile_s, "jit_cache_entries_before": int(cache0),
            "jit_cache_entries_after": int(cache1), "compiles_during_timing": int(counter.count),
            "est_iterations": _it_stats([int(i.est_iterations) for i in info]),
            "ctl_iterations": _it_stats([int(i.ctl_iterations) for i in info]),
            "all_good": bool(all(bool(i.good) for i in info)),
            "modes": sorted({int(o[1].mode) for o in outs}), **_cost(compiled),
        }
        if kernels:
            per_backend[name].update(count_kernels(step, args))
        # the same step with the parameters baked in (controller.specialize: the live loop's choice)
        sstep = C.specialize(params)
        t0 = time.perf_counter()
        jax.block_until_ready(sstep(states[0], obss[0]))
        s_compile = time.perf_counter() - t0
        sargs = [(s, o) for s, o in zip(states, obss)]
        specialized[name] = (sstep, sargs)
        s_cmd = [_cmd_np(jax.device_get(sstep(*a))[1]) for a in sargs]
        s_cache0 = sstep._cache_size()
        ms_s = time_calls(sstep, sargs, n_steps, warmup=50, desc=f"specialized step [{name}]", progress=progress)
        per_backend[name]["specialized"] = {
            **_stats(ms_s), "compile_s": s_compile,
            "recompiled": bool(sstep._cache_size() != s_cache0),
            "max_command_diff_vs_step": float(np.max([np.max(np.abs(a - b)) for a, b in zip(s_cmd, commands[name])])),
            **(count_kernels(sstep, sargs) if kernels else {})}
        if evict is not None:
            ms_c = time_calls(sstep, sargs, n_steps, warmup=50, desc=f"specialized step, caches evicted [{name}]",
                              progress=progress, before=evict)
            per_backend[name]["specialized"]["cold"] = {**_stats(ms_c), "evict_mb": float(evict_mb)}
    first = backends[0]
    if interleave and len(specialized) > 1:
        ms_i = time_interleaved(specialized, n_steps, warmup=20, progress=progress)
        for name, v in ms_i.items():
            per_backend[name]["specialized"]["interleaved"] = _stats(v)
        m0 = float(np.median(ms_i[first]))
        res["interleaved_vs_first"] = {name: float(np.median(v)) / m0 for name, v in ms_i.items()}
    params, states, obss = base
    fb = per_backend[first]
    res.update(specialized_ms_median=fb["specialized"]["median_ms"], specialized_ms_p99=fb["specialized"]["p99_ms"])
    res.update(step_ms_median=fb["median_ms"], step_ms_p99=fb["p99_ms"], compile_s=fb["compile_s"],
               step_backend=first, recompiled=bool(fb["jit_cache_entries_after"] != fb["jit_cache_entries_before"]
                                                   or fb["compiles_during_timing"] > 0))
    # ---- the numpy + CVXOPT reference -----------------------------------------------
    if not skip_reference:

        ref = ReferenceController(params)  # the headline's configuration (the main job's by default)
        T = len(states)
        sn = [jax.device_get(s) for s in states]
        on = [jax.device_get(o) for o in obss]

        def ref_commands(r):
            return [np.concatenate([c["p"], c["q"]]) for c, _ in (r.step(s, o) for s, o in zip(sn, on))]

        ref_cmd = {split_spec(first)[1]: ref_commands(ref)}
        for name in per_backend:  # a reference of the same cup coordinates for every row
            c_ = split_spec(name)[1]
            if c_ not in ref_cmd:
                ref_cmd[c_] = ref_commands(ReferenceController(params_by[name]))
        n_ref = int(ref_steps or n_steps)
        timings: dict = {}
        ms = np.empty(n_ref)
        for i in range(min(10, n_ref)):
            ref.step(sn[i % T], on[i % T])
        it = range(n_ref)
        if progress:

            it = tqdm(it, desc="reference (numpy+CVXOPT)", unit="step", leave=False, mininterval=0.5)
        for i in it:
            t0 = time.perf_counter()
            ref.step(sn[i % T], on[i % T], timings)
            ms[i] = (time.perf_counter() - t0) * 1e3
        rst = _stats(ms)
        res["reference"] = {**rst, "components": {k: _stats(np.asarray(v) * 1e3) for k, v in timings.items()}}
        res["reference_ms_median"] = rst["median_ms"]
        res["reference_ms_p99"] = rst["p99_ms"]
        res["speedup"] = rst["median_ms"] / res["step_ms_median"]
        res["specialized_speedup"] = rst["median_ms"] / res["specialized_ms_median"]
        for name in per_backend:
            d = np.max([np.max(np.abs(a - b)) for a, b in zip(commands[name], ref_cmd[split_spec(name)[1]])])
            per_backend[name]["max_command_diff_vs_reference"] = float(d)
            per_backend[name]["speedup_vs_reference"] = rst["median_ms"] / per_backend[name]["median_ms"]
        res["max_command_diff"] = per_backend[first]["max_command_diff_vs_reference"]
        res["commands_match"] = bool(res["max_command_diff"] <= cmd_tol)
        res["command_tolerance"] = cmd_tol
    res["backends"] = per_backend
    # ---- components ---------------------------------------------------------------------
    if components:
        comp = _components(params, states, obss, max(200, n_steps // 2), progress)
        parts = ["knn", "spd_fit", "est_qp", "ctl_qp"]
        comp["assembly_and_fault_logic"] = {"median_ms": res["step_ms_median"] - sum(comp[p]["median_ms"] for p in parts),
                                            "note": "full step median minus the medians of " + ", ".join(parts)}
        res["components"] = comp
    # ---- batched ------------------------------------------------------------------------
    batched: dict[str, dict] = {}
    vstep = jax.jit(jax.vmap(C.step, in_axes=(None, 0, 0)))
    for name in (batch_backends if batch_backends is not None else backends):
        pb = params_by.get(name) or make_params(inputs, backend=Q.parse_backend(split_spec(name)[0]),
                                                coords=split_spec(name)[1])
        batched[name] = {}
        for B in batches:
            st, ob = stack_batch(states, obss, int(B))
            t0 = time.perf_counter()
            compiled = vstep.lower(pb, st, ob).compile()
            comp_s = time.perf_counter() - t0
            _, cmd, info = jax.device_get(compiled(pb, st, ob))
            reps = int(max(3, min(100, 20000 // int(B))))
            ms = time_calls(compiled, [(pb, st, ob)], reps, warmup=2, desc=f"vmap {name} B={B}", progress=progress)
            cost = _cost(compiled)
            per = {k.replace("_bytes", "_bytes_per_step"): v / B for k, v in cost.items() if k.endswith("_bytes")}
            batched[name][str(B)] = {
                "batch": int(B), **_stats(ms), "steps_per_s": float(B / (np.median(ms) * 1e-3)), "compile_s": comp_s,
                "good_fraction": float(np.mean(np.asarray(info.good))),
                "ctl_iterations_max": int(np.max(np.asarray(info.ctl_iterations))), **cost, **per}
    res["batched"] = batched
    if components_batch:
        res["components_batched"] = {str(B): components_batched(params, states, obss, int(B), progress=progress)
                                     for B in components_batch}
    res["loadavg_end"] = list(os.getloadavg())
    return res


def _it_stats(v):
    v = np.asarray(v)
    return {"median": float(np.median(v)), "max": int(v.max()), "min": int(v.min())}


def _table(res: dict) -> str:
    L = [f"machine: {res['machine']['cpu_model']} ({res['machine']['cores']} cores, affinity "
         f"{res['machine']['affinity']}), jax {res['machine']['jax']}, x64 {res['machine']['x64']}",
         f"load average start {res['loadavg_start'][0]:.2f}, end {res['loadavg_end'][0]:.2f}",
         f"inputs: {res['inputs']['recorded_steps']} recorded steps, {res['inputs']['dataset_samples']} samples, "
         f"k = {res['inputs']['k']}", "",
         "| step | median (ms) | p99 (ms) | compile (s) | est / ctl iters (median) | max cmd diff |",
         "|---|---|---|---|---|---|"]
    for name, b in res["backends"].items():
        L.append(f"| JAX {name} | {b['median_ms']:.3f} | {b['p99_ms']:.3f} | {b['compile_s']:.1f} | "
                 f"{b['est_iterations']['median']:.0f} / {b['ctl_iterations']['median']:.0f} | "
                 f"{b.get('max_command_diff_vs_reference', float('nan')):.2e} |")
        if "specialized" in b:
            sp_ = b["specialized"]
            L.append(f"| JAX {name}, params baked in (`controller.specialize`) | {sp_['median_ms']:.3f} | "
                     f"{sp_['p99_ms']:.3f} | {sp_['compile_s']:.1f} | – | {sp_['max_command_diff_vs_step']:.2e} vs step |")
            if "cold" in sp_:
                L.append(f"| JAX {name}, baked in, caches evicted ({sp_['cold']['evict_mb']:g} MB) before each call | "
                         f"{sp_['cold']['median_ms']:.3f} | {sp_['cold']['p99_ms']:.3f} | – | – | – |")
    if "interleaved_vs_first" in res:
        L += ["", "| specialised step, timed round-robin | median (ms) | p99 (ms) | min (ms) | median / first's |",
              "|---|---|---|---|---|"]
        for name, ratio in res["interleaved_vs_first"].items():
            v = res["backends"][name]["specialized"]["interleaved"]
            L.append(f"| JAX {name} | {v['median_ms']:.3f} | {v['p99_ms']:.3f} | {v['min_ms']:.3f} | {ratio:.3f} |")
    if "reference" in res:
        r = res["reference"]
        L.append(f"| numpy+CVXOPT | {r['median_ms']:.3f} | {r['p99_ms']:.3f} | – | – | – |")
        L.append(f"\nspeedup (reference median / JAX {res['step_backend']} median): {res['speedup']:.2f}×")
        if "specialized_speedup" in res:
            L.append(f"speedup (reference median / specialized {res['step_backend']} median): {res['specialized_speedup']:.2f}×")
    if "components" in res:
        L += ["", "| component (JAX, jitted alone) | median (ms) | p99 (ms) |", "|---|---|---|"]
        for k, v in res["components"].items():
            L.append(f"| {k} | {v['median_ms']:.3f} | {v.get('p99_ms', float('nan')):.3f} |")
    if "reference" in res:
        L += ["", "| component (reference) | median (ms) | p99 (ms) |", "|---|---|---|"]
        for k, v in res["reference"]["components"].items():
            L.append(f"| {k} | {v['median_ms']:.3f} | {v['p99_ms']:.3f} |")
    L += ["", "| vmap backend | batch | median call (ms) | steps/s | temp bytes/step | compile (s) |",
          "|---|---|---|---|---|---|"]
    for name, rows in res["batched"].items():
        for k, v in rows.items():
            L.append(f"| {name} | {k} | {v['median_ms']:.2f} | {v['steps_per_s']:.0f} | "
                     f"{v.get('temp_bytes_per_step', float('nan')):.0f} | {v['compile_s']:.1f} |")
    for B, comp in res.get("components_batched", {}).items():
        L += ["", f"| component, jit(vmap) at batch {B} | median call (ms) | min (ms) | share |", "|---|---|---|---|"]
        for k, v in comp.items():
            if isinstance(v, dict):
                L.append(f"| {k} | {v['median_ms']:.3f} | {v['min_ms']:.3f} | {100 * v['share_of_sum']:.0f} % |")
    L.append(f"\nrecompiled after warm-up: {res['recompiled']}")
    return "\n".join(L)


def main(
    steps: Annotated[int, tyro.conf.arg(help="timed step calls per configuration (after warm-up)")] = 1000,
    tilt_steps: Annotated[int, tyro.conf.arg(help="closed-loop control steps recorded on the MuJoCo plant")] = 20,
    n_samples: Annotated[int, tyro.conf.arg(help="cup dataset size (samples)")] = 10_000,
    k: Annotated[int, tyro.conf.arg(help="neighbours of the local cup model (count)")] = 20,
    jitter: Annotated[float, tyro.conf.arg(help="synthetic dataset: Gaussian jitter (fraction of each column's std)")] = 0.02,
    backend: Annotated[tuple[str, ...] | None, tyro.conf.arg(help="controllers timed for the full step, BACKEND[@COORDS] (first = headline; default: the main job's, i.e. `cupjax tilt`'s TiltConfig() backend and cup coordinates, then the other backend, then the interior point in the other coordinates): BACKEND interior (early exit), interior:ITERS, interior-scan:ITERS, boxosqp, boxosqp:TOL, boxosqp-admm[:TOL] (ADMM alone: no polishing, no interior-point fallback), boxosqp-jaxopt[:TOL] (jaxopt's own one-step iteration); COORDS physical | conjugate")] = None,
    lever: Annotated[tuple[str, ...], tyro.conf.arg(help="extra backend variants to time (same syntax), e.g. interior:12")] = (),
    batch: Annotated[tuple[int, ...], tyro.conf.arg(help="vmap batch sizes (independent steps per call); on a GPU add 16384")] = (1, 64, 1024),
    batch_backend: Annotated[tuple[str, ...] | None, tyro.conf.arg(help="QP backends for the vmap runs (default: --backend)")] = None,
    skip_reference: Annotated[bool, tyro.conf.arg(help="do not run the numpy+CVXOPT reference (no cvxopt import)")] = False,
    skip_components: Annotated[bool, tyro.conf.arg(help="skip the per-component breakdown")] = False,
    ref_steps: Annotated[int | None, tyro.conf.arg(help="timed reference steps (default: --steps)")] = None,
    inputs: Annotated[Path | None, tyro.conf.arg(help="replay recorded inputs (npz from --save-inputs); no MuJoCo needed")] = None,
    save_inputs_to: Annotated[Path | None, tyro.conf.arg(name="save-inputs", help="write the recorded inputs (npz) here")] = None,
    plant_cup: Annotated[Literal["analytic", "fitted"] | None, tyro.conf.arg(help=PLANT_CUP_HELP + "; the plant the inputs are recorded on, and the controller learns from its collection (as cupjax tilt); not with --inputs")] = None,
    stiffness_from: Annotated[Literal["wrench", "deformation"] | None, tyro.conf.arg(help=STIFFNESS_FROM_HELP + "; of the recorded controller, default the main job's; not with --inputs, whose file carries it")] = None,
    pin_core: Annotated[int, tyro.conf.arg(help="pin the process (every thread) to this CPU core (default 0: the targets are for one core, and on these VMs cross-core wake-ups cost more than the second core gives; −1: no pinning)")] = 0,
    cold_compile: Annotated[bool, tyro.conf.arg(help="disable the persistent compilation cache so compile times are cold")] = True,
    init_height: Annotated[Literal["observe", "off", "table", "pad"], tyro.conf.arg(help="how the controller handles table-height and pad errors: observe = estimate the table height, the contact point's offset along the face normal, the block's offset across the pivot edge and the contact's compliance online by recursive least squares (mm, mm, mm, mm/N in the JSON's height_estimate_mm); off = ignore them (the paper's method); table / pad = take the first wrench's height error once as a table height error or as a pad on the top face; default: the main job's (observe); the numpy+CVXOPT reference reads the table height (m) and contact point (m) from the replayed state, so the 1e-6 command check holds in every mode")] = MAIN.init_height,  # type: ignore[assignment]
    count_kernels_: Annotated[bool, tyro.conf.arg(name="count-kernels", help="count the XLA CPU kernels (thunks) per step from a profiler trace of 20 steps, and the step's argument / result buffers (counts, not times)")] = True,
    components_batch: Annotated[tuple[int, ...], tyro.conf.arg(help="also time each component as jit(vmap(component)) at these batch sizes (independent steps per call; ms per call): where a GPU spends its time")] = (),
    interleave: Annotated[bool, tyro.conf.arg(help="also time the backends' specialised steps round-robin (--steps rounds; ms per call), so that their ratios are measured side by side under the same load")] = True,
    evict_cache_mb: Annotated[float, tyro.conf.arg(help="also time each specialised step with the CPU caches evicted before every call by writing this many MB (untimed; 0 = off): the step as a live loop finds it after the plant or the host has run (ms per call)")] = 0.0,
    out: Annotated[Path | None, tyro.conf.arg(help=OUT_HELP)] = None,
    json_out: Annotated[bool, tyro.conf.arg(name="json", help="print the summary as JSON on stdout (no progress bar)")] = False,
) -> int:
    """Benchmark the estimation–control step (times in ms, throughput in steps/s, memory in bytes).
    Exit code 1 when the jitted step's commands differ from the numpy + CVXOPT reference's."""

    if not evict_cache_mb >= 0:
        print(f"cupjax bench: --evict-cache-mb must be ≥ 0 (MB written before each call; 0 = off), got "
              f"{evict_cache_mb}", file=sys.stderr)
        return 2
    if inputs is not None and (plant_cup is not None or stiffness_from is not None):
        print("cupjax bench: --plant-cup / --stiffness-from choose the recording; --inputs replays a recorded file, "
              "which carries its own", file=sys.stderr)
        return 2
    results = Results.of(out, "bench")

    if not skip_reference:  # before any timing: the comparison needs the optional CVXOPT
        try:
            require("cvxopt", "the numpy + CVXOPT reference")
        except MissingExtra as e:
            print(f"cupjax bench: {e} (or pass --skip-reference)", file=sys.stderr)
            return 2
    if pin_core >= 0:
        pin_process(pin_core)
    if cold_compile:
        jax.config.update("jax_enable_compilation_cache", False)
    if inputs is not None:
        inp = load_inputs(inputs)
    else:
        inp = record_inputs(tilt_steps, n_samples, k, jitter, progress=not json_out, plant_cup=plant_cup,
                            stiffness_from=stiffness_from)
    inp["init_height"] = init_height
    if save_inputs_to is not None:
        save_inputs(inp, save_inputs_to)
    res = run_bench(inp, n_steps=steps, backends=backend, levers=lever, batches=batch, skip_reference=skip_reference,
                    components=not skip_components, progress=not json_out, ref_steps=ref_steps,
                    batch_backends=batch_backend, kernels=count_kernels_, components_batch=components_batch,
                    interleave=interleave, evict_mb=evict_cache_mb)
    res["init_height"] = init_height
    res["command"] = "cupjax bench " + " ".join(os.sys.argv[2:]) if len(os.sys.argv) > 1 else "cupjax bench"
    if results is not None:
        results.write_json(res)
    print(json.dumps(res, indent=2) if json_out else _table(res))
    return 0 if res.get("commands_match", True) else 1

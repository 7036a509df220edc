"""The block-tilting experiment on the simulated plant: the imperative shell around the step.

This wires the pieces together exactly as hardware would be wired:

* the plant (:class:`cupjax.sim.MujocoPlant`) is reached **only** through the hardware
  protocols (robot pose feedback, wrist wrench, vacuum reading);
* the controller is the jitted :func:`cupjax.controller.step`, compiled once before the
  loop starts, wrapped by :class:`ControllerPolicy` into the host loop's policy interface;
* the host loop is :func:`cupjax.hw.loop.run_loop` (the same loop that drives hardware)
  with a simulated clock, so the plant advances exactly one control period per cycle;
* ground truth (``plant.truth()``) is read after each cycle for evaluation only.

``run_tilt(TiltConfig(...))`` returns a :class:`TiltResult` whose ``summary()`` is the
JSON that ``cupjax tilt --json`` prints.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

__all__ = ["TiltConfig", "TiltResult", "ControllerPolicy", "make_scenario", "make_task", "make_controller", "height_prior_si",
           "controller_seal",
           "run_tilt", "plot_tilt", "plot_tilt_seeds", "plot_wrench_conditions"]


@dataclass(frozen=True)
class TiltConfig:
    """One simulated tilt (SI inside; the ``*_mm`` / ``*_deg`` fields are converted here).

    block: "wood" (76.8 mm, 108 g cube) or "metal" (54.5 × 62 × 50 mm, 0.978 kg).
    contact: cup position preset for the wooden cube (0 = task_normal, 1..6 = task_normal_contact1..6).
    goal_deg: final tilt angle (deg). rate_deg: tilt per control step (deg/step).
    table_offset_mm, pad_mm, mass_scale, stiffness_scale, friction: plant errors the
        controller is not told (mm, mm, –, –, –; friction None = nominal 1.0).
    seed: sensor-noise seed. estimator: "energy" | "paper" | "fit". backend: QP backend.
    finger: "cup" or "point". dataset: cup dataset checkpoint (default: the shipped one).
    k: neighbours of the local cup model. settle_steps: extra control steps after the plan.
    ft_lowpass_hz: the wrist sensor's on-board low-pass filter (Hz; 0 = raw samples).
    cup_coords: wrench coordinates of the cup model's SPD fit: "conjugate" (default: each
        sample's W mapped to the force conjugate to X, whose Jacobian is the symmetric strain-
        energy Hessian, so the SPD fit has no symmetry bias; on the simulated datasets it is
        2–3× more accurate held out, and it is what tilts the metal block within 1°,
        docs/results.md) or "physical" (the paper's fit on the measured W; better on the
        paper's hardware calibration data, docs/cup_model.md).
    seal: the controller's seal constraints: "box" (the paper's published bounds), "ring"
        (Dex-Net ring model with the plant cup's identified parameters) or "auto" (box for the
        wooden cube; ring for the metal block, which only the ring's push-for-shear allowance
        can tilt: see docs/results.md §Metal block).
    init_height: what the controller does with height errors: "observe" (default: the
        online height observer, ``controller.height_update``: table height, contact offset and
        compliance along the face normal, block offset across the pivot edge), "off" (the paper's method),
        or the first wrench's height error (``controller.initial_height``) taken as "table"
        (a table-height calibration) or "pad" (the cup sits that much above the top face).
    height_prior_mm: the observer's prior std devs of (δ, ε, ξ, κ) (mm, mm, mm, mm/N); fewer
        entries drop the last unknowns (two: (δ, ε) only).
    plant_contact: the plant's block–table contact model: "sticky" (elliptic friction cones,
        impratio 10, stiff solimp: the pivot edge creeps 0.2 mm over a 60° tilt) or "soft"
        (MuJoCo's pyramidal default of the original plant: 4.7 mm of creep).
    plant_cup: the plant's cup law: "analytic" (``cup_truth``) or "fitted" (``cup_fitted``,
        the law fitted to the paper's real cup, ``data/plant_cup``); None: the Scenario's
        default (``cupjax.sim.cup_law.DEFAULT_PLANT_CUP``).
    """

    block: Literal["wood", "metal"] = "wood"
    contact: int = 0
    goal_deg: float = 60.0
    rate_deg: float = 1.0
    table_offset_mm: float = 0.0
    pad_mm: float = 0.0
    mass_scale: float = 1.0
    stiffness_scale: float = 1.0
    friction: float | None = None
    seed: int = 0
    estimator: str = "energy"
    backend: str = "boxosqp"
    finger: str = "cup"
    dataset: str | None = None
    k: int = 20
    settle_steps: int = 10
    ft_lowpass_hz: float = 10.0
    cup_coords: str = "conjugate"
    plant_contact: str = "sticky"
    plant_cup: str | None = None
    seal: str = "auto"
    init_height: str = "observe"
    height_prior_mm: tuple = (2.0, 4.0, 0.5, 0.5)


def make_scenario(cfg: TiltConfig):
    """The plant's scenario: the nominal block plus the errors of ``cfg`` (mm → m here)."""
    from cupjax.sim import Scenario

    kw: dict[str, Any] = dict(
        table_offset=float(cfg.table_offset_mm) * 1e-3,
        pad_thickness=float(cfg.pad_mm) * 1e-3,
        mass_scale=float(cfg.mass_scale),
        cup_stiffness_scale=float(cfg.stiffness_scale),
        sensor_seed=int(cfg.seed),
        ft_lowpass_hz=float(cfg.ft_lowpass_hz),
    )
    if cfg.plant_contact == "sticky":
        kw.update(contact_cone="elliptic", contact_impratio=10.0, contact_solimp=(0.99, 0.9999, 0.001))
    elif cfg.plant_contact != "soft":
        raise ValueError(f"plant_contact must be 'sticky' or 'soft', got {cfg.plant_contact!r}")
    if cfg.friction is not None:
        kw["friction"] = float(cfg.friction)
    if cfg.plant_cup is not None:
        from cupjax.sim.cup_law import plant_cup_params

        kw["cup"] = plant_cup_params(cfg.plant_cup)
    if cfg.block == "wood":
        return Scenario.wood(contact=int(cfg.contact), **kw)
    if cfg.block == "metal":
        if cfg.contact != 0:
            raise ValueError("contact presets exist only for the wooden cube (block='wood')")
        return Scenario.metal(**kw)
    raise ValueError(f"block must be 'wood' or 'metal', got {cfg.block!r}")


def make_task(scenario, seal: str = "box"):
    """The controller's task: the scenario's *nominal* values only (no errors).

    seal: "box" (the paper's bounds, :data:`cupjax.seal.PAPER_BOX`) or "ring" (the ring model
    with the scenario cup's seal parameters, i.e. a seal identified on this cup)."""
    from cupjax.task import box_task

    if seal not in ("box", "ring"):
        raise ValueError(f"seal must be 'box' or 'ring', got {seal!r}")
    return box_task(
        seal=scenario.seal if seal == "ring" else None,
        mass=float(scenario.mass),
        half_sizes=tuple(float(x) for x in scenario.half_size),
        cup_position=tuple(float(x) for x in scenario.contact_position),
        gripper_length=float(scenario.gripper_length),
        table_z=0.0,
        mu=1.0,
    )


def load_cup_model(dataset: str | Path | None = None, k: int = 20, coords: str = "physical"):
    """The local cup model fitted on a dataset checkpoint (default: the shipped one)."""
    from cupjax.cup import CupDataset, LocalLinearCup
    from cupjax.sim import default_dataset_path

    path = Path(dataset) if dataset else default_dataset_path()
    if not path.exists():
        raise FileNotFoundError(
            f"cup dataset {path} not found; collect one with `cupjax collect --out {path}` or pass --dataset")
    return LocalLinearCup.fit(CupDataset.load(path), k=int(k), coords=coords)


def controller_seal(cfg: TiltConfig) -> str:
    """The seal model the controller uses for ``cfg`` ("auto" resolved)."""
    if cfg.seal == "auto":
        return "ring" if cfg.block == "metal" else "box"
    if cfg.seal not in ("box", "ring"):
        raise ValueError(f"seal must be 'auto', 'box' or 'ring', got {cfg.seal!r}")
    return cfg.seal


def height_prior_si(prior_mm) -> tuple[float, ...]:
    """The height observer's prior std devs in SI (m, m, m, m/N) from mm (mm, mm, mm, mm/N),
    refused with a message naming the option unless two to four positive values."""
    hp = tuple(float(x) for x in prior_mm)
    if len(hp) not in (2, 3, 4) or not all(x > 0 for x in hp):
        raise ValueError(f"height_prior_mm (--height-prior-mm) must be two to four positive std devs (table height "
                         f"mm, contact offset mm[, block offset across the edge mm[, contact compliance mm/N]]); "
                         f"got {tuple(prior_mm)}")
    return tuple(x * 1e-3 for x in hp)


def make_controller(cfg: TiltConfig, scenario, cup=None):
    """ControllerParams for the scenario's nominal task and the configured plan."""
    from cupjax.controller import ControllerParams
    from cupjax.plan import TiltPlan

    task = make_task(scenario, controller_seal(cfg))
    cup = load_cup_model(cfg.dataset, cfg.k, coords=cfg.cup_coords) if cup is None else cup
    plan = TiltPlan.make(goal_deg=float(cfg.goal_deg), rate_deg=float(cfg.rate_deg))
    return ControllerParams.make(task, cup, plan, estimator=cfg.estimator, finger=cfg.finger, backend=cfg.backend,
                                 init_height=cfg.init_height,
                                 height_prior=height_prior_si(cfg.height_prior_mm))


class ControllerPolicy:
    """The host loop's policy around the jitted step (compiled once in ``__init__``).

    Converts protocol samples to an :class:`~cupjax.controller.Observation`, carries the
    controller state between cycles, and records each cycle's info (host-side numpy).
    ``specialize``: compile the step with ``params`` baked in (:func:`cupjax.controller.specialize`:
    ≈ 15 % less per call, one compile per controller) — the live loop's choice; the default
    ``jax.jit(step)`` compiles once for every run of the same shapes (experiments, tests).
    """

    def __init__(self, params, robot0, wrench0, vacuum0=None, specialize: bool = False):
        import jax

        from cupjax import controller as C

        self._C = C
        self.params = params
        self._x64 = bool(jax.config.read("jax_enable_x64"))
        if specialize:
            fixed = C.specialize(params)
            self._step = lambda _params, state, obs: fixed(state, obs)
        else:
            self._step = jax.jit(C.step)
        self._init = jax.jit(C.init)
        obs0 = self._obs(robot0, wrench0, vacuum0)
        self.state = self._init(params, obs0)
        t0 = time.perf_counter()
        out = self._step(params, self.state, obs0)  # compile (the result is discarded: the step is pure)
        jax.block_until_ready(out)
        self.compile_s = time.perf_counter() - t0
        self._last_wrench = wrench0
        self.infos: list[dict] = []
        self.step_ms: list[float] = []

    def _obs(self, robot, wrench, vacuum):
        w = np.zeros(6) if wrench is None else np.asarray(wrench.wrench, float)
        valid = wrench is not None and not wrench.saturated and wrench.status == 0
        sealed = True if vacuum is None else bool(vacuum.sealed)
        # host numpy with the dtypes of Observation.make (float64 / bool): the jitted step takes
        # them as they are, without the five eager device transfers of jnp.asarray (≈ 1 ms/cycle)
        f = np.float64 if self._x64 else np.float32
        return self._C.Observation(np.asarray(robot.pose_p, f), np.asarray(robot.pose_q, f), np.asarray(w, f),
                                   np.asarray(bool(valid)), np.asarray(bool(sealed)))

    def __call__(self, robot, wrench, vacuum, now):
        from cupjax.hw.loop import PolicyOutput

        if wrench is None:  # no new sample this cycle: the step treats it as invalid
            wrench_use = self._last_wrench
            obs = self._obs(robot, wrench_use, vacuum)._replace(wrench_valid=np.asarray(False))
        else:
            self._last_wrench = wrench
            obs = self._obs(robot, wrench, vacuum)
        t0 = time.perf_counter()
        state, cmd, info = self._step(self.params, self.state, obs)
        cmd = [np.asarray(x) for x in cmd]
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        self.state = state
        rec = {k: np.asarray(v) for k, v in info._asdict().items()}
        rec["mode"] = int(cmd[3])
        rec["cmd_p"], rec["cmd_q"] = cmd[0], cmd[1]
        self.infos.append(rec)
        mode = self._C.MODE_NAMES.get(int(cmd[3]), str(int(cmd[3])))
        return PolicyOutput(pose_p=cmd[0], pose_q=cmd[1], ok=bool(cmd[2]) and mode != "STOP", mode=mode)


@dataclass
class TiltResult:
    """Per-step traces (numpy, SI) and the summary of one tilt."""

    config: TiltConfig
    true_tilt: np.ndarray  # (T,) rad, plant truth after each cycle
    est_tilt: np.ndarray  # (T,) rad, controller estimate
    plan_tilt: np.ndarray  # (T,) rad, planned angle for the next step
    cup_wrench: np.ndarray  # (T, 6) true cup wrench on the object at C', C' axes (plant)
    pred_cup_wrench: np.ndarray  # (T, 6) controller-predicted λ_c (on the object, C' axes)
    env_normal: np.ndarray  # (T,) true total table normal force (N)
    sealed: np.ndarray  # (T,) bool
    modes: np.ndarray  # (T,) controller modes
    cmd_p: np.ndarray  # (T, 3) commanded flange positions (m)
    cmd_q: np.ndarray  # (T, 4) commanded flange orientations (w-first)
    est_status: np.ndarray
    ctl_status: np.ndarray
    step_ms: np.ndarray
    compile_s: float
    loop: dict
    wall_s: float
    warnings: dict = field(default_factory=dict)
    height: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (T, nβ) observer's (δ, ε[, ξ[, κ]]) (m, m/N)

    def summary(self) -> dict:
        deg = np.degrees
        err = deg(np.abs(self.est_tilt - self.true_tilt)) if len(self.true_tilt) else np.array([np.nan])
        fails = int(np.sum((self.est_status != 1) | (self.ctl_status != 1)))
        f_cup = np.linalg.norm(self.cup_wrench[:, :3], axis=1) if len(self.cup_wrench) else np.array([np.nan])
        return {
            "final_angle_deg": float(deg(self.true_tilt[-1])),
            "estimated_final_angle_deg": float(deg(self.est_tilt[-1])),
            "goal_deg": float(self.config.goal_deg),
            "max_abs_estimation_error_deg": float(np.max(err)),
            "seal_lost": bool(not np.all(self.sealed)),
            "steps": int(len(self.true_tilt)),
            "step_ms_median": float(np.median(self.step_ms)),
            "step_ms_p99": float(np.percentile(self.step_ms, 99)),
            "compile_s": float(self.compile_s),
            "peak_env_normal_force_N": float(np.max(self.env_normal)),
            "peak_cup_force_N": float(np.max(f_cup)),
            "qp_failures": fails,
            "final_mode": str(self.loop.get("final_state")),
            "stop_reason": self.loop.get("stop_reason"),
            "wall_s": float(self.wall_s),
            "mujoco_warnings": int(sum(self.warnings.values())),
            # the height observer's last (table height δ, contact offset ε along the face normal)
            "height_estimate_mm": [float(x) * 1e3 for x in self.height[-1]] if len(self.height) else None,
            "scenario": dataclasses.asdict(self.config),
        }


def run_tilt(cfg: TiltConfig, progress: bool = False, cup=None) -> TiltResult:
    """Run one closed-loop tilt on the MuJoCo plant through the host loop (simulated clock)."""
    from cupjax.hw.loop import LoopConfig, SimClock, run_loop
    from cupjax.hw.safety import SafetyLimits
    from cupjax.sim import MujocoPlant

    t_wall = time.perf_counter()
    sc = make_scenario(cfg)
    params = make_controller(cfg, sc, cup=cup)
    plant = MujocoPlant(sc)
    robot0, w0, v0 = plant.robot.read(), plant.ft.read(), plant.vacuum.read()
    policy = ControllerPolicy(params, robot0, w0, v0)

    n_cycles = int(params.plan.n_steps) + int(cfg.settle_steps)
    rate = 1.0 / float(sc.control_dt)
    limits = SafetyLimits(
        workspace_lo=tuple(np.asarray(robot0.pose_p) - 0.3),
        workspace_hi=tuple(np.asarray(robot0.pose_p) + 0.3),
        max_speed_m_s=0.05 / float(sc.control_dt),
        max_rot_speed_rad_s=np.radians(10.0) / float(sc.control_dt),
    )
    trace: dict[str, list] = {k: [] for k in ("tilt", "wrench", "fn", "sealed")}

    def on_cycle(k: int) -> None:
        tr = plant.truth()  # evaluation only: never reaches the policy
        trace["tilt"].append(tr.tilt)
        trace["wrench"].append(tr.cup_wrench)
        trace["fn"].append(tr.table_normal_force)
        trace["sealed"].append(tr.sealed)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_cycles, desc="tilt", unit="step", leave=False)
    res = run_loop(
        plant.robot, plant.ft, policy, vacuum=plant.vacuum,
        config=LoopConfig(rate_hz=rate, cycles=n_cycles, limits=limits, warmup_cycles=1),
        clock=SimClock(), plant=plant, on_cycle=on_cycle,
        progress=(lambda k: bar.update(1)) if bar is not None else None,
    )
    if bar is not None:
        bar.close()
    # one more period so the last command has been executed before the final reading
    plant.advance(sc.control_dt)
    on_cycle(-1)
    infos = policy.infos
    n = min(len(infos), len(trace["tilt"]) - 1)
    get = lambda key: np.array([infos[i][key] for i in range(n)])  # noqa: E731
    # trace[k] is the plant's state as observed at cycle k (on_cycle runs after the command is
    # sent, before the plant advances); infos[k].tilt is the estimate made from that same
    # observation.  Row i compares both at cycle i + 1 (the state reached by command i).
    true = np.asarray(trace["tilt"][1:n + 1])
    est = np.concatenate([get("tilt")[1:], [np.nan]]) if n else np.array([])
    if n:
        # the last estimate is made after the loop from one more (discarded) step
        import jax

        obs = policy._obs(plant.robot.read() or robot0, plant.ft.read(), plant.vacuum.read())
        _, _, info_last = policy._step(params, policy.state, obs)
        est[-1] = float(jax.device_get(info_last.tilt))
    return TiltResult(
        config=cfg,
        true_tilt=true,
        est_tilt=est,
        plan_tilt=get("tilt_plan") if n else np.array([]),
        cup_wrench=np.asarray(trace["wrench"][1:n + 1]),
        pred_cup_wrench=get("cup_wrench") if n else np.zeros((0, 6)),
        env_normal=np.asarray(trace["fn"][1:n + 1]),
        sealed=np.asarray(trace["sealed"][1:n + 1], bool),
        modes=get("mode") if n else np.array([]),
        cmd_p=get("cmd_p") if n else np.zeros((0, 3)),
        cmd_q=get("cmd_q") if n else np.zeros((0, 4)),
        est_status=get("est_status") if n else np.array([]),
        ctl_status=get("ctl_status") if n else np.array([]),
        step_ms=np.asarray(policy.step_ms),
        compile_s=policy.compile_s,
        loop=res.summary(),
        wall_s=time.perf_counter() - t_wall,
        warnings=plant.warnings(),
        height=get("height") if n else np.zeros((0, 2)),
    )


def plot_tilt(result: TiltResult, path: str | Path) -> Path:
    """Tilt angle (true / estimated / planned) per step and the true cup wrench per axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 3, figsize=(12, 9))
    ax = axes[0, 0]
    t = np.arange(len(result.true_tilt))
    ax.plot(t, np.degrees(result.true_tilt), label="true (plant)")
    ax.plot(t, np.degrees(result.est_tilt), "--", label="estimated")
    ax.plot(t, np.degrees(result.plan_tilt), ":", label="planned")
    ax.set_xlabel("step"), ax.set_ylabel("tilt (deg)"), ax.legend(), ax.grid(alpha=0.3)
    ax = axes[0, 1]
    ax.plot(t, np.degrees(result.est_tilt - result.true_tilt), label="estimation error")
    ax.plot(t, np.degrees(result.true_tilt - result.plan_tilt), label="execution error")
    ax.set_xlabel("step"), ax.set_ylabel("deg"), ax.legend(), ax.grid(alpha=0.3)
    ax = axes[0, 2]
    ax.plot(t, result.env_normal)
    ax.set_xlabel("step"), ax.set_ylabel("table normal force (N)"), ax.grid(alpha=0.3)
    names = ["f_x (N)", "f_y (N)", "f_z (N)", "τ_x (N·m)", "τ_y (N·m)", "τ_z (N·m)"]
    for i in range(6):
        ax = axes[1 + i // 3, i % 3]
        ax.plot(t, result.cup_wrench[:, i], label="true")
        ax.plot(t, result.pred_cup_wrench[:, i], "--", label="planned (control QP)")
        ax.set_xlabel("step"), ax.set_ylabel(names[i]), ax.grid(alpha=0.3)
        if i == 0:
            ax.legend()
    s = result.summary()
    fig.suptitle(f"{result.config.block} block, goal {s['goal_deg']:.0f}°: final {s['final_angle_deg']:.2f}°, "
                 f"max est. err {s['max_abs_estimation_error_deg']:.2f}°, seal lost: {s['seal_lost']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


WRENCH_LABELS = ("f_x (N)", "f_y (N)", "f_z (N)", "τ_x (N·m)", "τ_y (N·m)", "τ_z (N·m)")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path, title: str | None) -> Path:
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _stack(arrays) -> np.ndarray:
    """(n_runs, T) with runs of unequal length padded by NaN (a stopped run is shorter)."""
    n = max(len(a) for a in arrays)
    out = np.full((len(arrays), n), np.nan)
    for i, a in enumerate(arrays):
        out[i, :len(a)] = a
    return out


def plot_tilt_seeds(results, path: str | Path, title: str | None = None) -> Path:
    """The paper's Fig. 3 over several runs (e.g. sensor seeds) of one scenario.

    (a) mean over runs of the true (plant), estimated and desired (planned) tilt (deg) per
    control step, ± one standard deviation shaded; (b) mean estimation error
    (true − estimated) and execution error (true − desired) per step (deg), ± one std.
    ``results``: a sequence of :class:`TiltResult` (runs of unequal length are NaN-padded)."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    deg = np.degrees
    true = _stack([deg(r.true_tilt) for r in results])
    est = _stack([deg(r.est_tilt) for r in results])
    plan = _stack([deg(r.plan_tilt) for r in results])
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    t = np.arange(true.shape[1])

    def band(ax, y, label, style="-"):
        m, s = np.nanmean(y, 0), np.nanstd(y, 0)
        line, = ax.plot(t, m, style, label=label)
        ax.fill_between(t, m - s, m + s, color=line.get_color(), alpha=0.2)

    band(a, true, "actual (plant truth)")
    band(a, est, "state estimated", "--")
    band(a, plan, "desired", ":")
    a.set_xlabel("time step"), a.set_ylabel("tilt angle (deg)"), a.legend(), a.grid(alpha=0.3)
    a.set_title(f"(a) mean of {len(results)} runs (± 1 std)")
    band(b, true - est, "estimation error (actual − estimated)")
    band(b, true - plan, "execution error (actual − desired)", "--")
    b.axhline(0.0, color="k", lw=0.5)
    b.set_xlabel("time step"), b.set_ylabel("error (deg)"), b.legend(), b.grid(alpha=0.3)
    b.set_title("(b) errors")
    return _save(plt, fig, path, title)


def plot_wrench_conditions(results: dict, path: str | Path, title: str | None = None,
                           predicted: bool = False) -> Path:
    """The paper's Figs. 4 and 5: the cup wrench of several conditions, one subplot per axis.

    ``results``: {legend label: :class:`TiltResult`} (an open-loop run's ``.tilt`` works too).
    Plots the plant's true cup wrench on the object (at C', C' axes; N and N·m) per control
    step; ``predicted`` adds each run's planned wrench (control QP / offline plan) dashed."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for label, r in results.items():
        t = np.arange(len(r.cup_wrench))
        for i, ax in enumerate(axes.flat):
            line, = ax.plot(t, r.cup_wrench[:, i], label=label)
            if predicted and len(r.pred_cup_wrench):
                ax.plot(t, r.pred_cup_wrench[:, i], "--", color=line.get_color(), lw=0.8)
    for i, ax in enumerate(axes.flat):
        ax.set_xlabel("time step"), ax.set_ylabel(WRENCH_LABELS[i]), ax.grid(alpha=0.3)
    axes[-1, -1].legend(loc="lower right", fontsize=8)
    return _save(plt, fig, path, title)

"""The block-tilting experiment on the simulated plant: the imperative shell around the step.

This wires the pieces together exactly as hardware would be wired:

* the plant (:class:`cupjax.sim.MujocoPlant`) is reached **only** through the hardware
  protocols (robot pose feedback, wrist wrench, vacuum reading);
* the controller is the jitted :func:`cupjax.core.controller.step`, compiled once before the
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

import jax
import numpy as np
from tqdm import tqdm

from cupjax.experiments.config import (
    ControllerPolicy,
    TiltConfig,
    make_controller,
    make_scenario,
)
from cupjax.experiments.probe import probe_cup_scale
from cupjax.hw.loop import LoopConfig, SimClock, run_loop
from cupjax.hw.safety import SafetyLimits
from cupjax.sim import MujocoPlant
from cupjax.sim.render import PlantRenderer, VideoWriter, write_png

__all__ = ["TiltResult", "run_tilt", "TiltVideo", "plot_tilt", "plot_tilt_seeds", "plot_wrench_conditions"]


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
    step_ms: np.ndarray  # (T,) the jitted step alone, blocked until ready (ms): `cupjax bench`'s measure
    compile_s: float
    loop: dict
    wall_s: float
    warnings: dict = field(default_factory=dict)
    height: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (T, nβ) observer's (δ, ε[, ξ[, κ]]) (m, m/N)
    host_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (T,) the policy call minus the step (ms)
    cup_scale: float | None = None  # the scale probe's ŝ (–; None: no probe)

    def summary(self) -> dict:
        deg = np.degrees
        err = deg(np.abs(self.est_tilt - self.true_tilt)) if len(self.true_tilt) else np.array([np.nan])
        fails = int(np.sum((self.est_status != 1) | (self.ctl_status != 1)))
        f_cup = np.linalg.norm(self.cup_wrench[:, :3], axis=1) if len(self.cup_wrench) else np.array([np.nan])
        last = lambda a: float(deg(a[-1])) if len(a) else None  # noqa: E731 - a STOP at cycle 0 leaves none
        step_ms = self.step_ms if len(self.step_ms) else np.array([np.nan])
        return {
            "final_angle_deg": last(self.true_tilt),
            "estimated_final_angle_deg": last(self.est_tilt),
            "goal_deg": float(self.config.goal_deg),
            "max_abs_estimation_error_deg": float(np.max(err)),
            "seal_lost": bool(not np.all(self.sealed)),
            "steps": int(len(self.true_tilt)),
            "step_ms_median": float(np.median(step_ms)),
            "step_ms_p99": float(np.percentile(step_ms, 99)),
            # the host loop's own overhead, apart from the step: the policy's observation and host
            # copies (host_ms), and the whole cycle's compute (loop_ms: sensors, policy, safety, log)
            "host_ms_median": float(np.median(self.host_ms)) if len(self.host_ms) else None,
            "loop_ms_median": (self.loop.get("timing", {}).get("compute", {}) or {}).get("p50_ms"),
            "compile_s": float(self.compile_s),
            "peak_env_normal_force_N": float(np.max(self.env_normal)) if len(self.env_normal) else None,
            "peak_cup_force_N": float(np.max(f_cup)),
            "qp_failures": fails,
            "final_mode": str(self.loop.get("final_state")),
            "stop_reason": self.loop.get("stop_reason"),
            "wall_s": float(self.wall_s),
            "mujoco_warnings": int(sum(self.warnings.values())),
            # the height observer's last (table height δ, contact offset ε along the face normal)
            "height_estimate_mm": [float(x) * 1e3 for x in self.height[-1]] if len(self.height) else None,
            # the scale probe's identified elastic scale of the cup (–; None without --probe-mm)
            "cup_scale_estimate": self.cup_scale,
            "scenario": dataclasses.asdict(self.config),
        }


def run_tilt(cfg: TiltConfig, progress: bool = False, cup=None, on_cycle=None, ctl_weights=None) -> TiltResult:
    """Run one closed-loop tilt on the MuJoCo plant through the host loop (simulated clock).

    ``cup``: the controller's cup model (None: loaded from ``cfg.dataset``); ``ctl_weights``: the
    control QP's :class:`~cupjax.core.control.ControlWeights` (None: the defaults).

    ``on_cycle(k, plant)``: called after each loop cycle ``k`` (once the command is sent, before
    the plant advances) and once more (``k = -1``) after the last command has been executed —
    for observers of the plant such as :class:`TiltVideo`; it must not change the plant."""

    t_wall = time.perf_counter()
    sc = make_scenario(cfg)
    params = make_controller(cfg, sc, cup=cup, ctl_weights=ctl_weights)
    plant = MujocoPlant(sc)
    scale = None
    if cfg.probe_mm > 0:  # the scale probe, through the drivers, before the control loop
        probe = probe_cup_scale(plant.robot, plant.ft, params.task, params.cup, cfg.probe_mm * 1e-3,
                                lambda: plant.advance(sc.control_dt))
        params, scale = dataclasses.replace(params, cup=probe.cup), probe.scale
        robot0, w0, v0 = probe.robot, probe.wrench, plant.vacuum.read()
    else:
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

    def observe(k: int) -> None:
        tr = plant.truth()  # evaluation only: never reaches the policy
        trace["tilt"].append(tr.tilt)
        trace["wrench"].append(tr.cup_wrench)
        trace["fn"].append(tr.table_normal_force)
        trace["sealed"].append(tr.sealed)
        if on_cycle is not None:
            on_cycle(k, plant)

    bar = None
    if progress:

        bar = tqdm(total=n_cycles, desc="tilt", unit="step", leave=False)
    res = run_loop(
        plant.robot, plant.ft, policy, vacuum=plant.vacuum,
        config=LoopConfig(rate_hz=rate, cycles=n_cycles, limits=limits, warmup_cycles=1),
        clock=SimClock(), plant=plant, on_cycle=observe,
        progress=(lambda k: bar.update(1)) if bar is not None else None,
    )
    if bar is not None:
        bar.close()
    # one more period so the last command has been executed before the final reading
    plant.advance(sc.control_dt)
    observe(-1)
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
        host_ms=np.asarray(policy.host_ms),
        compile_s=policy.compile_s,
        loop=res.summary(),
        wall_s=time.perf_counter() - t_wall,
        warnings=plant.warnings(),
        height=get("height") if n else np.zeros((0, 2)),
        cup_scale=scale,
    )


class TiltVideo:
    """A :func:`run_tilt` hook that films the plant: ``run_tilt(cfg, on_cycle=TiltVideo("tilt.mp4"))``,
    then :meth:`close`.

    One frame per control cycle, so at the default ``fps`` (1 / control period: 10 frames/s for
    the 100 ms period) the video runs in real time; ``width`` × ``height`` pixels (even);
    frames by :class:`cupjax.sim.render.PlantRenderer` (offscreen MuJoCo, EGL when headless).
    ``poster``: a PNG of three frames side by side — the start, the middle and the end
    (default ``<video stem>_poster.png`` beside the video; ``False``: none)."""

    def __init__(self, path: str | Path, width: int = 640, height: int = 480, fps: float | None = None,
                 poster: str | Path | bool | None = None):
        self.path = Path(path)
        self.width, self.height, self.fps = int(width), int(height), fps
        self.poster = (self.path.with_name(self.path.stem + "_poster.png") if poster in (None, True)
                       else (Path(poster) if poster else None))
        self._renderer = self._writer = None
        self._keep: list = []  # every frame while the run lasts (for the poster's middle frame)
        self.frames = 0

    def __call__(self, k: int, plant) -> None:
        if self._renderer is None:
            self._renderer = PlantRenderer(plant, self.width, self.height)
            fps = self.fps if self.fps is not None else 1.0 / float(plant.scenario.control_dt)
            self._writer = VideoWriter(self.path, fps=fps)
        frame = self._renderer.frame()
        self._writer.append(frame)
        if self.poster is not None:
            self._keep.append(frame)
        self.frames += 1

    def close(self) -> dict:
        """Finish the file(s): ``{"video": path, "frames": n, "poster": path or None}``."""
        if self._writer is not None:
            self._writer.close()
            self._renderer.close()
            self._writer = self._renderer = None
        poster = None
        if self.poster is not None and self._keep:
            n = len(self._keep)
            poster = write_png(np.concatenate([self._keep[0], self._keep[n // 2], self._keep[-1]], axis=1), self.poster)
        self._keep = []
        return {"video": self.path, "frames": self.frames, "poster": poster}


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

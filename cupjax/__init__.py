"""cupjax — manipulation with suction cups using external contacts, in JAX.

Implements Cheng, Hou & Mason, "Manipulation with Suction Cups using External
Contacts": a locally linear 6D stiffness model of the cup (kNN + SPD fit), a
potential-energy state-estimation QP, a robust control QP, an open-loop
trajectory-optimization baseline, and a simulated MuJoCo/MJX plant — all as pure,
jit-compiled, vmap-able, differentiable functions on pytrees, with an imperative
shell (command line, drivers, files) around them.

SI units inside (m, rad, N, N·m); quaternions w-first; twists and wrenches ordered
(linear, angular).  See ``docs/conventions.md``.

The public surface is re-exported here lazily (importing ``cupjax`` does not import
MuJoCo or jaxopt until a name that needs them is used).
"""

from __future__ import annotations

import importlib
from typing import Any

from cupjax._jaxconfig import configure as _configure

_configure()

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS: dict[str, str] = {
    # geometry
    "Pose": "cupjax.spatial",
    # cup model
    "CupDataset": "cupjax.cup",
    "LocalLinearCup": "cupjax.cup",
    "GlobalLinearCup": "cupjax.cup",
    "LocalFit": "cupjax.cup",
    # estimation and control
    "Task": "cupjax.task",
    "load_task": "cupjax.task",
    "load_task_file": "cupjax.task",
    "box_task": "cupjax.task",
    "LinearCup": "cupjax.system",
    "QP": "cupjax.qp",
    "TiltPlan": "cupjax.plan",
    "plan_open_loop": "cupjax.baseline",
    "ControllerParams": "cupjax.controller",
    "Observation": "cupjax.controller",
    "Command": "cupjax.controller",
    "ReferenceController": "cupjax.reference",
    # seal constraints
    "BoxSeal": "cupjax.seal",
    "RingSeal": "cupjax.seal",
    # simulated plant
    "Scenario": "cupjax.sim.scene",
    "MujocoPlant": "cupjax.sim.plant",
    # replay of recorded runs
    "HardwareRun": "cupjax.replay",
    "load_bag_run": "cupjax.replay",
    "load_log_run": "cupjax.replay",
    "replay_run": "cupjax.replay",
    # hardware shell
    "run_loop": "cupjax.hw.loop",
    "PolicyOutput": "cupjax.hw.loop",
    "LoopConfig": "cupjax.hw.loop",
    "SafetyLimits": "cupjax.hw.safety",
    "EGMRobot": "cupjax.hw.egm",
    "NetFT": "cupjax.hw.netft",
    "LoopbackRig": "cupjax.hw.fakes",
    "TaskFrameRobot": "cupjax.hw.frames",
    "make_tilt_policy": "cupjax.hw.tilt",
    # closed-loop episodes, sweeps, calibration
    "rollout_batch": "cupjax.rollout",
    "make_episode": "cupjax.rollout",
    "episode_scenario": "cupjax.rollout",
    "main_job_scenario": "cupjax.rollout",
    "run_sweep": "cupjax.sweep",
    "calibrate_scenario": "cupjax.calibrate",
    "fit_cup_model": "cupjax.calibrate",
}

__all__ = sorted(_EXPORTS) + ["spatial", "__version__"]


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        if name in {"spatial", "cup", "seal", "contacts", "system", "qp", "estimate", "control",
                    "controller", "plan", "baseline", "calibrate", "checkpoint", "sim", "hw", "bags"}:
            return importlib.import_module(f"cupjax.{name}")
        raise AttributeError(f"module 'cupjax' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__

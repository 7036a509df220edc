"""cupjax — manipulation with suction cups using external contacts, in JAX.

Implements Cheng, Hou & Mason, "Manipulation with Suction Cups using External
Contacts": a locally linear 6D stiffness model of the cup (kNN + SPD fit), a
potential-energy state-estimation QP, a robust control QP, an open-loop
trajectory-optimization baseline, and a simulated MuJoCo/MJX plant — all as pure,
jit-compiled, vmap-able, differentiable functions on pytrees, with an imperative
shell (command line, drivers, files) around them.

SI units inside (m, rad, N, N·m); quaternions w-first; twists and wrenches ordered
(linear, angular).  See ``docs/conventions.md``; the layers are in ``docs/architecture.md``.

Importing cupjax changes no global state.  Call :func:`configure` (float64, compile cache)
before the first computation, as the command line and the tests do.
"""

from cupjax import paths, types
from cupjax._version import __version__
from cupjax.config import configure, low_latency_cpu
from cupjax.core import (
    contacts,
    control,
    controller,
    cup,
    estimate,
    plan,
    qp,
    seal,
    spatial,
    system,
    task,
)
from cupjax.core.controller import Command, ControllerParams, Observation
from cupjax.core.cup import CupDataset, GlobalLinearCup, LocalFit, LocalLinearCup
from cupjax.core.modes import Mode
from cupjax.core.plan import TiltPlan
from cupjax.core.qp import QP, Status, parse_backend
from cupjax.core.seal import BoxSeal, RingSeal
from cupjax.core.spatial import Pose
from cupjax.core.system import LinearCup
from cupjax.core.task import Task, box_task, load_task, load_task_file
from cupjax.experiments.baseline import plan_open_loop
from cupjax.experiments.calibrate import calibrate_scenario, fit_cup_model
from cupjax.experiments.config import TiltConfig, load_cup_model
from cupjax.experiments.live import make_tilt_policy
from cupjax.experiments.reference import ReferenceController
from cupjax.experiments.replay import (
    HardwareRun,
    load_bag_run,
    load_log_run,
    replay_run,
)
from cupjax.experiments.rollout import (
    episode_scenario,
    main_job_scenario,
    make_episode,
    rollout_batch,
)
from cupjax.experiments.sweep import run_sweep
from cupjax.experiments.tilt import TiltResult, run_tilt
from cupjax.hw.egm import EGMRobot
from cupjax.hw.frames import TaskFrameRobot
from cupjax.hw.loop import LoopConfig, run_loop
from cupjax.hw.netft import NetFT
from cupjax.hw.safety import SafetyLimits
from cupjax.hw.testing import LoopbackRig
from cupjax.io.datasets import (
    load_dataset,
    read_calibration_bags,
    read_dataset,
    read_paper_json,
    save_dataset,
)
from cupjax.sim.plant import MujocoPlant
from cupjax.sim.scene import Scenario
from cupjax.types import PolicyOutput

__all__ = [
    "__version__",
    "configure",
    "low_latency_cpu",
    # modules of the core, and the shared types and paths
    "contacts", "control", "controller", "cup", "estimate", "plan", "qp", "seal", "spatial", "system", "task",
    "paths", "types",
    # geometry
    "Pose",
    # cup model and its files
    "CupDataset", "LocalLinearCup", "GlobalLinearCup", "LocalFit",
    "read_dataset", "load_dataset", "save_dataset", "read_paper_json", "read_calibration_bags",
    # estimation and control
    "Task", "load_task", "load_task_file", "box_task", "LinearCup", "QP", "Status", "parse_backend", "TiltPlan",
    "ControllerParams", "Observation", "Command", "Mode",
    # seal constraints
    "BoxSeal", "RingSeal",
    # simulated plant
    "Scenario", "MujocoPlant",
    # experiments
    "TiltConfig", "TiltResult", "run_tilt", "load_cup_model", "plan_open_loop", "ReferenceController",
    "HardwareRun", "load_bag_run", "load_log_run", "replay_run",
    "rollout_batch", "make_episode", "episode_scenario", "main_job_scenario", "run_sweep",
    "calibrate_scenario", "fit_cup_model", "make_tilt_policy",
    # hardware shell
    "run_loop", "PolicyOutput", "LoopConfig", "SafetyLimits", "EGMRobot", "NetFT", "LoopbackRig", "TaskFrameRobot",
]

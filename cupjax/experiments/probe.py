"""The scale probe through the drivers: press and release the cup along its axis before the
task, the object at rest, and identify the cup's elastic scale (``cupjax.core.cup_scale``).

``probe_cup_scale(robot, ft, task, cup, depth, wait)`` commands the hand to its start pose
offset by ``depth × PROBE_PROFILE`` along the cup axis, one offset per control period
(``wait()`` lets one period pass: the plant's ``advance`` in simulation, the clock on
hardware), reads the robot's pose and the wrist wrench after each (the controller's inputs
only), and returns :class:`ProbeResult` with ŝ and the cup model to control with
(:class:`~cupjax.core.cup_scale.ScaledCup`). The hand ends where it started.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core import cup_scale as CS
from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.task import Task

__all__ = ["ProbeResult", "probe_cup_scale"]


class ProbeResult(NamedTuple):
    """scale (–): ŝ; rms (m): the axial mismatch per probe step at ŝ's grid point; X (n, 6)
    (m, rad) and W (n, 6) (N, N·m, C axes): the probe's deformations and wrenches; cup: the
    scaled cup model (``ScaledCup(nominal, ŝ, pull)``); robot, wrench: the last readings
    (a driver answers each sample once: they are the task's first)."""

    scale: float
    rms: float
    X: np.ndarray
    W: np.ndarray
    cup: Any
    robot: Any
    wrench: Any


def probe_cup_scale(robot, ft, task: Task, cup: Any, depth: float, wait: Callable[[], None],
                    pull: float = CS.NOMINAL_PULL) -> ProbeResult:
    """Run the probe (``depth`` m, > 0) and identify the scale; see the module docstring.
    ``robot.read()`` → RobotState (``pose_p`` m, ``pose_q`` w-first), ``robot.command(p, q)``,
    ``ft.read()`` → WrenchSample (flange wrench, N and N·m); ``pull``: the cup's suction pull (N).
    Raises ``RuntimeError`` when a driver gives no reading or refuses a command."""
    offsets = np.asarray(CS.probe_offsets(depth))
    r0 = robot.read()
    if r0 is None:
        raise RuntimeError("probe: the robot gave no pose reading")
    p0, q0 = np.asarray(r0.pose_p, float), np.asarray(r0.pose_q, float)
    axis = np.asarray(sp.quat_to_matrix(jnp.asarray(q0)))[:, 2]
    g_o = task.initial_object_pose()
    Xs, Ws = [], []
    for off in offsets:
        if robot.command(p0 + axis * off, q0) is False:
            raise RuntimeError("probe: the robot refused a command")
        wait()
        r, w = robot.read(), ft.read()
        if r is None or w is None:
            raise RuntimeError("probe: a driver gave no reading")
        g_h = sp.pose_from_quat(jnp.asarray(r.pose_p, float), jnp.asarray(r.pose_q, float))
        Xs.append(np.asarray(S.deformation(task, g_o, g_h)))
        Ws.append(np.asarray(S.flange_to_cup_wrench(task, jnp.asarray(w.wrench, float))))
    X, W = np.array(Xs), np.array(Ws)
    s, rms = jax.jit(CS.identify_scale)(cup, X, W, pull)
    s = float(s)
    return ProbeResult(s, float(rms), X, W, CS.ScaledCup(cup, jnp.asarray(s), jnp.asarray(float(pull))), r, w)

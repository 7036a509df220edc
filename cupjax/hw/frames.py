"""The robot base frame ↔ task frame edge of the hardware shell.

The controller (``cupjax.core.controller``) works in the **task frame** of
``docs/conventions.md``: z up, the table top at z = 0, the block initially centred
above the origin.  A robot reports and accepts flange poses in its **base frame**.
The paper's set-up (and ``cupjax.core.task.TaskFile.origin``) has the two frames
axis-aligned, the task origin at ``origin`` (m) in the base frame::

    p_base = origin + p_task        q_base = q_task        (w-first, same axes)

:class:`TaskFrameRobot` wraps any :class:`~cupjax.types.Robot` so that
everything above it (the loop, its workspace box, the policy, the run log) sees the
task frame; ``origin = 0`` is the identity (the MuJoCo plant's world *is* the task frame).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from cupjax.types import Robot, RobotState

__all__ = ["TaskFrameRobot", "parse_origin_mm"]


class TaskFrameRobot:
    """A :class:`Robot` seen in the task frame: ``read`` subtracts ``origin`` (m, base
    frame) from the reported flange position, ``command`` adds it back.  Orientations
    pass unchanged (the frames are axis-aligned).  ``counters`` / ``stop`` and other
    attributes are the wrapped robot's."""

    def __init__(self, inner: Robot, origin) -> None:
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"task origin must be 3 finite numbers (m, robot base frame), got {origin!r}")
        self.inner = inner
        self.origin = o

    def read(self) -> RobotState | None:
        s = self.inner.read()
        if s is None:
            return None
        return replace(s, pose_p=np.asarray(s.pose_p, dtype=np.float64) - self.origin)

    def command(self, pose_p, pose_q) -> bool:
        return self.inner.command(np.asarray(pose_p, dtype=np.float64) + self.origin, pose_q)

    def stop(self) -> None:
        self.inner.stop()

    def __getattr__(self, name):  # counters, close, local_port, ...
        return getattr(self.inner, name)


def parse_origin_mm(text: str) -> np.ndarray:
    """``"X,Y,Z"`` (mm, robot base frame) → (3,) m.  ValueError naming the problem."""
    parts = [t for t in str(text).replace(" ", "").split(",")]
    try:
        v = [float(t) for t in parts]
    except ValueError:
        raise ValueError(f"--task-origin-mm must be three numbers X,Y,Z in mm, got {text!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"--task-origin-mm must be three finite numbers X,Y,Z in mm, got {text!r}")
    if max(abs(x) for x in v) > 5000.0:
        raise ValueError(f"--task-origin-mm {text!r} is more than 5 m from the robot base: not a plausible "
                         "position in mm")
    return np.asarray(v) * 1e-3

"""Motion plans as per-step goals.

:class:`TiltPlan`: tilt the object about its pivot edge (``system.pivot_axis``)
from 0 to ``goal`` (rad).  The angle profile ramps up over ``ramp_steps`` steps to
a constant ``rate`` (rad/step; the paper's runs: about 1°/step), then ramps down
symmetrically to land exactly on the goal (a trapezoidal rate profile, so the
angle is C¹).  The goal for step t is object motion only: the rotation increment
about the pivot axis, ``v_goal = clip(θ_plan(t+1) − θ̂(t), ±max_step)`` — it uses the
**estimated** angle θ̂(t), which closes the loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.spatial import Pose
from cupjax.core.task import Task

__all__ = ["TiltPlan", "tilt_goal"]


@dataclass(frozen=True)
class TiltPlan:
    """angles: (T,) planned tilt (rad) per step, angles[0] = 0; max_step: |v_goal| cap (rad/step)."""

    angles: jnp.ndarray
    max_step: jnp.ndarray

    @staticmethod
    def make(goal_deg: float = 60.0, rate_deg: float = 1.0, ramp_steps: int = 5,
             max_step_deg: float = 2.0) -> TiltPlan:
        """Trapezoidal-rate plan from 0 to ``goal_deg`` (deg) at ``rate_deg`` (deg/step)."""
        if not (rate_deg > 0 and np.isfinite(goal_deg) and ramp_steps >= 0 and max_step_deg > 0):
            raise ValueError(f"TiltPlan: need rate_deg > 0, finite goal, ramp_steps ≥ 0, max_step_deg > 0; got "
                             f"{rate_deg}, {goal_deg}, {ramp_steps}, {max_step_deg}")
        goal = abs(goal_deg)
        r = ramp_steps
        # rates: ramp up over r steps, cruise, ramp down over r steps; scale to hit the goal
        n_cruise = max(0, int(np.ceil(goal / rate_deg)) - r)
        up = rate_deg * (np.arange(1, r + 1) / (r + 1))
        rates = np.concatenate([up, np.full(n_cruise, rate_deg), up[::-1]])
        rates *= goal / rates.sum() if rates.sum() > 0 else 0.0
        angles = np.concatenate([[0.0], np.cumsum(rates)]) * np.sign(goal_deg if goal_deg else 1.0)
        return TiltPlan(jnp.asarray(np.deg2rad(angles)), jnp.asarray(np.deg2rad(max_step_deg)))

    @staticmethod
    def from_trajectory(task: Task, traj_q: ArrayLike, max_step_deg: float = 2.0) -> TiltPlan:
        """Plan from a task file's object orientations (T, 4) (w-first): tilt about the pivot axis."""

        R = sp.quat_to_matrix(jnp.asarray(traj_q))
        ang = jax.vmap(lambda r: S.tilt_angle(task, Pose(r, jnp.zeros(3))))(R)
        return TiltPlan(ang - ang[0], jnp.asarray(np.deg2rad(max_step_deg)))

    @property
    def n_steps(self) -> int:
        return int(self.angles.shape[0]) - 1

    @property
    def goal(self) -> jnp.ndarray:
        return self.angles[-1]

    def angle(self, t: ArrayLike) -> jnp.ndarray:
        """Planned angle (rad) at step t (clamped to the last one)."""
        t = jnp.clip(jnp.asarray(t), 0, self.angles.shape[0] - 1)
        return self.angles[t]


jax.tree_util.register_dataclass(TiltPlan, data_fields=["angles", "max_step"], meta_fields=[])


def tilt_goal(plan: TiltPlan, task: Task, t: ArrayLike, g_o_est: Pose, R0: ArrayLike=None) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """``(S_v (1, 12), v_goal (1,), θ̂)``: the rotation about the pivot axis (world) that
    takes the estimated angle θ̂(t) to the planned θ(t + 1), clipped to ±max_step (rad)."""
    R0 = jnp.eye(3) if R0 is None else R0
    axis = R0 @ S.pivot_axis(task)
    th = S.tilt_angle(task, g_o_est, R0)
    dv = jnp.clip(plan.angle(jnp.asarray(t) + 1) - th, -plan.max_step, plan.max_step)
    S_v = jnp.zeros((1, 12)).at[0, 3:6].set(axis)
    return S_v, dv[None], th

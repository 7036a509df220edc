"""The simulated plant on MJX: batched (vmap), jit-compiled and differentiable.

Same scene (``scene.build_model``), same per-step kernel (``kernel.substep``: hand lag,
ground-truth cup, damping, seal) as the C-engine :class:`~cupjax.sim.plant.MujocoPlant`,
so both engines integrate one definition.  The rollout is a pure function::

    traj = mjx_rollout(model, scen, commands)

* ``model`` — :class:`MjxModel` from :func:`make_mjx_model` (built once, outside jit):
  the ``mjx.Model`` and static step counts.
* ``scen``  — :class:`ScenarioArrays` from :func:`scenario_arrays`: the scenario values
  that may vary, all traced arrays (table offset, friction, the true cup and seal, the
  contact frame, hand lag, start poses), so ``vmap``/``jvp`` run over them.
* ``commands`` — :class:`Commands`: flange targets per control step, ``p`` (T, 3) m and
  ``R`` (T, 3, 3).  Each target is held for one control period (``model.substeps``
  physics steps), exactly as the C plant holds the last ``robot.command``.

Returns a :class:`Trajectory` sampled at the end of every control period.

Differentiation: MJX's constraint solver iterates in a ``while_loop``, which JAX can
differentiate in **forward mode** only; use ``jax.jvp`` / ``jax.jacfwd`` with respect to
the (few) scenario parameters (``jax.grad`` raises).  One Newton iteration (which MJX
runs without the loop) was tried for reverse mode and gives wrong dynamics here.

Elliptic friction cones (the main job's sticky contact) are supported by MJX as they are
(same MJCF options, ``opt.cone``, ``opt.impratio``, per-geom solimp).  Their line search
takes ``sqrt(|u_T|²)`` of every contact's tangential row, which is exactly 0 on contacts
that are idle (the block's box–plane contacts not touching): the forward derivative of
``sqrt`` there is ∞ · 0 = NaN and poisons every tangent.  The rollouts therefore trace MJX's
solver with a ``sqrt`` whose derivative is 0 at 0 (values unchanged; the tangent it multiplies
is 0 there anyway), scoped by :func:`differentiable_solver`: nothing is patched on import.

Speed under ``vmap``: MJX runs its line search as a ``scan`` of ``ls_iterations`` steps
whose early exit is a ``lax.cond``; batched, the cond becomes a select and every scenario
pays all 20 iterations on every Newton iteration, although on this scene 99 % of the line
searches need none (measured on scripted 60° tilts; Newton needs 1 iteration on 97–99 %
of the steps, at most 5).  :func:`differentiable_solver` also replaces that loop by a
``while_loop`` with the same cap (``_while_loop_early``): identical values (C vs MJX unchanged to 1e-12°),
and a batch stops once all its members are done.  The caps themselves stay the C plant's:
on this stiff sticky contact some line searches need 12–20 iterations, and a cap of 8
made the scripted tilt diverge.  :class:`MjxSolver` overrides them explicitly.
"""

from __future__ import annotations

import contextlib
import io
import sys
import types
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cupjax.core import spatial
from cupjax.sim import kernel
from cupjax.sim.scene import Scenario, build_model

# mujoco.mjx prints on stdout when first imported that its optional GPU backend (warp) is
# missing; stdout carries results (``cupjax tilt --json``), so that report is dropped and
# anything else it prints goes to stderr
_import_report = io.StringIO()
with contextlib.redirect_stdout(_import_report):
    from mujoco import mjx
    from mujoco.mjx._src import (
        solver,  # the module patched (scoped) by differentiable_solver
    )
_rest = [ln for ln in _import_report.getvalue().splitlines() if not ln.startswith(("Failed to import warp",
                                                                                   "Failed to import mujoco_warp"))]
if _rest:
    print("\n".join(_rest), file=sys.stderr)
del _import_report, _rest

__all__ = ["MjxModel", "MjxSolver", "ScenarioArrays", "Commands", "Trajectory", "make_mjx_model", "scenario_arrays",
           "mjx_rollout", "commands_from_poses", "physics_step", "forward", "differentiable_solver"]


@dataclass(frozen=True)
class MjxModel:
    """The mjx.Model plus static sizes: substeps per control period, settle steps, ids."""

    m: object
    substeps: int
    settle_steps: int
    table_gid: int
    block_gid: int
    block_bid: int


jax.tree_util.register_dataclass(MjxModel, data_fields=["m"],
                                 meta_fields=["substeps", "settle_steps", "table_gid", "block_gid", "block_bid"])


@dataclass(frozen=True)
class ScenarioArrays:
    """Traced scenario values (SI): table_offset (m), friction (–), kernel (true cup, seal,
    contact frame, hand lag), block_qpos0 (7,) at the nominal table (offset added inside),
    hand_p0 (3,), hand_R0 (3, 3): start flange pose."""

    table_offset: jnp.ndarray
    friction: jnp.ndarray
    kernel: kernel.KernelParams
    block_qpos0: jnp.ndarray
    hand_p0: jnp.ndarray
    hand_R0: jnp.ndarray


jax.tree_util.register_dataclass(ScenarioArrays, data_fields=["table_offset", "friction", "kernel", "block_qpos0",
                                                              "hand_p0", "hand_R0"], meta_fields=[])


class Commands(NamedTuple):
    """Flange pose targets per control step: p (T, 3) m, R (T, 3, 3)."""

    p: jnp.ndarray
    R: jnp.ndarray


class Trajectory(NamedTuple):
    """State at the end of each control period (T leading axis), SI.

    block_qpos (T, 7); tilt (T,) rad about +y; hand_p (T, 3), hand_R (T, 3, 3) actual flange;
    X (T, 6) true cup deformation; cup_wrench (T, 6) on the object at C' (C' axes);
    flange_wrench (T, 6) noise-free sensor quantity; sealed (T,) 1/0;
    min_margin (T,) smallest true seal margin (N) within the period;
    block_speed (T,) m/s at the period's end (quasi-static check).
    """

    block_qpos: jnp.ndarray
    tilt: jnp.ndarray
    hand_p: jnp.ndarray
    hand_R: jnp.ndarray
    X: jnp.ndarray
    cup_wrench: jnp.ndarray
    flange_wrench: jnp.ndarray
    sealed: jnp.ndarray
    min_margin: jnp.ndarray
    block_speed: jnp.ndarray


@jax.custom_jvp
def _sqrt0(x):
    """``sqrt`` with derivative 0 at x = 0 (instead of ∞), for MJX's elliptic-cone solver."""
    return jnp.sqrt(x)


@_sqrt0.defjvp
def _sqrt0_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = jnp.sqrt(x)
    pos = x > 0
    return y, jnp.where(pos, 0.5 / jnp.where(pos, y, 1.0), 0.0) * dx


class _JnpSqrt0(types.ModuleType):
    """``jax.numpy`` with :func:`_sqrt0` as ``sqrt`` (everything else delegated)."""

    sqrt = staticmethod(_sqrt0)

    def __getattr__(self, name):
        return getattr(jnp, name)


_JNP_SQRT0 = _JnpSqrt0("jax.numpy (cupjax: sqrt with derivative 0 at 0)")


@dataclass(frozen=True)
class MjxSolver:
    """MJX constraint-solver settings (MuJoCo ``<option>``): Newton ``iterations`` (count),
    line-search ``ls_iterations`` (count) and ``tolerance`` (–).  ``None`` fields keep the
    scene's (``scene.build_model``: 50, 20, 1e-10 — the C plant's).

    Under ``vmap`` MJX's line search runs all ``ls_iterations`` for every scenario (its
    early exit is a ``lax.cond``, which becomes a select), so the cap costs time on every
    solver iteration; it must not bind, though: with this scene's stiff sticky contact a
    cap of 8 line-search iterations makes the scripted 60° tilt diverge (docs/sweeps.md)."""

    iterations: int | None = None
    ls_iterations: int | None = None
    tolerance: float | None = None

    def apply(self, mm) -> None:
        """Set the given fields on a ``mujoco.MjModel``'s ``opt`` (in place)."""
        for k in ("iterations", "ls_iterations", "tolerance"):
            v = getattr(self, k)
            if v is None:
                continue
            if (k != "tolerance" and int(v) < 1) or (k == "tolerance" and not float(v) > 0):
                raise ValueError(f"MjxSolver.{k} must be positive, got {v}")
            setattr(mm.opt, k, int(v) if k != "tolerance" else float(v))


def _while_loop_early(cond_fun, body_fun, init_val, max_iter):
    """MJX's ``solver._while_loop_scan`` (at most ``max_iter`` bodies while ``cond_fun``
    holds) as a ``while_loop``: the same values, but under ``vmap`` it stops once every
    batch member is done instead of running all ``max_iter`` bodies as selects.  Forward
    mode differentiates it; reverse mode (the reason MJX uses a scan) is out anyway: the
    Newton loop around it is a ``while_loop``."""
    def cond(v):
        return (v[1] < max_iter) & cond_fun(v[0])

    def body(v):
        return body_fun(v[0]), v[1] + 1

    return jax.lax.while_loop(cond, body, (init_val, jnp.asarray(0, jnp.int32)))[0]


@contextlib.contextmanager
def differentiable_solver() -> Iterator[None]:
    """Within this block, MJX's solver module (``mujoco.mjx._src.solver``) traces with
    :func:`_sqrt0` as its ``sqrt`` (forward values unchanged; the derivative at an exact 0,
    idle elliptic contacts, goes from NaN to 0) and :func:`_while_loop_early` as its line
    search loop (same values; a batch stops once all its members are done).  Both are read
    when MJX's solver is *traced*, so the block wraps the traced calls (:func:`physics_step`,
    :func:`forward`); on exit the module's own functions are back, for every other user of
    MJX in the process.  Not thread-safe while tracing (docs/plant.md, the upstream note)."""
    saved = solver.jp, solver._while_loop_scan
    solver.jp, solver._while_loop_scan = _JNP_SQRT0, _while_loop_early
    try:
        yield
    finally:
        solver.jp, solver._while_loop_scan = saved


def forward(m, d):
    """``mjx.forward`` under :func:`differentiable_solver`."""
    with differentiable_solver():
        return mjx.forward(m, d)


def make_mjx_model(sc: Scenario, settle: float = 0.3, solver: MjxSolver | None = None) -> MjxModel:
    """Build the MJX model of a scenario's scene (outside jit).  ``settle`` (s) as in MujocoPlant;
    ``solver``: :class:`MjxSolver` overrides of the scene's solver settings (None: the C plant's).

    The contact model (friction cone, impratio, solimp) is the scenario's; MJX supports
    both cones.  The rollouts trace MJX's solver under :func:`differentiable_solver` (module doc)."""

    mm = build_model(sc)
    if solver is not None:
        solver.apply(mm)
    m = mjx.put_model(mm, impl="jax")
    return MjxModel(m=m, substeps=sc.substeps, settle_steps=int(round(settle / sc.physics_dt)),
                    table_gid=mm.geom("table").id, block_gid=mm.geom("block").id, block_bid=mm.body("block").id)


def scenario_arrays(sc: Scenario) -> ScenarioArrays:
    """The traced part of a scenario (its true values)."""
    ph, qh = sc.start_hand_pose()
    q0 = sc.true_block_start()
    q0[2] -= sc.table_offset
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return ScenarioArrays(table_offset=f(sc.table_offset), friction=f(sc.friction), kernel=kernel.kernel_params(sc),
                          block_qpos0=f(q0), hand_p0=f(ph), hand_R0=f(spatial.quat_to_matrix(qh)))


def commands_from_poses(p, q) -> Commands:
    """Commands from flange positions (T, 3) m and w-first quaternions (T, 4)."""
    return Commands(jnp.asarray(p, jnp.float64), spatial.quat_to_matrix(jnp.asarray(q, jnp.float64)))


def physics_step(model: MjxModel, m, kp, carry, target):
    """One physics step (``model`` static sizes, ``m`` the traced mjx.Model, ``kp`` the kernel's
    parameters): the hand lag, cup and seal of ``kernel.substep`` towards the flange target
    ``target = (p (3,) m, R (3, 3))``, then ``mjx.step`` under :func:`differentiable_solver`.
    ``carry = (mjx.Data, hand p (3,), hand R (3, 3), sealed 1/0)``; returns ``(carry, coupling)``."""
    d, p_h, R_h, sealed = carry
    p_t, R_t = target
    p2, R2, q2, c = kernel.substep(kp, p_h, R_h, p_t, R_t, d.qpos[:7], d.qvel[:6], sealed)
    xfrc = d.xfrc_applied.at[model.block_bid].set(c.xfrc)
    d = d.replace(mocap_pos=p2[None], mocap_quat=q2[None], xfrc_applied=xfrc)
    with differentiable_solver():
        d = mjx.step(m, d)
    return (d, p2, R2, c.sealed), c


def mjx_rollout(model: MjxModel, scen: ScenarioArrays, commands: Commands) -> Trajectory:
    """Roll the plant out under ``commands`` (pure; jit/vmap/jvp-able).  See the module doc."""

    m = model.m
    m = m.replace(
        geom_pos=m.geom_pos.at[model.table_gid, 2].set(scen.table_offset),
        geom_friction=m.geom_friction.at[:, 0].set(scen.friction),
    )
    kp = scen.kernel
    qpos0 = scen.block_qpos0.at[2].add(scen.table_offset)
    d = mjx.make_data(m, impl="jax")
    d = d.replace(qpos=qpos0.astype(d.qpos.dtype),
                  mocap_pos=scen.hand_p0[None].astype(d.mocap_pos.dtype),
                  mocap_quat=spatial.matrix_to_quat(scen.hand_R0)[None].astype(d.mocap_quat.dtype))
    d = forward(m, d)
    # one step outside the scan fixes every carried dtype (MJX contact ids can change dtype)
    carry = (d, scen.hand_p0, scen.hand_R0, jnp.asarray(1.0, jnp.float64))
    carry, _ = physics_step(model, m, kp, carry, (scen.hand_p0, scen.hand_R0))

    def settle_body(carry, _):
        carry, _ = physics_step(model, m, kp, carry, (scen.hand_p0, scen.hand_R0))
        return carry, None

    carry, _ = jax.lax.scan(settle_body, carry, None, length=model.settle_steps - 1)

    def period(carry, target):
        def sub(carry, _):
            carry, c = physics_step(model, m, kp, carry, target)
            return carry, c.margin

        carry, margins = jax.lax.scan(sub, carry, None, length=model.substeps)
        d, p_h, R_h, sealed = carry
        # evaluate the coupling at the period's end state (what the C plant's truth() reports)
        R_o = spatial.quat_to_matrix(d.qpos[3:7])
        c = kernel.coupling(kp, p_h, R_h, jnp.zeros(3), jnp.zeros(3), d.qpos[:3], R_o, d.qvel[:3],
                            R_o @ d.qvel[3:6], sealed)
        out = Trajectory(
            block_qpos=d.qpos[:7], tilt=kernel.tilt_angle(R_o), hand_p=p_h, hand_R=R_h, X=c.X, cup_wrench=c.lam,
            flange_wrench=c.flange, sealed=sealed, min_margin=jnp.min(margins),
            block_speed=jnp.linalg.norm(d.qvel[:3]),
        )
        return carry, out

    _, traj = jax.lax.scan(period, carry, (commands.p, commands.R))
    return traj

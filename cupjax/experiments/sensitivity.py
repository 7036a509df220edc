"""Derivatives of closed-loop outcomes w.r.t. scenario parameters, by forward-mode autodiff.

``sensitivities(params, episode, x0)`` returns the Jacobian of

* the final true tilt angle (rad), and
* the peak cup contact force ``max_t |f_c|`` (N) and the peak table normal force (N),

w.r.t. the scenario parameters ``rollout.SWEPT`` (table offset (m), pad (m), mass
scale, stiffness scale, friction) at ``x0``, through the whole closed loop (MJX plant
and controller QPs), by ``jax.jacfwd`` (the MJX solver's ``while_loop`` allows forward
mode only), and checks each column against central finite differences of the same
rollout at two scales of steps.  Noise is off.

* ``FD_STEPS`` (10 µm, 5 µm, 0.1 %, 0.1 %, 0.2 %): local differences — they check the
  derivative itself (on the main job's plant they agree with ``jacfwd`` to ~1e-6
  relative, docs/sweeps.md).
* ``COARSE_STEPS`` (0.1 mm, 0.5 mm, 1 %, 1 %, 2 %): differences over the scale of the
  swept errors — where these disagree with the derivative the closed loop is not smooth
  at that scale: a seal break (a latched 0/1 switch), a contact appearing or vanishing,
  a QP active-set change or a plan step taken or held (HOLD) lies within the step, so
  the local derivative does not predict the outcome there.

``agree`` / ``agree_coarse`` flag each entry (relative difference ≤ ``rtol`` or both
below ``atol``).

The controller's QP backend must be forward-differentiable: the dense interior point
(``backend="interior"``, fixed iteration count) is; jaxopt's BoxOSQP uses implicit
differentiation through a custom VJP, which forward mode cannot enter.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.experiments.rollout import SWEPT, episode_jit, episode_scenario, rollout

__all__ = ["outcomes", "sensitivities", "OUTCOMES", "FD_STEPS", "COARSE_STEPS"]

OUTCOMES = ("final_tilt", "peak_cup_force", "peak_table_normal")
#: local central-difference steps per parameter (SI): 10 µm, 5 µm, 0.1 %, 0.1 %, 0.2 %
FD_STEPS = dict(table_offset=1e-5, pad=5e-6, mass_scale=1e-3, stiffness_scale=1e-3, friction=2e-3)
#: coarse steps (SI), the scale of the swept errors: 0.1 mm, 0.5 mm, 1 %, 1 %, 2 %
COARSE_STEPS = dict(table_offset=1e-4, pad=5e-4, mass_scale=0.01, stiffness_scale=0.01, friction=0.02)


def outcomes(params, episode, x, seed: int = 0):
    """(final tilt (rad), peak |f_c| (N), peak table normal (N)) of one noise-free episode
    at scenario vector x (5,) ordered as ``rollout.SWEPT``."""


    es = episode_scenario(*(x[i] for i in range(len(SWEPT))), seed=seed)
    tr = rollout(params, episode, es, noise=False)
    return jnp.stack([tr.tilt[-1], jnp.max(tr.peak_cup_force), jnp.max(tr.table_normal)])


def sensitivities(params, episode, x0=None, rtol: float = 0.05, atol=(1e-2, 1e-1, 1e-1), steps=None,
                  coarse_steps=None) -> dict:
    """Forward-mode Jacobian (3 outcomes × 5 parameters, SI) vs central differences at the
    local ``steps`` (default :data:`FD_STEPS`) and the ``coarse_steps`` (default
    :data:`COARSE_STEPS`; ``False``: skip them).

    Returns ``dict(x0, jacobian, finite_difference, rel_diff, agree, values,
    seconds_jacobian, seconds_fd)`` plus ``steps`` and, unless skipped,
    ``finite_difference_coarse``, ``rel_diff_coarse``, ``agree_coarse``, ``coarse_steps``;
    ``atol`` per outcome (rad/unit, N/unit)."""


    x0 = np.array([0.0, 0.0, 1.0, 1.0, 1.0]) if x0 is None else np.asarray(x0, float)
    steps = {**FD_STEPS, **(steps or {})}
    f = episode_jit(episode, lambda x: outcomes(params, episode, x))
    J_fn = episode_jit(episode, jax.jacfwd(lambda x: outcomes(params, episode, x)))
    t0 = time.perf_counter()
    J = np.asarray(J_fn(jnp.asarray(x0)))
    tj = time.perf_counter() - t0
    t0 = time.perf_counter()
    v0 = np.asarray(f(jnp.asarray(x0)))

    def central(st):
        fd = np.zeros_like(J)
        for i, k in enumerate(SWEPT):
            h = st[k]
            e = np.zeros(len(SWEPT))
            e[i] = h
            lo = x0 - e
            if k == "pad" and lo[i] < 0:  # pad ≥ 0: one-sided at the boundary
                fd[:, i] = (np.asarray(f(jnp.asarray(x0 + e))) - v0) / h
            else:
                fd[:, i] = (np.asarray(f(jnp.asarray(x0 + e))) - np.asarray(f(jnp.asarray(lo)))) / (2 * h)
        return fd

    at = np.asarray(atol, float)[:, None]

    def compare(fd):
        rel = np.abs(J - fd) / np.maximum(np.abs(fd), 1e-300)
        return rel, (rel <= rtol) | ((np.abs(J) <= at) & (np.abs(fd) <= at))

    fd = central(steps)
    rel, agree = compare(fd)
    out = dict(x0=x0, jacobian=J, finite_difference=fd, rel_diff=rel, agree=agree, values=v0, steps=steps)
    if coarse_steps is not False:
        cs = {**COARSE_STEPS, **(coarse_steps or {})}
        fdc = central(cs)
        relc, agreec = compare(fdc)
        out.update(finite_difference_coarse=fdc, rel_diff_coarse=relc, agree_coarse=agreec, coarse_steps=cs)
    out.update(seconds_jacobian=tj, seconds_fd=time.perf_counter() - t0)
    return out

"""The controller's parameters: :class:`ControllerParams` (a pytree; strings and backends
static), built once, outside jit, by :meth:`ControllerParams.make`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from cupjax.core import control as _control
from cupjax.core import estimate as _estimate
from cupjax.core import qp as _qp
from cupjax.core.cup_accuracy import force_error_prior
from cupjax.core.observer import INIT_HEIGHT_MODES
from cupjax.core.plan import TiltPlan
from cupjax.core.preload import preload_target
from cupjax.core.task import Task

__all__ = ["ControllerParams"]


@dataclass(frozen=True)
class ControllerParams:
    """Everything the step needs besides its state (a pytree; strings/backends static).

    task: :class:`cupjax.core.task.Task`.  cup: a cup model with ``local_fit(W) -> (K, X)``
    (``cupjax.core.cup.LocalLinearCup`` or ``system.LinearCup``).  plan: :class:`TiltPlan`.
    est_weights / ctl_weights: QP weights.  max_hold: cycles to hold before STOP.
    backoff: retreat distance on vacuum loss (m).  init_height: what the step does with
    height errors (cup finger only; static): "observe" (default: the height observer,
    :func:`height_update`, estimates the table height δ, the contact point's offset ε
    along the face normal, the object's horizontal offset ξ across the pivot edge and the
    contact's compliance κ along the normal online, prior std ``height_prior``
    (2 mm, 4 mm, 0.5 mm, 0.5 mm/N; fewer entries drop the last unknowns), per-step noise
    ``height_noise`` 0.5 mm), "off" (nothing: the paper's method), or a one-off correction
    from the first wrench's height error Δz (:func:`initial_height`): "table" (the table is
    Δz higher: raise the object's resting pose and the table) or "pad" (the cup sits Δz
    above the nominal top face, e.g. on a foam pad: raise C' on the object).  cup_force_error:
    (6,) σ_w, the cup model's force error (N, N·m, C axes) that sets the observer's per-step
    noise at each step's stiffness (:func:`~cupjax.core.observer.measurement_information`), or
    (0,) for ``height_noise`` alone; ``make``'s default "measured" takes the held-out value of a
    :class:`~cupjax.core.cup.LocalLinearCup` on its own data
    (:func:`~cupjax.core.cup_accuracy.model_errors`) when observing.  preload_lambda: (3 nc + 6,) the static
    pivot equilibrium the preload servoes to (N, N·m; env forces in contact frames, λ_c at
    C').  preload_X: (6,) the cup model's deformation at that wrench (m, rad).
    preload_gain: fraction of the deformation error corrected per step (–).  max_preload:
    preload steps allowed (0 = no preload).  wrench_limit: (6,) |W| above which
    a reading counts as saturated (N, N·m).  estimator: "energy" | "paper" | "fit".
    finger: "cup" | "point".  est_backend / ctl_backend: QP backends (static).
    """

    task: Task
    cup: Any
    plan: TiltPlan
    est_weights: _estimate.EstimatorWeights
    ctl_weights: _control.ControlWeights
    max_hold: jnp.ndarray
    backoff: jnp.ndarray
    wrench_limit: jnp.ndarray
    preload_lambda: jnp.ndarray
    preload_X: jnp.ndarray
    preload_gain: jnp.ndarray
    max_preload: jnp.ndarray
    height_prior: jnp.ndarray
    height_noise: jnp.ndarray
    cup_force_error: jnp.ndarray = field(default_factory=lambda: jnp.zeros(0))
    estimator: str = field(default="energy", metadata=dict(static=True))
    finger: str = field(default="cup", metadata=dict(static=True))
    est_backend: Any = field(default=None, metadata=dict(static=True))
    ctl_backend: Any = field(default=None, metadata=dict(static=True))
    est_rank: int | None = field(default=None, metadata=dict(static=True))
    ctl_rank: int | None = field(default=None, metadata=dict(static=True))
    init_height: str = field(default="observe", metadata=dict(static=True))

    @staticmethod
    def make(task: Task, cup: Any, plan: TiltPlan | None = None, *, estimator: str = "energy",
             finger: str = "cup", backend: Any = "boxosqp", est_backend: Any = None, ctl_backend: Any = None,
             est_weights: _estimate.EstimatorWeights | None = None,
             ctl_weights: _control.ControlWeights | None = None, max_hold: int = 5, backoff: float = 0.02,
             wrench_limit: ArrayLike=(40.0, 40.0, 120.0, 2.0, 2.0, 2.0), preload_gain: float = 0.5,
             max_preload: int = 60, preload_margin: float = 0.8,
             init_height: str = "observe", height_prior: ArrayLike=(2e-3, 4e-3, 5e-4, 5e-4), height_noise: float = 5e-4,
             cup_force_error: ArrayLike | str | None = "measured") -> ControllerParams:
        """Build params (outside jit).  ``backend``: "boxosqp" (default, jaxopt BoxOSQP),
        "interior" (dense interior point, stops at convergence, implicit derivatives in both
        modes; "interior-fast" is the same), "interior-scan" (fixed 25 iterations, derivatives
        by unrolling) or a backend object; ``est_backend`` /
        ``ctl_backend`` override it per QP.  Wrench limits default to an ATI Mini40's
        range (N, N·m)."""
        if estimator not in _estimate.MODES:
            raise ValueError(f"estimator must be one of {_estimate.MODES}, got {estimator!r}")
        if finger not in ("cup", "point"):
            raise ValueError(f"finger must be 'cup' or 'point', got {finger!r}")
        if not hasattr(cup, "local_fit"):
            raise TypeError(f"cup model {type(cup).__name__} has no local_fit(W) -> (K, X)")
        if init_height not in INIT_HEIGHT_MODES:
            raise ValueError(f"init_height must be one of {INIT_HEIGHT_MODES}, got {init_height!r}")
        hp = jnp.asarray(height_prior, float)
        if hp.shape not in ((2,), (3,), (4,)) or not bool(jnp.all(hp > 0)) or not float(height_noise) > 0:
            raise ValueError(f"height_prior must be two to four positive std devs (δ m, ε m[, ξ m[, κ m/N]]) "
                             f"and height_noise > 0 (m); got {height_prior}, {height_noise}")
        cfe = force_error_prior(cup, cup_force_error, observing=init_height == "observe" and finger == "cup")
        if int(max_hold) < 0:
            raise ValueError(f"max_hold must be ≥ 0, got {max_hold}")
        if not (0.0 < float(preload_gain) <= 1.0) or int(max_preload) < 0 or not (0 < preload_margin <= 1):
            raise ValueError(f"need 0 < preload_gain ≤ 1, max_preload ≥ 0, 0 < preload_margin ≤ 1; got "
                             f"{preload_gain}, {max_preload}, {preload_margin}")
        env_rank = _estimate.env_velocity_rank(task)
        plan = TiltPlan.make() if plan is None else plan
        cw = _control.ControlWeights() if ctl_weights is None else ctl_weights
        if finger == "cup":
            lam_pre, X_pre = preload_target(task, cup, cw, preload_margin)
        else:
            lam_pre, X_pre = jnp.zeros(_control.n_variables(task) - 12), jnp.zeros(6)
        if finger == "cup" and not bool(jnp.all(jnp.isfinite(X_pre))):
            raise ValueError("ControllerParams.make: no static equilibrium on the pivot contacts within the seal "
                             "and friction margins (preload target); check the task's mass, seal and mu")
        return ControllerParams(
            task=task, cup=cup, plan=plan,
            est_weights=_estimate.EstimatorWeights() if est_weights is None else est_weights,
            ctl_weights=cw,
            max_hold=jnp.asarray(int(max_hold)), backoff=jnp.asarray(float(backoff)),
            wrench_limit=jnp.asarray(wrench_limit, float),
            preload_lambda=lam_pre, preload_X=jnp.asarray(X_pre, float), preload_gain=jnp.asarray(float(preload_gain)),
            max_preload=jnp.asarray(int(max_preload) if finger == "cup" else 0),
            height_prior=hp, height_noise=jnp.asarray(float(height_noise)), cup_force_error=cfe,
            estimator=estimator, finger=finger,
            est_backend=_qp.parse_backend(est_backend if est_backend is not None else backend),
            ctl_backend=_qp.parse_backend(ctl_backend if ctl_backend is not None else backend),
            est_rank=env_rank, ctl_rank=_control.control_eq_rank(task, 1, env_rank),
            init_height=init_height if finger == "cup" else "off",
        )


jax.tree_util.register_dataclass(
    ControllerParams,
    data_fields=["task", "cup", "plan", "est_weights", "ctl_weights", "max_hold", "backoff", "wrench_limit",
                 "preload_lambda", "preload_X", "preload_gain", "max_preload", "height_prior", "height_noise", "cup_force_error"],
    meta_fields=["estimator", "finger", "est_backend", "ctl_backend", "est_rank", "ctl_rank", "init_height"],
)

"""Whole closed-loop episodes (MJX plant + compiled controller) as one pure function.

``rollout(params, model, scen, n_steps)`` runs one tilt: an outer ``lax.scan`` over the
settle periods (the hand held at its start pose, no controller) and the control steps,
each control step one

1. builds the controller's :class:`~cupjax.core.controller.Observation` from the plant state
   at the end of the previous period: the flange pose (robot feedback), the wrist
   wrench (the last physics substep's flange wrench — through the sensor's on-board
   first-order low-pass when ``Scenario.ft_lowpass_hz > 0``, exactly as the C plant
   filters its samples — tared, plus the sensor noise of ``cupjax.sim.sensor`` drawn
   from the scenario's PRNG key with the std of one (filtered) reading; saturated →
   invalid) and the vacuum flag (the plant's latched seal state);
2. runs :func:`cupjax.core.controller.step` → the flange target (a STOP holds the hand);
3. runs an inner ``lax.scan`` over the period's physics substeps with the same
   per-substep kernel as the MJX plant (``cupjax.sim.mjx_plant.physics_step`` →
   ``kernel.substep`` → ``mjx.step``).

The settle and the control periods share that one scan, so an episode's program holds one
compiled MJX step and one controller; XLA options for its programs (e.g.
:data:`cupjax.config.QUICK_COMPILE_CPU`, about half the CPU compile time) are the
episode's (``make_episode(compiler_options=...)``, :func:`episode_jit`).

Everything is pure, so ``jax.vmap(rollout, (None, None, 0, None))`` runs a batch of
scenarios, :func:`rollout_batch` shards the batch over every local device, and
``jax.jvp`` / ``jax.jacfwd`` differentiate an episode w.r.t. its scenario parameters
(forward mode only: MJX's solver loop is a ``while_loop``).

The plant's contact model (friction cone, impratio, solimp) and the sensor filter are
those of the episode's nominal ``Scenario`` (static); by default the main job's
(:func:`main_job_scenario`: elliptic cones, impratio 10, solimp (0.99, 0.9999, 0.001),
10 Hz filter), which MJX supports as is.

The scenario values that vary are a :class:`EpisodeScenario` (traced arrays):
table offset (m), pad thickness (m), mass scale, cup stiffness scale, friction and the
noise key.  :func:`episode_scenario` builds one from the swept numbers *differentiably*
(``scene.Scenario.true_cup`` / ``true_contact_in_object`` reimplemented in jnp: the
Scenario methods use Python floats).

The plant's cup law is the base scenario's (``Scenario.cup``: the analytic ``cup_truth`` law
or the law fitted to the paper's real cup, ``cup_fitted``; :func:`main_job_scenario`'s
``plant_cup``), with that law's own true seal (``scene.plant_seal``).  For the fitted law a
pad is an inner minimisation of a fixed number of Newton steps (``cup_fitted.PAD_ITERS``),
traced for every scenario of a batch whether it has a pad or not (zero compliance gives the
pad-free law exactly); an episode whose scenarios never have one is built with
``make_episode(..., pad=False)`` and leaves it out (its Newton steps, each a Hessian and a
line search of the law, are most of the cup's work in a physics step).  The mass enters by scaling the block's
``body_mass`` and ``body_inertia`` in the MJX model (MuJoCo's constraint
``invweight0`` is left at the nominal mass: a small change of contact softness only).

SI units throughout (m, rad, N, N·m, kg, s).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from mujoco import mjx

from cupjax.config import require_x64
from cupjax.core import controller as C
from cupjax.core import cup_scale as CS
from cupjax.core import spatial
from cupjax.core import system as S
from cupjax.core.cup import CupDataset, LocalLinearCup
from cupjax.experiments.config import (
    CUP_COORDS_SIMULATED,
    STIFFNESS_FROM_SIMULATED,
    TiltConfig,
    controller_dataset,
    load_cup_model,
    make_scenario,
)
from cupjax.sim import kernel, mjx_plant
from cupjax.sim import sensor as _sensor
from cupjax.sim.collect import CollectConfig, sample_deformations
from cupjax.sim.cup_fitted import PAD_ITERS, FittedCupParams
from cupjax.sim.cup_law import DEFAULT_PLANT_CUP
from cupjax.sim.cup_truth import CupTruthParams, tip_wrench
from cupjax.sim.scene import Scenario, pad_compliance

__all__ = ["EpisodeScenario", "EpisodeTrajectory", "Episode", "make_episode", "episode_jit", "episode_scenario",
           "stack_scenarios", "rollout", "rollout_batch", "place_batch", "summary_batch_fn", "summarize", "synthetic_cup_dataset",
           "default_cup_model", "replay_open_loop", "reading_noise_std", "main_job_scenario", "carries_pad", "check_pad", "SWEPT"]

#: the swept scenario parameters (names of :class:`EpisodeScenario` fields; SI)
SWEPT = ("table_offset", "pad", "mass_scale", "stiffness_scale", "friction")


@dataclass(frozen=True)
class EpisodeScenario:
    """The traced per-episode values (one scenario; stack them for a batch).

    table_offset (m): true table height − nominal; pad (m): foam pad thickness;
    mass_scale, stiffness_scale, friction (–); key: (2,) uint32 PRNG key of the sensor noise.
    """

    table_offset: jnp.ndarray
    pad: jnp.ndarray
    mass_scale: jnp.ndarray
    stiffness_scale: jnp.ndarray
    friction: jnp.ndarray
    key: jnp.ndarray


jax.tree_util.register_dataclass(EpisodeScenario, data_fields=list(SWEPT) + ["key"], meta_fields=[])


def episode_scenario(table_offset=0.0, pad=0.0, mass_scale=1.0, stiffness_scale=1.0, friction=1.0,
                     seed: int | jnp.ndarray = 0) -> EpisodeScenario:
    """One scenario from the swept numbers (SI: m, m, –, –, –) and a noise seed."""
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    key = jax.random.key_data(jax.random.PRNGKey(seed)) if not isinstance(seed, jax.Array) or seed.ndim == 0 \
        else seed
    return EpisodeScenario(f(table_offset), f(pad), f(mass_scale), f(stiffness_scale), f(friction), key)


def stack_scenarios(items) -> EpisodeScenario:
    """Stack a sequence of :class:`EpisodeScenario` along a new leading batch axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *items)


class Episode(NamedTuple):
    """Static pieces of an episode: the nominal Scenario (Python), its MJX model, the
    number of control steps, the XLA options its programs are compiled with
    (:func:`episode_jit`), whether its scenarios may carry a pad (``pad``: with the fitted
    cup law a pad is traced as the inner minimisation of ``cup_fitted``; False leaves it out,
    and a scenario with a pad is then refused, :func:`check_pad`) and the scale probe run
    between the settle and the first control step (``probe``: :func:`rollout`)."""

    base: Scenario
    model: mjx_plant.MjxModel
    n_steps: int
    arrays: mjx_plant.ScenarioArrays  # the nominal scenario's traced values (built outside jit)
    compiler_options: tuple = ()  # (name, value) pairs of XLA options; () = XLA's defaults
    pad: bool = True  # the scenarios may carry a pad (static)
    probe: tuple = ()  # the scale probe's hand offsets along the cup axis (m), one per period; () = none


def main_job_scenario(block: str = "wood", plant_contact: str | None = None, ft_lowpass_hz: float | None = None,
                      plant_cup: str | None = None, **overrides) -> Scenario:
    """The plant of the main job (``cupjax tilt``'s defaults, ``experiments.config.make_scenario(TiltConfig())``):
    the nominal ``block`` ("wood" | "metal") on the sticking pivot contact (elliptic cones,
    impratio 10, solimp (0.99, 0.9999, 0.001)) with the wrist sensor's 10 Hz low-pass.
    ``plant_contact`` ("sticky" | "soft"), ``ft_lowpass_hz`` (Hz) and ``plant_cup``
    ("analytic" | "fitted": the cup law, with its own true seal, ``scene.plant_seal``) as
    ``TiltConfig`` (None: its default); ``overrides`` (``Scenario`` fields, SI) on top."""

    kw = {k: v for k, v in dict(plant_contact=plant_contact, ft_lowpass_hz=ft_lowpass_hz,
                                plant_cup=plant_cup).items() if v is not None}
    return make_scenario(TiltConfig(block=block, **kw)).replace(**overrides)


def make_episode(base: Scenario | None = None, n_steps: int | None = None, params=None,
                 settle_steps: int = 10, settle: float = 0.3, solver: mjx_plant.MjxSolver | None = None,
                 compiler_options: Mapping[str, Any] | None = None, pad: bool = True,
                 probe_mm: float = 0.0) -> Episode:
    """Build the nominal MJX model once (outside jit).  ``base`` default: the main job's
    plant (:func:`main_job_scenario`: sticky contact, 10 Hz F/T filter).  ``n_steps``
    default: the plan's steps + ``settle_steps`` (as ``experiments.tilt.run_tilt``); ``settle``
    (s) before the loop.  The plant's contact model (cone, impratio, solimp) and the
    sensor's low-pass come from ``base``; ``solver``: MJX solver overrides
    (:class:`~cupjax.sim.mjx_plant.MjxSolver`; None: the scene's, as the C plant).
    ``compiler_options``: XLA options for every program compiled over this episode
    (:func:`episode_jit`; e.g. :data:`cupjax.config.QUICK_COMPILE_CPU`; None: XLA's defaults).
    ``pad``: the episode's scenarios may carry a pad (``EpisodeScenario.pad`` > 0); False
    leaves the fitted cup law's pad minimisation out of the program (module doc).
    ``probe_mm``: the scale probe's depth (mm; 0 = none; ``TiltConfig.probe_mm``).
    RuntimeError unless float64 is on (the MJX plant's arrays are float64: ``cupjax.configure()``)."""
    require_x64("the MJX episodes (cupjax.experiments.rollout)")
    base = main_job_scenario() if base is None else base
    if base.pad_thickness != 0 or base.mass_scale != 1 or base.cup_stiffness_scale != 1:
        raise ValueError("make_episode: the base scenario must be nominal (no pad, scales 1); "
                         "put errors in the EpisodeScenario")
    if n_steps is None:
        if params is None:
            raise ValueError("make_episode: give n_steps or params (to take the plan's length)")
        n_steps = int(params.plan.n_steps) + int(settle_steps)
    if int(n_steps) < 1:
        raise ValueError(f"n_steps must be ≥ 1, got {n_steps}")
    _lowpass_weights(base, base.substeps)  # checks the sensor rate against the control period
    opts = tuple(sorted(dict(compiler_options or {}).items()))
    probe = () if not probe_mm else tuple(float(x) for x in np.asarray(CS.probe_offsets(float(probe_mm) * 1e-3)))
    return Episode(base, mjx_plant.make_mjx_model(base, settle=settle, solver=solver), int(n_steps),
                   mjx_plant.scenario_arrays(base), opts, bool(pad), probe)


def episode_jit(episode: Episode, fun, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` compiled with the episode's XLA options
    (``make_episode(compiler_options=...)``)."""
    if episode.compiler_options:
        jit_kwargs["compiler_options"] = dict(episode.compiler_options)
    return jax.jit(fun, **jit_kwargs)


# ----------------------------------------------------------------------------- scenario → plant arrays
def carries_pad(episode: Episode) -> bool:
    """Whether the episode's plant honours a pad (``EpisodeScenario.pad`` > 0): always on the
    analytic law; on the fitted law when built with ``make_episode(..., pad=True)``."""
    return bool(episode.pad) or not isinstance(episode.arrays.kernel.cup, FittedCupParams)


def check_pad(episode: Episode, pad) -> None:
    """ValueError when a pad (m, any of ``pad`` > 0) is asked of an episode that does not
    carry one (:func:`carries_pad`); traced values are not checked (:func:`plant_arrays`
    makes such a scenario's outcome NaN instead)."""
    if carries_pad(episode) or isinstance(pad, jax.core.Tracer):
        return
    if np.any(np.asarray(pad) > 0):
        raise ValueError(f"a pad of {1e3 * float(np.max(pad)):g} mm on an episode built with make_episode(..., "
                         f"pad=False) on the fitted cup law; build it with pad=True")


def plant_arrays(episode: Episode, es: EpisodeScenario) -> mjx_plant.ScenarioArrays:
    """``mjx_plant.ScenarioArrays`` of the episode's nominal scenario with the errors of
    ``es`` (differentiable in every float field; mirrors ``Scenario.true_cup`` and
    ``true_contact_in_object``) for either cup law:

    * analytic (``CupTruthParams``): stiffness scaled, and its k_z, k_b, k_c replaced by the
      series values with the pad spring (pad > 0);
    * fitted (``FittedCupParams``): stiffness scaled; the pad as the law's exact series
      combination, ``pad_compliance = (1/k_p, 1/k_pb, 1/k_pb)``, 0 where pad = 0
      (``scene.pad_compliance``: k_p = E π r² / t N/m for the pad's thickness t and the
      scenario's ``pad_modulus`` E, k_pb = k_p r²/4 N·m/rad, r the seal radius) with the static
      ``pad_iters = cup_fitted.PAD_ITERS`` when the episode may carry a pad
      (``Episode.pad``); without, a pad > 0 makes the scenario's cup (and outcome) NaN and a
      concrete one is refused (:func:`check_pad`)."""
    base, sa = episode.base, episode.arrays
    kp = sa.kernel
    cup0 = kp.cup
    s = cup0.stiffness_scale * es.stiffness_scale
    r = float(base.seal.radius)
    # the pad's series compliance, linear in its (traced) thickness: none where pad = 0
    c_ax, c_b = pad_compliance(es.pad, float(base.pad_modulus), r)
    has_pad = es.pad > 0
    if isinstance(cup0, FittedCupParams):
        check_pad(episode, es.pad)
        if episode.pad:
            pc = jnp.stack([c_ax, c_b, c_b])
            cup = cup0.replace(stiffness_scale=s, pad_compliance=pc, pad_iters=PAD_ITERS)
        else:  # no pad traced: a traced pad > 0 cannot be honoured, so its outcome is NaN
            cup = cup0.replace(stiffness_scale=jnp.where(has_pad, jnp.nan, s))
    else:
        kz, kb = cup0.k_axial * s, cup0.k_bend * s
        # the pad spring in series (Scenario.true_cup): k_p / (k_z + k_p) = 1 / (1 + k_z c_p)
        fz = 1.0 / (1.0 + kz * c_ax)
        fb = 1.0 / (1.0 + kb * c_b)
        cup = dataclasses.replace(cup0, stiffness_scale=s, k_axial=cup0.k_axial * fz, k_bend=cup0.k_bend * fb,
                                  k_couple=cup0.k_couple * jnp.sqrt(fb))
    p_oc = kp.p_oc.at[2].add(es.pad)
    kp = dataclasses.replace(kp, cup=cup, p_oc=p_oc)
    return dataclasses.replace(sa, table_offset=es.table_offset, friction=es.friction, kernel=kp)


def _plant_model(model: mjx_plant.MjxModel, sa: mjx_plant.ScenarioArrays, mass_scale):
    m = model.m
    b = model.block_bid
    return m.replace(
        geom_pos=m.geom_pos.at[model.table_gid, 2].set(sa.table_offset),
        geom_friction=m.geom_friction.at[:, 0].set(sa.friction),
        body_mass=m.body_mass.at[b].multiply(mass_scale),
        body_inertia=m.body_inertia.at[b].multiply(mass_scale),
    )


def _plant_start(model: mjx_plant.MjxModel, m, sa: mjx_plant.ScenarioArrays):
    """The plant's carry at t = 0: (mjx.Data at the start poses, hand p_h, R_h, sealed 1.0).

    ``mjx.make_data``'s leaves have the dtypes and shapes a physics step returns, so one
    ``scan`` carries it from the first step on (a mismatch would be a TypeError of the
    scan).  ``mjx.step`` runs ``mjx.forward`` on entry and reads no output of an earlier
    forward (the solver's warm start is ``qacc_warmstart``, which only a step writes), so the
    start needs no forward of its own."""

    qpos0 = sa.block_qpos0.at[2].add(sa.table_offset)
    d = mjx.make_data(m, impl="jax")
    d = d.replace(qpos=qpos0.astype(d.qpos.dtype), mocap_pos=sa.hand_p0[None].astype(d.mocap_pos.dtype),
                  mocap_quat=spatial.matrix_to_quat(sa.hand_R0)[None].astype(d.mocap_quat.dtype))
    return d, sa.hand_p0, sa.hand_R0, jnp.asarray(1.0, jnp.float64)


def _tied(tree, es: EpisodeScenario):
    """``tree`` with every leaf made a function of the scenario's values (x + 0·s: the same
    values), so that under ``vmap`` / ``jvp`` a ``scan`` started from it carries a batched /
    tangent-bearing value from the first iteration: JAX then traces each scan body once
    instead of again for every carry that turns batched (or differentiated) inside it, at
    every level of the nested scans and loops (the episode's tracing time halves)."""
    s = 0.0 * (sum(getattr(es, n) for n in SWEPT) + es.key[0].astype(jnp.float64))

    def tie(x):
        x = jnp.asarray(x)
        return x | s.astype(bool) if x.dtype == bool else x + s.astype(x.dtype)

    return jax.tree.map(tie, tree)


def _settle_periods(model: mjx_plant.MjxModel) -> tuple[int, int]:
    """The settle (``model.settle_steps`` physics steps holding the start pose) as control
    periods, so that it runs in the same ``scan`` (one compiled physics step) as the
    episode: ``(n, skip)``, n ≥ 1 periods of which the first skips its first ``skip``
    substeps (0 when the settle is a whole number of periods)."""
    n = max(1, -(-model.settle_steps // model.substeps))
    return n, n * model.substeps - max(1, model.settle_steps)


def _lowpass_weights(base: Scenario, substeps: int):
    """The F/T's on-board first-order low-pass over one control period, in closed form.

    The C plant updates ``y ← y + a (x − y)``, ``a = 1 − exp(−2π f_c Δt_s)``, at every
    sensor sample (every ``sensor_dt / physics_dt`` physics steps, on the last physics
    step's flange wrench x).  Over a period with n samples at substeps i_0 < … < i_{n−1}:
    ``y' = b^n y + Σ_r a b^{n−1−r} x_{i_r}`` (b = 1 − a).  Returns ``(b^n, w)``: the factor
    b^n and the (substeps,) weights (zero off the sample instants); ``None`` when the filter
    is off (``ft_lowpass_hz = 0``: the reading is the last sample)."""
    fc = float(base.ft_lowpass_hz)
    if fc <= 0:
        return None
    every = int(round(base.sensor_dt / base.physics_dt))
    if substeps % every:
        raise ValueError(f"ft_lowpass_hz > 0 needs control_dt a multiple of sensor_dt "
                         f"({base.control_dt} vs {base.sensor_dt})")
    a = 1.0 - np.exp(-2.0 * np.pi * fc * float(base.sensor_dt))
    idx = np.arange(every - 1, substeps, every)
    n = len(idx)
    w = np.zeros(substeps)
    w[idx] = a * (1.0 - a) ** (n - 1 - np.arange(n))
    return (1.0 - a) ** n, w


def reading_noise_std(base: Scenario) -> np.ndarray:
    """Per-axis std (N, N·m) of one control-rate wrench reading of the simulated sensor.

    Raw samples: the MA(1) noise's std σ (``sensor.NOISE_STD``).  Through the on-board
    first-order low-pass (coefficient a, b = 1 − a) the stationary std of
    ``y = a Σ_k b^k n_{t−k}`` with lag-1 autocorrelation ρ is
    ``σ · a · sqrt((1 + 2ρb) / (1 − b²))``.  Readings one control period apart (100 samples,
    weight b^100 ≈ 2e-3 at 10 Hz) are independent to that accuracy."""
    sd = np.asarray(_sensor.NOISE_STD, float)
    fc = float(base.ft_lowpass_hz)
    if fc <= 0:
        return sd
    th = _sensor.ma1_theta(_sensor.NOISE_RHO1)
    rho = th / (1.0 + th**2)
    a = 1.0 - np.exp(-2.0 * np.pi * fc * float(base.sensor_dt))
    b = 1.0 - a
    return sd * a * np.sqrt((1.0 + 2.0 * rho * b) / (1.0 - b * b))


def _period(model, m, kp, carry, target, y=None, lp=None, skip=None):
    """One control period: ``model.substeps`` physics steps holding ``target``.

    ``y``: the sensor's low-pass state (6,) before the period, ``lp``: ``_lowpass_weights``
    (None: no filter).  ``out["reading"]`` is the noise-free reading at the period's end
    (the filter state, or the last substep's flange wrench); ``out["flange"]`` the last
    substep's flange wrench.  ``skip`` (traced int, or None: 0): the first ``skip`` substeps
    leave the plant as it is (a settle shorter than whole periods)."""

    def sub(carry, i):
        new, c = mjx_plant.physics_step(model, m, kp, carry, target)
        if skip is not None:
            new = jax.tree.map(lambda a, b: jnp.where(i >= skip, a, b), new, carry)
        return new, (c.margin, c.flange, c.lam, c.X)

    carry, (margins, fl, lam, X) = jax.lax.scan(sub, carry, jnp.arange(model.substeps))
    reading = fl[-1] if lp is None else lp[0] * y + jnp.asarray(lp[1]) @ fl
    return carry, dict(min_margin=jnp.min(margins), flange=fl[-1], reading=reading, cup_wrench=lam[-1], X=X[-1],
                       peak_cup_force=jnp.max(jnp.linalg.norm(lam[:, :3], axis=-1)))


def _settle_skip(j, skip0: int):
    """``skip`` of period j (traced) when the first settle period skips ``skip0`` substeps."""
    return None if skip0 == 0 else jnp.where(j == 0, skip0, 0)


def _table_normal(m, d):
    """Total normal force (N) of the block–table contacts (condim 3).  Pyramidal cones: a
    contact's 4 edge forces sum to its normal force; elliptic cones: a contact's first
    constraint row is its normal force (then the 2 friction rows)."""

    # mujoco-mjx 4.2 has no public accessor of the contacts' constraint forces (the C API's
    # mj_contactForce); they live in the JAX implementation's data, d._impl
    con = d._impl.contact
    a = jnp.clip(con.efc_address, 0)
    if m.opt.cone == mjx.ConeType.ELLIPTIC:
        f = d._impl.efc_force[a]
    else:
        f = jnp.sum(d._impl.efc_force[a[:, None] + jnp.arange(4)[None]], axis=1)
    return jnp.sum(jnp.where((con.efc_address >= 0) & (con.dim == 3), f, 0.0))


# ----------------------------------------------------------------------------- sensor
def _sensor_noise(key, k):
    """MA(1) noise of one reading (N, N·m): consecutive control-rate readings are 100
    sensor samples apart, so each is an independent draw with the real std."""
    return jnp.asarray(_sensor.NOISE_STD) * jax.random.normal(jax.random.fold_in(key, k), (6,))


def _tare_error(key):
    """Error of the tare: the mean of 200 MA(1) samples at rest (N, N·m)."""
    th = _sensor.ma1_theta(_sensor.NOISE_RHO1)
    sig_e = _sensor.NOISE_STD / np.sqrt(1.0 + th**2)
    sd = sig_e * np.abs(1.0 + th) / np.sqrt(200.0)
    return jnp.asarray(sd) * jax.random.normal(jax.random.fold_in(key, 2**31), (6,))


def _reading(flange, key, k, tare_err, std=None):
    """Tared reading of the noise-free (filtered) wrench ``flange``: + bias + noise of
    ``std`` (default the raw std), clipped at the ranges (saturated → invalid; checked on
    the reading itself — the C plant checks the raw sample before its filter)."""
    bias = jnp.asarray(_sensor.BAG_MEAN)
    sat = jnp.asarray(_sensor.SATURATION)
    noise = _sensor_noise(key, k) if std is None else \
        jnp.asarray(std) * jax.random.normal(jax.random.fold_in(key, k), (6,))
    raw = flange + bias + noise
    saturated = jnp.any(jnp.abs(raw) > sat)
    return jnp.clip(raw, -sat, sat) - (bias + tare_err), ~saturated


# ----------------------------------------------------------------------------- the episode
class EpisodeTrajectory(NamedTuple):
    """Per control step (leading axis T = n_steps), SI; the plant state after step k's command.

    tilt (rad, truth); est_tilt (rad, the controller's estimate made at step k);
    mode (RUN/HOLD/STOP/BACKOFF); good (step good); sealed (1/0, truth after the period);
    min_margin (N, smallest true seal margin in the period); cup_wrench (6,) true λ_c on
    the object (C' axes) at the period's last substep; peak_cup_force (N, max |f_c| in
    the period); table_normal (N, total block–table normal force at the period's end);
    wrench (6,) what the controller read (flange axes); hand_p (3,) m; X (6,) true
    deformation; cup_scale (–) the controller's cup scale (the probe's ŝ; 1 without one).
    """

    tilt: jnp.ndarray
    est_tilt: jnp.ndarray
    mode: jnp.ndarray
    good: jnp.ndarray
    sealed: jnp.ndarray
    min_margin: jnp.ndarray
    cup_wrench: jnp.ndarray
    peak_cup_force: jnp.ndarray
    table_normal: jnp.ndarray
    wrench: jnp.ndarray
    hand_p: jnp.ndarray
    X: jnp.ndarray
    cup_scale: jnp.ndarray  # the controller's cup scale (–): the probe's ŝ, 1 without a probe


#: noise indices of the probe's readings (apart from the control steps' 0 … n_steps)
_PROBE_NOISE = 1_000_000


def rollout(params, episode: Episode, es: EpisodeScenario, noise: bool = True) -> EpisodeTrajectory:
    """One closed-loop episode (pure; jit/vmap/jvp-able over ``es`` and ``params``).

    params: :class:`cupjax.core.controller.ControllerParams` (the controller knows only the
    nominal task).  episode: :func:`make_episode` (static).  es: :class:`EpisodeScenario`.
    noise: add sensor noise (static; off for smooth derivatives).
    """

    model = episode.model
    sa = plant_arrays(episode, es)
    m = _plant_model(model, sa, es.mass_scale)
    kp = sa.kernel
    carry = _plant_start(model, m, sa)
    key = es.key
    tare = _tare_error(key) if noise else jnp.zeros(6)
    # the sensor's on-board low-pass (Scenario.ft_lowpass_hz): started on the first sample
    # at the end of the settle period, as the C plant; its reading's noise std is smaller
    lp = _lowpass_weights(episode.base, model.substeps)
    std_f = reading_noise_std(episode.base)
    std_raw = np.asarray(_sensor.NOISE_STD)

    def observe(carry, w_clean, k, std):
        d, p_h, R_h, sealed = carry
        if noise:
            w, valid = _reading(w_clean, key, k, tare, std)
        else:
            w, valid = w_clean, jnp.asarray(True)
        return C.Observation(p_h, spatial.matrix_to_quat(R_h), w, valid, sealed > 0.5)

    # one scan over the settle periods (the hand held at its start pose, no controller) and
    # the n_steps control periods: one compiled physics step and one controller serve both
    n_settle, skip0 = _settle_periods(model)
    f64 = jnp.float64
    hold = (sa.hand_p0, sa.hand_R0)
    w0 = jnp.zeros(6, f64)
    # a placeholder controller state for the settle periods (C.init's types, traced abstractly)
    sds = lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))  # noqa: E731
    obs_t = C.Observation(sds(sa.hand_p0), jax.ShapeDtypeStruct((4,), f64), sds(w0), jax.ShapeDtypeStruct((), bool),
                          jax.ShapeDtypeStruct((), bool))
    state0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype),
                          jax.eval_shape(C.init, jax.tree.map(sds, params), obs_t))

    # the scale probe (episode.probe, as experiments.probe on the C plant): n_probe periods
    # between the settle and the first control step, the hand at its start pose offset along
    # the cup axis; the reading after each is one probe sample, and at the first control step
    # the controller's cup becomes ScaledCup(cup, ŝ) (cupjax.core.cup_scale)
    n_probe = len(episode.probe)
    offsets = jnp.asarray(episode.probe if n_probe else (0.0,), f64)
    g_o0 = params.task.initial_object_pose()
    one = jnp.ones((), f64)

    def probe_sample(carry, reading, i):
        obs = observe(carry, reading, _PROBE_NOISE + i, std_f)
        X = S.deformation(params.task, g_o0, spatial.pose_from_quat(obs.p, obs.q))
        return X, S.flange_to_cup_wrench(params.task, obs.wrench)

    def record(buf, carry, reading, i):
        Xb, Wb, s_hat = buf
        X, W = probe_sample(carry, reading, i)
        return Xb.at[i].set(X), Wb.at[i].set(W), s_hat

    nothing = (jnp.zeros((), f64), jnp.zeros((), jnp.int32), jnp.asarray(False), jnp.zeros(6, f64))

    def settle(carry, reading, state, buf, j):
        return state, hold, nothing, buf

    def probe(carry, reading, state, buf, j):
        i = j - n_settle  # this period's offset; the reading is the previous one's sample
        buf = jax.lax.cond(i > 0, lambda: record(buf, carry, reading, jnp.maximum(i - 1, 0)), lambda: buf)
        return state, (sa.hand_p0 + sa.hand_R0[:, 2] * offsets[i], sa.hand_R0), nothing, buf

    def identified(buf, carry, reading):
        Xb, Wb, _ = record(buf, carry, reading, n_probe - 1)
        return Xb, Wb, CS.identify_scale(params.cup, Xb, Wb)[0]

    def control(carry, reading, state, buf, j):
        k = j - n_settle - n_probe  # the control step
        if n_probe:
            buf = jax.lax.cond(k == 0, lambda: identified(buf, carry, reading), lambda: buf)
            p = dataclasses.replace(params, cup=CS.ScaledCup(params.cup, buf[2], jnp.asarray(CS.NOMINAL_PULL, f64)))
        else:
            p = params
        # the first control step: the controller starts on the last sample before it (raw
        # after the settle, filtered after a probe)
        state = jax.lax.cond(k == 0, lambda: C.init(p, observe(carry, reading, 0, std_f if n_probe else std_raw)),
                             lambda: state)
        obs = observe(carry, reading, k + 1, std_f)
        state, cmd, info = C.step(p, state, obs)
        R_cmd = spatial.quat_to_matrix(cmd.q)
        p_t = jnp.where(cmd.valid, cmd.p, carry[1])
        R_t = jnp.where(cmd.valid, R_cmd, carry[2])
        return state, (p_t, R_t), (jnp.asarray(info.tilt, f64), jnp.asarray(cmd.mode, jnp.int32),
                                   jnp.asarray(info.good, bool), jnp.asarray(obs.wrench, f64)), buf

    branches = [settle, probe, control] if n_probe else [settle, control]

    def period(c, j):
        carry, reading, state, buf = c
        # which phase (j is the scan's index: unbatched, so under vmap this stays a branch)
        b = (j >= n_settle).astype(jnp.int32) + ((j >= n_settle + n_probe).astype(jnp.int32) if n_probe else 0)
        state, target, (est, mode, good, wrench), buf = jax.lax.switch(b, branches, carry, reading, state, buf, j)
        carry, out = _period(model, m, kp, carry, target, reading, lp, _settle_skip(j, skip0))
        d, p_h, R_h, sealed = carry
        R_o = spatial.quat_to_matrix(d.qpos[3:7])
        tr = EpisodeTrajectory(
            tilt=kernel.tilt_angle(R_o), est_tilt=est, mode=mode, good=good, sealed=sealed,
            min_margin=out["min_margin"], cup_wrench=out["cup_wrench"], peak_cup_force=out["peak_cup_force"],
            table_normal=_table_normal(m, d), wrench=wrench, hand_p=p_h, X=out["X"], cup_scale=buf[2])
        # the filter starts on the settle's last sample (raw), then filters every period
        reading = jnp.where(j < n_settle, out["flange"], out["reading"])
        return (carry, reading, state, buf), tr

    buf0 = (jnp.zeros((max(n_probe, 1), 6), f64), jnp.zeros((max(n_probe, 1), 6), f64), one)
    _, traj = jax.lax.scan(period, _tied((carry, w0, state0, buf0), es), jnp.arange(n_settle + n_probe + episode.n_steps))
    return jax.tree.map(lambda x: x[n_settle + n_probe:], traj)


def summarize(traj: EpisodeTrajectory, goal: float, tol: float = np.radians(1.0)) -> dict:
    """Per-episode numbers (arrays; works batched): final tilt (rad), error (rad), seal
    lost, success (|final − goal| ≤ tol and sealed throughout), peaks (N), the controller's
    cup scale ``cup_scale_estimate`` (–; the probe's ŝ, 1 without one), and the final
    estimation error ``est_error`` (rad): the estimate made at the last control step minus
    the true tilt it observed (the plant after the step before; 0 for a 1-step episode)."""
    final = traj.tilt[..., -1]
    err = final - goal
    lost = jnp.any(traj.sealed < 0.5, axis=-1)
    est_err = (traj.est_tilt[..., -1] - traj.tilt[..., -2]) if traj.tilt.shape[-1] > 1 else jnp.zeros_like(final)
    return dict(final_tilt=final, error=err, seal_lost=lost, success=(jnp.abs(err) <= tol) & ~lost,
                est_error=est_err,
                peak_cup_force=jnp.max(traj.peak_cup_force, axis=-1),
                peak_table_normal=jnp.max(traj.table_normal, axis=-1),
                min_margin=jnp.min(traj.min_margin, axis=-1),
                stopped=jnp.any(traj.mode == 2, axis=-1),
                cup_scale_estimate=traj.cup_scale[..., -1])


# ----------------------------------------------------------------------------- batches and devices
def _mesh():

    return Mesh(np.array(jax.devices()), ("batch",))


def place_batch(params, es: EpisodeScenario, shard: bool | None = None):
    """Put a batch on the devices: with several local devices (or ``shard=True``) ``es`` is
    split over a 1-D mesh of ``jax.devices()`` (NamedSharding, axis "batch"; padded with
    repeats of its last row to a multiple of the device count) and ``params`` replicated.
    Returns ``(params, es, n)``, n the batch size before padding."""
    n = int(jax.tree.leaves(es)[0].shape[0])
    ndev = len(jax.devices())
    shard = ndev > 1 if shard is None else shard
    if not shard:
        return params, es, n

    pad = (-n) % ndev
    if pad:
        es = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), es)
    mesh = _mesh()
    return jax.device_put(params, NamedSharding(mesh, P())), jax.device_put(es, NamedSharding(mesh, P("batch"))), n


def rollout_batch(params, episode: Episode, es: EpisodeScenario, noise: bool = True, shard: bool | None = None):
    """``vmap`` of :func:`rollout` over the leading axis of ``es``, jitted; with several
    local devices (or ``shard=True``) the batch is split over a 1-D mesh of
    ``jax.devices()`` (:func:`place_batch`; the padding dropped from the result).  Returns
    an :class:`EpisodeTrajectory` with a leading batch axis."""
    params, es, n = place_batch(params, es, shard)
    out = _batched_fn(episode, noise)(params, es)
    return jax.tree.map(lambda x: x[:n], out) if int(out.tilt.shape[0]) != n else out


def summary_batch_fn(episode: Episode, noise: bool, goal: float, tol: float):
    """``jit`` of :func:`summarize` ∘ ``vmap(rollout)``: ``fn(params, es) -> dict`` of
    per-episode numbers (:func:`summarize`), so only those leave the device (a sweep
    needs no trajectories).  Built once per (episode, noise, goal, tol); place the batch
    with :func:`place_batch` first; ``fn.lower(params, es).compile()`` separates the
    compilation from the runs."""
    return episode_fn("summary_batch", episode, (bool(noise), float(goal), float(tol)),
                      lambda: episode_jit(episode, lambda p, e: summarize(
                          jax.vmap(lambda x: rollout(p, episode, x, noise))(e), goal, tol)))


_FN_CACHE: dict = {}


def episode_fn(kind: str, episode: Episode, extra, build):
    """A jitted function of ``episode`` built once by ``build()`` and reused while the same
    episode object (and ``extra``, hashable) is asked for again: rebuilding a closure over
    the episode would recompile it.  One entry per ``kind``; the entry holds the episode,
    so its identity cannot be reused by another object while cached."""
    hit = _FN_CACHE.get(kind)
    if hit is not None and hit[0] is episode and hit[1] == extra:
        return hit[2]
    fn = build()
    _FN_CACHE[kind] = (episode, extra, fn)
    return fn


def _batched_fn(episode: Episode, noise: bool):
    return episode_fn("rollout_batch", episode, bool(noise),
                      lambda: episode_jit(episode, jax.vmap(lambda p, e: rollout(p, episode, e, noise),
                                                            in_axes=(None, 0))))


# ----------------------------------------------------------------------------- open-loop replay (calibration)
def replay_open_loop(episode: Episode, es: EpisodeScenario, p_cmd, R_cmd):
    """Replay logged flange targets (T, 3) m / (T, 3, 3) open loop on the plant of ``es``;
    returns the noise-free flange wrenches (T, 6) (flange axes, N, N·m) the sensor would
    read at each step's start (the last substep of the previous period, through the
    sensor's low-pass when ``episode.base.ft_lowpass_hz > 0``) and the tilt (T,) rad."""
    model = episode.model
    sa = plant_arrays(episode, es)
    m = _plant_model(model, sa, es.mass_scale)
    carry = _plant_start(model, m, sa)
    lp = _lowpass_weights(episode.base, model.substeps)
    # the settle periods (hand held at its start pose) and the logged ones in one scan
    n_settle, skip0 = _settle_periods(model)
    p_cmd, R_cmd = jnp.asarray(p_cmd), jnp.asarray(R_cmd)
    p_all = jnp.concatenate([jnp.broadcast_to(sa.hand_p0, (n_settle, 3)).astype(p_cmd.dtype), p_cmd])
    R_all = jnp.concatenate([jnp.broadcast_to(sa.hand_R0, (n_settle, 3, 3)).astype(R_cmd.dtype), R_cmd])

    def body(c, x):
        carry, reading = c
        j, tgt = x
        carry, out = _period(model, m, sa.kernel, carry, tgt, reading, lp, _settle_skip(j, skip0))
        R_o = spatial.quat_to_matrix(carry[0].qpos[3:7])
        # the filter starts on the settle's last sample (raw), then filters every period
        return (carry, jnp.where(j < n_settle, out["flange"], out["reading"])), (reading, kernel.tilt_angle(R_o))

    _, (W, tilt) = jax.lax.scan(body, _tied((carry, jnp.zeros(6, jnp.float64)), es),
                                (jnp.arange(n_settle + p_cmd.shape[0]), (p_all, R_all)))
    return W[n_settle:], tilt[n_settle:]


# ----------------------------------------------------------------------------- the controller's cup model
def synthetic_cup_dataset(n: int = 3000, seed: int = 0, noise: bool = True, cup=None):
    """A :class:`cupjax.core.cup.CupDataset` sampled from the *nominal* true cup law: the
    deformations of ``sim.collect.sample_deformations`` (default collection box) and the
    tip wrench ``cup_truth.tip_wrench`` (C axes, N, N·m), plus sensor noise — a fast
    stand-in for ``cupjax collect`` (no slips, no plant) when no dataset is shipped."""

    rng = np.random.default_rng(int(seed))
    X = sample_deformations(CollectConfig(), int(n), rng)
    cup = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), CupTruthParams() if cup is None else cup)
    W = np.asarray(jax.jit(jax.vmap(lambda x: tip_wrench(cup, x)))(jnp.asarray(X)))
    if noise:
        W = W + rng.standard_normal(W.shape) * _sensor.NOISE_STD / np.sqrt(20.0)  # 20 ms averages
    return CupDataset(X, W, meta=dict(source="cupjax.experiments.rollout.synthetic_cup_dataset (nominal cup_truth law)",
                                      seed=str(seed)))


def default_cup_model(dataset=None, k: int = 20, coords: str | None = None, plant_cup: str | None = None,
                      stiffness_from: str = STIFFNESS_FROM_SIMULATED):
    """The controller's cup model: the given dataset, else the shipped collection of the
    plant's cup law ``plant_cup`` (as ``cupjax tilt``, :func:`~cupjax.experiments.config.controller_dataset`:
    ``data/cup_dataset`` for "fitted"; ``data/analytic_cup_dataset`` for "analytic"), else — analytic
    law, nothing shipped — a :class:`LocalLinearCup` on :func:`synthetic_cup_dataset` (3000
    samples).  ``plant_cup`` None: ``cup_law.DEFAULT_PLANT_CUP``.  ``coords``: the SPD fit's
    wrench coordinates ("conjugate" or "physical"; default: the main job's,
    ``TiltConfig().cup_coords``, :data:`~cupjax.experiments.config.CUP_COORDS_SIMULATED`).
    ``stiffness_from``: where the local stiffness K comes from (``LocalLinearCup.fit``: the
    "wrench"- or "deformation"-space neighbours)."""
    coords = CUP_COORDS_SIMULATED if coords is None else coords
    path = controller_dataset(TiltConfig(dataset=None if dataset is None else str(dataset), plant_cup=plant_cup))
    if dataset is None and not path.exists() and (plant_cup or DEFAULT_PLANT_CUP) == "analytic":
        return LocalLinearCup.fit(synthetic_cup_dataset(), k=int(k), coords=coords, stiffness_from=stiffness_from)
    return load_cup_model(path, k=int(k), coords=coords, stiffness_from=stiffness_from)

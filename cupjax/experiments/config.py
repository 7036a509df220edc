"""What every experiment shares: the tilt's configuration (:class:`TiltConfig`), the plant's
scenario and the controller's nominal task built from it, the cup model, and the jitted
controller as the host loop's policy (:class:`ControllerPolicy`).

The closed-loop tilt (:mod:`cupjax.experiments.tilt`), the MJX rollouts, the open-loop
baseline and the live hardware policy (:mod:`cupjax.experiments.live`) all build on these, so
no experiment imports another's shell.

The cup model is loaded by one function, :func:`load_cup_model`, with one documented default of
its wrench coordinates per use:

* :data:`CUP_COORDS_SIMULATED` (``"conjugate"``) for the simulated plant (``TiltConfig``, the
  MJX rollouts): on the simulated datasets the conjugate fit is 1.8–2.7× more accurate held
  out and keeps the metal block's estimate within ≈ 1° (docs/cup_model.md, docs/results.md);
* :data:`CUP_COORDS_HARDWARE` (``"physical"``) for the hardware loop
  (:func:`cupjax.experiments.live.tilt_config`): on the paper's real-cup calibration data the
  physical fit (the paper's) stays the better one (docs/cup_model.md), and a real cup is
  calibrated like the paper's.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from cupjax.core import controller as C
from cupjax.core import seal_id
from cupjax.core.control import ControlWeights
from cupjax.core.controller import ControllerParams
from cupjax.core.cup import LocalLinearCup
from cupjax.core.plan import TiltPlan
from cupjax.core.seal import PAPER_BOX, BoxSeal, RingSeal
from cupjax.core.task import box_task
from cupjax.io.checkpoint import is_checkpoint
from cupjax.io.datasets import load_dataset, read_dataset
from cupjax.io.seals import identified
from cupjax.paths import shipped_analytic_dataset, shipped_analytic_seal_dataset, shipped_dataset
from cupjax.sim.scene import Scenario
from cupjax.types import PolicyOutput

__all__ = ["TiltConfig", "ControllerPolicy", "make_scenario", "make_task", "make_controller", "controller_weights", "controller_dataset", "controller_cup",
           "SEAL_MARGIN_SIGMAS", "height_prior_si",
           "controller_seal", "identified_seal", "load_cup_model", "CUP_COORDS_SIMULATED", "CUP_COORDS_HARDWARE",
           "STIFFNESS_FROM_SIMULATED", "PLANT_CUP_HELP", "STIFFNESS_FROM_HELP"]

CUP_COORDS_SIMULATED = "conjugate"
CUP_COORDS_HARDWARE = "physical"
#: where the simulated controller's local stiffness K comes from: the samples nearest to the
#: predicted deformation.  On the fitted plant cup the wrench-space neighbours' fit is 0.5–0.7 of
#: the cup's axial tangent at the preload (a loop gain of 1.4–1.9), the deformation-space one
#: 0.72–1.03 (docs/plant.md §3c, "Where the stiffness comes from"); on the analytic law both agree.
STIFFNESS_FROM_SIMULATED = "deformation"
#: the command lines' help for the plant cup law and the stiffness source (``cupjax.cli.options``
#: and ``cupjax bench`` share them)
PLANT_CUP_HELP = ("plant's cup law: analytic = the cup_truth law, fitted = fitted to the paper's real cup "
                  "(data/plant_cup, docs/plant.md §3b), each with its own true seal (cupjax.sim.scene.plant_seal: "
                  "fitted = the ring holding every real calibration sample, PAPER_CUP_SEAL); default: the plant's "
                  "(cupjax.sim.cup_law.DEFAULT_PLANT_CUP, fitted)")
STIFFNESS_FROM_HELP = ("where the local cup model's stiffness K comes from: wrench = the SPD fit of the query's "
                       "k neighbours in wrench space (the paper's), deformation = the SPD fit of the k samples "
                       "nearest to the predicted deformation X' (the tangent there; docs/cup_model.md, "
                       "\"Where K comes from\")")


@dataclass(frozen=True)
class TiltConfig:
    """One simulated tilt (SI inside; the ``*_mm`` / ``*_deg`` fields are converted here).

    block: "wood" (76.8 mm, 108 g cube) or "metal" (54.5 × 62 × 50 mm, 0.978 kg).
    contact: cup position preset for the wooden cube (0 = task_normal, 1..6 = task_normal_contact1..6).
    goal_deg: final tilt angle (deg). rate_deg: tilt per control step (deg/step).
    table_offset_mm, pad_mm, mass_scale, stiffness_scale, friction: plant errors the
        controller is not told (mm, mm, –, –, –; friction None = nominal 1.0).
    seed: sensor-noise seed. estimator: "energy" | "paper" | "fit". backend: QP backend.
    finger: "cup" or "point". dataset: cup dataset checkpoint (default: the shipped collection
        of the plant's cup law, :func:`controller_dataset`).
    k: neighbours of the local cup model. stiffness_from: where its stiffness K comes from,
        "deformation" (default, :data:`STIFFNESS_FROM_SIMULATED`: the fit of the samples nearest
        to the predicted deformation; ``LocalLinearCup``) or "wrench" (the paper's: the fit of
        the wrench-space neighbours). settle_steps: extra control steps after the plan.
    ft_lowpass_hz: the wrist sensor's on-board low-pass filter (Hz; 0 = raw samples).
    cup_coords: wrench coordinates of the cup model's SPD fit: "conjugate" (default: each
        sample's W mapped to the force conjugate to X, whose Jacobian is the symmetric strain-
        energy Hessian, so the SPD fit has no symmetry bias; on the simulated datasets it is
        2–3× more accurate held out, and it is what tilts the metal block within 1°,
        docs/results.md) or "physical" (the paper's fit on the measured W; better on the
        paper's hardware calibration data, docs/cup_model.md).
    seal: the controller's seal constraints: "box" (per-axis bounds) or "ring" (Dex-Net ring
        model), each **identified** from the kept and slipped samples of the seal dataset
        (``cupjax.core.seal_id``, docs/seal.md; never the plant's seal); "paper" (the paper's
        published box, ``cupjax.core.seal.PAPER_BOX``); or "auto" (box for the wooden cube; ring
        for the metal block, which only the ring's push-for-shear allowance can tilt: see
        docs/results.md, experiment 2).
    seal_data: the collection (CupDataset checkpoint with a slip record) the seal is identified
        from; default: the cup dataset if it records its slips, else the shipped
        ``data/analytic_seal_dataset`` (a collection of the same plant with its slips).
    init_height: what the controller does with height errors: "observe" (default: the
        online height observer, ``controller.height_update``: table height, contact offset and
        compliance along the face normal, block offset across the pivot edge), "off" (the paper's method),
        or the first wrench's height error (``controller.initial_height``) taken as "table"
        (a table-height calibration) or "pad" (the cup sits that much above the top face).
    height_prior_mm: the observer's prior std devs of (δ, ε, ξ, κ) (mm, mm, mm, mm/N); fewer
        entries drop the last unknowns (two: (δ, ε) only).
    probe_mm: the scale probe's depth (mm; 0 = no probe, the default): before the tilt the
        cup is pressed and released along its axis (``cupjax.experiments.probe``) and the
        controller's cup model is rescaled by the identified elastic scale
        (``cupjax.core.cup_scale``, docs/plant.md §3c).
    plant_contact: the plant's block–table contact model: "sticky" (elliptic friction cones,
        impratio 10, stiff solimp: the pivot edge creeps 0.2 mm over a 60° tilt) or "soft"
        (MuJoCo's pyramidal default of the original plant: 4.7 mm of creep).
    plant_cup: the plant's cup law: "analytic" (``cup_truth``) or "fitted" (``cup_fitted``,
        the law fitted to the paper's real cup, ``data/plant_cup``); None: the Scenario's
        default (``cupjax.sim.cup_law.DEFAULT_PLANT_CUP``).
    """

    block: Literal["wood", "metal"] = "wood"
    contact: int = 0
    goal_deg: float = 60.0
    rate_deg: float = 1.0
    table_offset_mm: float = 0.0
    pad_mm: float = 0.0
    mass_scale: float = 1.0
    stiffness_scale: float = 1.0
    friction: float | None = None
    seed: int = 0
    estimator: str = "energy"
    backend: str = "boxosqp"
    finger: str = "cup"
    dataset: str | None = None
    k: int = 20
    stiffness_from: str = STIFFNESS_FROM_SIMULATED
    settle_steps: int = 10
    ft_lowpass_hz: float = 10.0
    cup_coords: str = CUP_COORDS_SIMULATED
    plant_contact: str = "sticky"
    plant_cup: str | None = None
    seal: str = "auto"
    seal_data: str | None = None
    init_height: str = "observe"
    height_prior_mm: tuple = (2.0, 4.0, 0.5, 0.5)
    probe_mm: float = 0.0


def make_scenario(cfg: TiltConfig):
    """The plant's scenario: the nominal block plus the errors of ``cfg`` (mm → m here)."""
    kw: dict[str, Any] = dict(
        table_offset=float(cfg.table_offset_mm) * 1e-3,
        pad_thickness=float(cfg.pad_mm) * 1e-3,
        mass_scale=float(cfg.mass_scale),
        cup_stiffness_scale=float(cfg.stiffness_scale),
        sensor_seed=int(cfg.seed),
        ft_lowpass_hz=float(cfg.ft_lowpass_hz),
    )
    if cfg.plant_contact == "sticky":
        kw.update(contact_cone="elliptic", contact_impratio=10.0, contact_solimp=(0.99, 0.9999, 0.001))
    elif cfg.plant_contact != "soft":
        raise ValueError(f"plant_contact must be 'sticky' or 'soft', got {cfg.plant_contact!r}")
    if cfg.friction is not None:
        kw["friction"] = float(cfg.friction)
    if cfg.plant_cup is not None:
        from cupjax.sim.cup_law import plant_cup_params

        kw["cup"] = plant_cup_params(cfg.plant_cup)
    if cfg.block == "wood":
        return Scenario.wood(contact=int(cfg.contact), **kw)
    if cfg.block == "metal":
        if cfg.contact != 0:
            raise ValueError("contact presets exist only for the wooden cube (block='wood')")
        return Scenario.metal(**kw)
    raise ValueError(f"block must be 'wood' or 'metal', got {cfg.block!r}")


def make_task(scenario, seal="paper", seal_data: str | Path | None = None, dataset: str | Path | None = None):
    """The controller's task: the scenario's *nominal* values only (no errors, no plant seal).

    seal: "paper" (the paper's published bounds, :data:`cupjax.core.seal.PAPER_BOX`), "box" or
    "ring" (identified from a collection's kept and slipped samples, :func:`identified_seal`
    with ``seal_data`` / ``dataset``), or a ``BoxSeal`` / ``RingSeal`` to use as given."""
    if isinstance(seal, (BoxSeal, RingSeal)):
        model = seal
    elif seal == "paper":
        model = PAPER_BOX
    elif seal in ("box", "ring"):
        model = identified_seal(seal, seal_data=seal_data, dataset=dataset).seal
    else:
        raise ValueError(f"seal must be 'paper', 'box', 'ring' or a BoxSeal/RingSeal, got {seal!r}")
    return box_task(
        seal=model,
        mass=float(scenario.mass),
        half_sizes=tuple(float(x) for x in scenario.half_size),
        cup_position=tuple(float(x) for x in scenario.contact_position),
        gripper_length=float(scenario.gripper_length),
        table_z=0.0,
        mu=1.0,
    )


def load_cup_model(dataset: str | Path | None = None, k: int = 20, coords: str = CUP_COORDS_HARDWARE,
                   stiffness_from: str = "wrench") -> LocalLinearCup:
    """The local cup model (``k`` neighbours, wrench coordinates ``coords``) fitted on a dataset
    file (:func:`cupjax.io.datasets.read_dataset`; default: the shipped checkpoint,
    :func:`cupjax.paths.shipped_dataset`).  ``coords`` defaults to :data:`CUP_COORDS_HARDWARE`; the simulated tilt passes ``TiltConfig.cup_coords``
    (:data:`CUP_COORDS_SIMULATED`); ``stiffness_from`` as ``LocalLinearCup.fit``.  FileNotFoundError naming the path when it is missing."""
    path = Path(dataset) if dataset else shipped_dataset()
    if not path.exists():
        raise FileNotFoundError(
            f"cup dataset {path} not found; collect one with `cupjax collect --out {path}` or pass --dataset")
    return LocalLinearCup.fit(read_dataset(path), k=int(k), coords=coords, stiffness_from=stiffness_from)


def controller_seal(cfg: TiltConfig) -> str:
    """The seal model the controller uses for ``cfg`` ("auto" resolved)."""
    if cfg.seal == "auto":
        return "ring" if cfg.block == "metal" else "box"
    if cfg.seal not in ("box", "ring", "paper"):
        raise ValueError(f"seal must be 'auto', 'box', 'ring' or 'paper', got {cfg.seal!r}")
    return cfg.seal


_SEAL_CACHE: dict = {}


def identified_seal(model: str, seal_data: str | Path | None = None,
                    dataset: str | Path | None = None) -> seal_id.IdentifiedSeal:
    """The controller's seal of family ``model`` ("box" / "ring") identified by
    :func:`cupjax.core.seal_id.identify` from a collection's kept and slipped samples:
    ``seal_data`` if given, else the cup ``dataset`` (default: the shipped one) if it records its
    slips, else the shipped ``data/analytic_seal_dataset`` (:func:`cupjax.paths.shipped_analytic_seal_dataset`).
    Read from the collection's stored identifications (:mod:`cupjax.io.seals`, keyed by its
    arrays and the procedure's settings) when present, and cached per (checkpoint, model) in
    this process.  FileNotFoundError naming a missing path."""
    if seal_data is not None:
        path = Path(seal_data)
    else:
        path = Path(dataset) if dataset else shipped_dataset()
        if not (is_checkpoint(path) and load_dataset(path).slips_recorded):  # a JSON / .bag list records no slips
            path = shipped_analytic_seal_dataset()
    if not path.exists():
        raise FileNotFoundError(f"seal dataset {path} not found; collect one with `cupjax collect --out {path}` "
                                f"or pass --seal-data")
    key = (str(path.resolve()), path.stat().st_mtime, model)
    if key not in _SEAL_CACHE:
        _SEAL_CACHE[key] = identified(path, load_dataset(path), model)
    return _SEAL_CACHE[key]


def height_prior_si(prior_mm) -> tuple[float, ...]:
    """The height observer's prior std devs in SI (m, m, m, m/N) from mm (mm, mm, mm, mm/N),
    refused with a message naming the option unless two to four positive values."""
    hp = tuple(float(x) for x in prior_mm)
    if len(hp) not in (2, 3, 4) or not all(x > 0 for x in hp):
        raise ValueError(f"height_prior_mm (--height-prior-mm) must be two to four positive std devs (table height "
                         f"mm, contact offset mm[, block offset across the edge mm[, contact compliance mm/N]]); "
                         f"got {tuple(prior_mm)}")
    return tuple(x * 1e-3 for x in hp)


#: the control QP's seal margin for an identified seal, in units of the identification's fitted
#: boundary spread σ̂ (–): the planned cup wrench keeps SEAL_MARGIN_SIGMAS·σ̂ from the (already
#: shrunk) faces.  The middle of the measured working range 0.5–2 (docs/seal.md, "The control
#: margin"); a seal with no measured spread (the paper's box) keeps ControlWeights' 1 N.
SEAL_MARGIN_SIGMAS = 1.0


def controller_dataset(cfg: TiltConfig) -> Path:
    """The collection the controller learns its cup model (and, unless ``seal_data``, its seal)
    from: ``cfg.dataset`` when given; else the one collected from the plant's cup law — the
    shipped ``data/cup_dataset`` for the fitted plant cup (the default;
    :func:`cupjax.paths.shipped_dataset`), ``data/analytic_cup_dataset`` for the analytic one
    (:func:`cupjax.paths.shipped_analytic_dataset`)."""
    if cfg.dataset:
        return Path(cfg.dataset)
    from cupjax.sim.cup_law import DEFAULT_PLANT_CUP

    return shipped_dataset() if (cfg.plant_cup or DEFAULT_PLANT_CUP) == "fitted" else shipped_analytic_dataset()


def controller_weights(cfg: TiltConfig) -> ControlWeights:
    """The control QP's weights for ``cfg``: :class:`~cupjax.core.control.ControlWeights`' defaults,
    with the seal margin ``SEAL_MARGIN_SIGMAS``·σ̂ (N) when the controller's seal is identified
    from a collection (:func:`identified_seal`; σ̂ its fitted boundary spread)."""
    w = ControlWeights()
    model = controller_seal(cfg)
    if cfg.finger == "cup" and model in ("box", "ring"):
        sigma = identified_seal(model, seal_data=cfg.seal_data, dataset=controller_dataset(cfg)).sigma
        w = dataclasses.replace(w, seal_margin=jnp.asarray(SEAL_MARGIN_SIGMAS * float(sigma)))
    return w


def controller_cup(cfg: TiltConfig) -> LocalLinearCup:
    """The local cup model the controller for ``cfg`` learns: :func:`load_cup_model` on
    :func:`controller_dataset` with ``cfg``'s k, cup coordinates and stiffness source."""
    return load_cup_model(controller_dataset(cfg), cfg.k, coords=cfg.cup_coords, stiffness_from=cfg.stiffness_from)


def make_controller(cfg: TiltConfig, scenario, cup=None, ctl_weights=None):
    """ControllerParams for the scenario's nominal task and the configured plan
    (``ctl_weights``: the control QP's :class:`~cupjax.core.control.ControlWeights`; None:
    :func:`controller_weights`)."""
    ctl_weights = controller_weights(cfg) if ctl_weights is None else ctl_weights
    dataset = controller_dataset(cfg)
    task = make_task(scenario, controller_seal(cfg), seal_data=cfg.seal_data, dataset=dataset)
    cup = controller_cup(cfg) if cup is None else cup
    plan = TiltPlan.make(goal_deg=float(cfg.goal_deg), rate_deg=float(cfg.rate_deg))
    return ControllerParams.make(task, cup, plan, estimator=cfg.estimator, finger=cfg.finger, backend=cfg.backend,
                                 init_height=cfg.init_height, ctl_weights=ctl_weights,
                                 height_prior=height_prior_si(cfg.height_prior_mm))


class ControllerPolicy:
    """The host loop's policy around the jitted step (compiled once in ``__init__``).

    Converts protocol samples to an :class:`~cupjax.core.controller.Observation`, carries the
    controller state between cycles, and records each cycle's info (host-side numpy).
    ``specialize``: compile the step with ``params`` baked in (:func:`cupjax.core.controller.specialize`:
    ≈ 15 % less per call, one compile per controller) — the live loop's choice; the default
    ``jax.jit(step)`` compiles once for every run of the same shapes (experiments, tests).
    """

    def __init__(self, params, robot0, wrench0, vacuum0=None, specialize: bool = False):
        self._C = C
        self.params = params
        self._x64 = bool(jax.config.read("jax_enable_x64"))
        if specialize:
            fixed = C.specialize(params)
            self._step = lambda _params, state, obs: fixed(state, obs)
        else:
            self._step = jax.jit(C.step)
        self._init = jax.jit(C.init)
        obs0 = self._obs(robot0, wrench0, vacuum0)
        self.state = self._init(params, obs0)
        t0 = time.perf_counter()
        out = self._step(params, self.state, obs0)  # compile (the result is discarded: the step is pure)
        jax.block_until_ready(out)
        self.compile_s = time.perf_counter() - t0
        self._last_wrench = wrench0
        self._last_vacuum = vacuum0  # a vacuum sensor that stops answering is never "sealed"
        self.infos: list[dict] = []
        self.step_ms: list[float] = []  # the jitted step per cycle (ms)
        self.host_ms: list[float] = []  # the rest of each policy call: observation and host copies (ms)

    def _obs(self, robot, wrench, vacuum):
        w = np.zeros(6) if wrench is None else np.asarray(wrench.wrench, float)
        valid = wrench is not None and not wrench.saturated and wrench.status == 0
        # without any vacuum sensor the seal is watched by the loop (wrench-only detector,
        # cupjax.hw.seal_watch); with one, the last sample it gave
        sealed = True if vacuum is None else bool(vacuum.sealed)
        # host numpy with the dtypes of Observation.make (float64 / bool): the jitted step takes
        # them as they are, without the five eager device transfers of jnp.asarray (≈ 1 ms/cycle)
        f = np.float64 if self._x64 else np.float32
        return self._C.Observation(np.asarray(robot.pose_p, f), np.asarray(robot.pose_q, f), np.asarray(w, f),
                                   np.asarray(bool(valid)), np.asarray(bool(sealed)))

    def __call__(self, robot, wrench, vacuum, now):
        t_call = time.perf_counter()
        if vacuum is None:  # no new vacuum sample: the last one (the loop faults a dead sensor)
            vacuum = self._last_vacuum
        self._last_vacuum = vacuum
        if wrench is None:  # no new sample this cycle: the step treats it as invalid
            wrench_use = self._last_wrench
            obs = self._obs(robot, wrench_use, vacuum)._replace(wrench_valid=np.asarray(False))
        else:
            self._last_wrench = wrench
            obs = self._obs(robot, wrench, vacuum)
        # the step alone, blocked until ready: the measure of `cupjax bench` (step_ms); the rest of
        # this call (observation, host copies of the command and info) is host_ms
        t0 = time.perf_counter()
        state, cmd, info = jax.block_until_ready(self._step(self.params, self.state, obs))
        t1 = time.perf_counter()
        self.step_ms.append((t1 - t0) * 1e3)
        cmd = [np.asarray(x) for x in cmd]
        self.state = state
        rec = {k: np.asarray(v) for k, v in info._asdict().items()}
        rec["mode"] = int(cmd[3])
        rec["cmd_p"], rec["cmd_q"] = cmd[0], cmd[1]
        self.infos.append(rec)
        mode = self._C.MODE_NAMES.get(int(cmd[3]), str(int(cmd[3])))
        self.host_ms.append((time.perf_counter() - t1 + t0 - t_call) * 1e3)
        return PolicyOutput(pose_p=cmd[0], pose_q=cmd[1], ok=bool(cmd[2]) and mode != "STOP", mode=mode)

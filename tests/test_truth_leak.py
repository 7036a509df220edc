"""No plant value reaches the controller.

Every field of the controller's parameters (``ControllerParams``: the task, the seal, the cup
model, the plan, the weights, the preload target; array leaves *and* static fields, walked
recursively through dataclasses, pytree nodes and their aux data, tuples, dicts and JSON
strings) is compared with every value of the plant's truth (the ``Scenario``: the cup law,
the seal, the table offset, the pad, the friction, the mass and size errors, the rates, the
hand's dynamics; and what the plant derives from it: the true mass, size, cup law and contact
frame, ``kernel.kernel_params``).  A controller number equal to a plant number (to 1e-9
relative) fails the test unless the pair is explicitly whitelisted below with its reason.

The plants are the presets with errors of distinctive sizes and, a second time, with a
distinctive true seal and cup law, so that a coincidence is not mistaken for knowledge and a
leak cannot hide behind a common number.  Independently, the controller must be identical
for two plants that differ in every value the controller may not know.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from cupjax.core.seal import RingSeal
from cupjax.experiments.config import (
    TiltConfig,
    load_cup_model,
    make_controller,
    make_scenario,
    make_task,
)
from cupjax.sim import kernel
from cupjax.sim.cup_truth import CupTruthParams
from cupjax.sim.scene import WOOD_CONTACT_X

#: Plant values the controller legitimately holds, by the plant field's path (a leading
#: "scenario." / "kernel." / "derived." names the source), each with its reason.
KNOWN = {
    # the nominal task: the paper's task files give it (task_normal*.json, task_heavy.json)
    "scenario.mass": "nominal block mass (task file)",
    "scenario.half_size": "nominal block half sizes (task file)",
    "scenario.contact_position": "cup position on the top face (task file)",
    "scenario.gripper_length": "gripper length flange → undeformed lip (task file)",
    "kernel.L": "gripper length (task file)",
    "kernel.R_oc": "contact frame orientation on the top face (task geometry: z into the object)",
    "derived.R_oc": "contact frame orientation on the top face (task geometry)",
    "scenario.start_compression": "the start pose's compression, a task input like the paper's actual_start",
    # the cup's catalogue geometry, which the plant's seal also uses
    "scenario.seal.radius": "the 0.98-inch cup's lip radius (catalogue; cupjax.core.seal_id.CUP_RADIUS)",
    "scenario.seal.length_scale": "the margin metric's length = the catalogue lip radius",
    "kernel.seal.radius": "catalogue lip radius",
    "kernel.seal.length_scale": "catalogue lip radius",
    # the controller's own period and the hardware's published rates
    "scenario.control_dt": "the controller's own period",
    "scenario.sensor_dt": "the F/T sensor's output rate (data sheet)",
    "scenario.robot_dt": "the robot's feedback rate (EGM, data sheet)",
    "scenario.physics_dt": "1 ms, equal to the sensor period (data sheet); the controller holds no integrator step",
    "kernel.dt": "1 ms, equal to the sensor period (data sheet)",
}

#: (plant path, controller path, value) equal by coincidence: unrelated quantities, same number
#: (the test plants' own dynamics take odd values, see ``_plants``; the default analytic cup's
#: coupling constant is kept in the first plant, and the second plant's 6.87 shows the
#: controller's value does not follow it)
COINCIDENCES: dict = {
    ("scenario.cup.k_couple", "cup.conj_steps", 7.0): "the conjugate solve's Newton step count (7) vs the "
                                                       "analytic cup's bending–shear coupling (7, N-scaled)",
    # the fitted cup law's fixed hyper-parameters (cupjax.sim.cup_fitted): its energy floor ε and
    # one of its axial ridge centres (m), against the controller's back-off distance (m) and the
    # observer's prior std of the table height (m)
    **{(f"{src}.floor", "backoff", 0.02): "the fitted law's energy floor ε = 0.02 vs the 20 mm back-off"
       for src in ("scenario.cup", "kernel.cup", "derived[true_cup]")},
    **{(f"{src}.axial_centres", "height_prior", 0.002): "a 2 mm axial ridge centre of the fitted law vs the "
                                                        "observer's 2 mm prior std of the table height"
       for src in ("scenario.cup", "kernel.cup", "derived[true_cup]")},
}

#: numbers too common to identify anything (identity entries, halves): never compared
TRIVIAL = (0.0, 1.0, 0.5, 2.0)

#: plant errors of distinctive sizes (none equals a nominal or a controller constant)
ERRORS = dict(table_offset_mm=1.37, pad_mm=3.3, mass_scale=1.113, stiffness_scale=0.917, friction=0.873, seed=23)
#: a distinctive true seal and cup law for the second plant
ODD_SEAL = RingSeal(mu=0.8317, vacuum_force=12.71, radius=0.01245, kappa=5.93, length_scale=0.01245)
ODD_DYNAMICS = {"damping_linear": 10.37, "damping_angular": 0.0113, "smooth": 0.00213}
ODD_CUP = dataclasses.replace(CupTruthParams(), k_axial=812.3, k_shear=917.1, k_bend=0.1043, k_couple=6.87,
                              vacuum_force=12.71)


def walk(obj, path: str = "", out: list | None = None, depth: int = 0) -> list:
    """Every (path, value) leaf of ``obj``: arrays, numbers, strings (JSON strings parsed), static
    fields included; raises on a type it cannot see inside (so nothing is skipped silently)."""
    out = [] if out is None else out
    if depth > 40:
        raise RecursionError(path)
    if obj is None or isinstance(obj, (bool, np.bool_)):
        return out
    if isinstance(obj, (int, float, np.integer, np.floating)):
        out.append((path, np.asarray(float(obj))))
    elif isinstance(obj, (np.ndarray, jax.Array)):
        a = np.asarray(obj)
        if a.dtype.kind in "fiu":
            out.append((path, a.astype(float)))
    elif isinstance(obj, str):
        try:
            walk(json.loads(obj), path + "<json>", out, depth + 1)
        except (ValueError, TypeError):
            pass  # a name: carries no number
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            walk(getattr(obj, f.name), f"{path}.{f.name}".lstrip("."), out, depth + 1)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            walk(v, f"{path}[{k}]", out, depth + 1)
    elif isinstance(obj, (tuple, list)) and not hasattr(obj, "_fields"):
        for i, v in enumerate(obj):
            walk(v, f"{path}[{i}]", out, depth + 1)
    elif hasattr(obj, "_fields"):  # NamedTuple
        for k in obj._fields:
            walk(getattr(obj, k), f"{path}.{k}".lstrip("."), out, depth + 1)
    else:
        flat = jax.tree_util.default_registry.flatten_one_level(obj)
        if flat is None:
            if callable(obj) or type(obj).__module__.startswith(("jaxopt", "cupjax.qp")):
                # a solver object (static QP backend): walk its plain attributes
                for k, v in sorted(getattr(obj, "__dict__", {}).items()):
                    if not callable(v):
                        walk(v, f"{path}.{k}", out, depth + 1)
                return out
            raise TypeError(f"cannot walk {path}: {type(obj).__name__}")
        children, aux = flat
        names = [s for s in getattr(obj, "__slots__", ()) if not s.startswith("_")]
        for i, c in enumerate(children):
            walk(c, f"{path}.{names[i] if i < len(names) else i}".lstrip("."), out, depth + 1)
        walk(aux, f"{path}<aux>", out, depth + 1)
    return out


def plant_truth(sc) -> list:
    """(path, value) of everything the plant knows."""
    out = walk(sc, "scenario")
    walk(kernel.kernel_params(sc), "kernel", out)
    R_oc, p_oc = sc.true_contact_in_object()
    walk(dict(true_mass=sc.true_mass, true_half_size=sc.true_half_size, true_cup=sc.true_cup(), R_oc=R_oc,
              p_oc=p_oc, block_start=sc.true_block_start()), "derived", out)
    return out


def leaks(params, sc) -> list[str]:
    """The controller leaves equal to a plant value that is neither known nor a listed coincidence."""
    known, truth = [], []
    for p, v in plant_truth(sc):
        (known if any(p == k or p.startswith(k + "[") for k in KNOWN) else truth).extend(
            (p, float(x)) for x in np.atleast_1d(v).ravel())
    kv = np.array([x for _, x in known])
    # a plant number equal (to float32 rounding) to a known one (e.g. the true contact point's x = the task's) is known
    truth = [(p, x) for p, x in truth if not any(math.isclose(abs(x), t, abs_tol=1e-15) for t in TRIVIAL)
             and not np.any(np.isclose(x, kv, rtol=1e-6, atol=0.0))]  # float32 copies of known values too
    tv = np.array([t for _, t in truth])
    found = []
    for cp, cv in walk(params):
        c = np.atleast_1d(cv).ravel()
        if c.size == 0:
            continue
        hit = np.isclose(c[:, None], tv[None, :], rtol=1e-9, atol=0.0) & (tv[None, :] != 0)
        for j in np.nonzero(hit.any(0))[0]:
            pp = truth[j][0]
            if (pp, cp, truth[j][1]) in COINCIDENCES:
                continue
            found.append(f"{cp} holds {truth[j][1]!r} = plant {pp}")
    return found


@pytest.fixture(scope="module")
def cup():
    return load_cup_model(None, TiltConfig().k, coords=TiltConfig().cup_coords)


PRESETS = [dict(block="wood", contact=c) for c in range(len(WOOD_CONTACT_X))] + [dict(block="metal")]
SEALS = ("box", "ring", "paper")


def _plants(preset):
    cfg = TiltConfig(**preset, **ERRORS)
    # the plant's own dynamics (hand, cup damping, F/T filter, contact solver) get odd values too:
    # the controller has no business with them, and they then match no controller constant
    sc = make_scenario(cfg)
    sc = sc.replace(size_scale=1.037, hand_tau=0.0413, hand_max_speed=0.517, hand_max_rate=3.91,
                    ft_lowpass_hz=10.7, contact_impratio=10.3, cup=dataclasses.replace(sc.cup, **ODD_DYNAMICS))
    return cfg, [sc, sc.replace(seal=ODD_SEAL, cup=dataclasses.replace(ODD_CUP, **ODD_DYNAMICS))]


@pytest.mark.parametrize("preset", PRESETS, ids=lambda p: f"{p['block']}{p.get('contact', '')}")
@pytest.mark.parametrize("seal", SEALS)
def test_task_holds_no_plant_value(preset, seal):
    """The controller's task (seal included) for every preset and seal option."""
    _, plants = _plants(preset)
    for sc in plants:
        task = make_task(sc, seal)
        found = leaks(task, sc)
        assert not found, "\n".join(found)
    a, b = (make_task(sc, seal) for sc in plants)
    for (pa, va), (pb, vb) in zip(walk(a), walk(b), strict=True):
        assert pa == pb
        np.testing.assert_array_equal(va, vb, err_msg=f"{pa} depends on the plant")


@pytest.mark.slow
@pytest.mark.parametrize("block", ["wood", "metal"])
@pytest.mark.parametrize("seal", SEALS)
def test_controller_params_hold_no_plant_value(block, seal, cup):
    """The whole ControllerParams (task, seal, cup model, plan, weights, preload target)."""
    cfg, plants = _plants(dict(block=block))
    cfg = dataclasses.replace(cfg, seal=seal)
    params = [make_controller(cfg, sc, cup=cup) for sc in plants]
    for p, sc in zip(params, plants):
        found = leaks(p, sc)
        assert not found, "\n".join(found)
    for (pa, va), (pb, vb) in zip(walk(params[0]), walk(params[1]), strict=True):
        assert pa == pb
        np.testing.assert_array_equal(va, vb, err_msg=f"{pa} depends on the plant")


def test_the_check_sees_a_leak():
    """A controller handed the plant's own seal is caught (the check can fail)."""
    sc = make_scenario(TiltConfig(block="metal", **ERRORS)).replace(seal=ODD_SEAL)
    task = make_task(sc, sc.seal)
    found = leaks(task, sc)
    assert any("mu" in f and "seal.mu" in f for f in found), found
    assert any("kappa" in f for f in found), found
    assert walk(task.seal) and any(p.endswith("vacuum_force") for p, _ in walk(task))


@pytest.mark.slow
def test_the_probes_controller_holds_only_the_stated_suction_beyond_the_nominal_one(cup):
    """With the scale probe the controller runs on ``ScaledCup(cup, ŝ, NOMINAL_PULL)``
    (``cupjax.core.cup_scale``): beyond the nominal controller it holds ŝ (identified from the
    probe's readings; a stand-in value here) and the cup's suction pull, the hardware's stated
    12 N (``paper-hardware/README.md``). Of the plant's values it adds only that pull, which
    the first plant's nominal cup law shares (12 N) and the second plant's odd cup (12.71 N)
    does not: the pull does not follow the plant."""
    import jax.numpy as jnp

    from cupjax.core import cup_scale as CS

    cfg, plants = _plants(dict(block="wood"))
    cfg = dataclasses.replace(cfg, seal="paper")
    added = []
    for sc in plants:
        p = make_controller(cfg, sc, cup=cup)
        ps = dataclasses.replace(p, cup=CS.ScaledCup(p.cup, jnp.asarray(1.0731), jnp.asarray(CS.NOMINAL_PULL)))
        base = {f.replace("cup.", "cup.cup.", 1) if f.startswith("cup.") else f for f in leaks(p, sc)}
        added.append([f for f in leaks(ps, sc) if f not in base])
    # the fitted law's pad Newton step count (PAD_ITERS = 12) is the same number by coincidence
    assert any(f.endswith("vacuum_force") for f in added[0]), added[0]
    assert all(f.startswith("cup.pull holds 12.0 = plant ") and f.endswith(("vacuum_force", "pad_iters"))
               for f in added[0]), added[0]
    assert all(f.endswith("pad_iters") for f in added[1]), added[1]

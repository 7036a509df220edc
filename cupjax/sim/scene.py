"""Scenario parameters of the simulated plant and the MuJoCo scene built from them.

A :class:`Scenario` holds everything the *plant* knows: the nominal task (block size,
mass, cup contact position, gripper length — what the controller is also told) and
the errors the controller is **not** told (table height offset, foam pad, mass and
size scaling, friction, cup stiffness scaling, the true cup law and seal limits,
sensor noise seed).  It is immutable and validated on construction: a bad value
raises ``ValueError`` naming the parameter.

The MJCF is generated from the scenario by :func:`build_mjcf` (never a hand-edited
file): a table plane at ``z = table_offset``, the block as a free body with friction,
a mocap "hand" body (the flange) tracked through a first-order lag with rate limits
(``cupjax.sim.kernel.hand_step``), the contact site C' on the block's top face (on the
pad, when there is one), and a flange site where the wrist sensor sits.  The cup
itself is the force element of ``cupjax.sim.cup_truth`` applied each physics step.

World frame: z up, the block centre at ``(0, 0, table_offset + l_z)``, its pivot edge
at ``x = +l_x`` (tilting is a positive rotation about world +y).  SI units.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from cupjax.core.seal import RingSeal
from cupjax.core.spatial import matrix_to_quat, quat_to_matrix, so3_exp
from cupjax.sim.cup_fitted import PAD_ITERS, FittedCupParams
from cupjax.sim.cup_law import CupParams, plant_cup_params
from cupjax.sim.cup_truth import CupTruthParams

__all__ = [
    "R_CONTACT",
    "WOOD_CONTACT_X",
    "Scenario",
    "build_mjcf",
    "build_model",
    "PAPER_CUP_SEAL",
    "ANALYTIC_CUP_SEAL",
    "plant_seal",
    "PAD_MODULUS",
    "pad_compliance",
]

#: rotation of the contact frame C' in the object frame on the top face (z into the object)
R_CONTACT = np.diag([1.0, -1.0, -1.0])

#: cup x positions (m) on the wooden cube's top face: task_normal (index 0) and
#: task_normal_contact1..6 (indices 1..6) of the paper's hardware tasks
WOOD_CONTACT_X = (0.02304, 0.01536, 0.00768, 0.0, -0.00768, -0.01536, -0.02304)


def _true_ring_seal() -> RingSeal:
    # μ = 0.8 gives |f_x| ≤ 5.5 N at zero push (the paper's box bound, 4.5 N, lies inside);
    # κ = 5.5 N gives |τ_x,y| ≤ π r κ / √2 = 0.152 N·m, enough for > 40° of bending.
    return RingSeal(mu=0.8, vacuum_force=12.0, radius=0.01245, kappa=5.5, length_scale=0.01245)


#: The plant seal chosen for the real-cup law (docs/plant.md §Seal against the real samples): the
#: tightest ring holding all 1357 kept real calibration samples (``scripts/plant_seal.py``:
#: μ 0.3013, V 29.42 N, κ 2.026 N at r = 12.45 mm), rounded outward.  V = 12 N cannot hold them:
#: 28 pull 12.3–18.8 N.
PAPER_CUP_SEAL = RingSeal(mu=0.31, vacuum_force=30.0, radius=0.01245, kappa=2.1, length_scale=0.01245)

#: The plant seal of the analytic law (``cup_truth``): μ 0.8, V 12 N, κ 5.5 N (docs/plant.md §4).
ANALYTIC_CUP_SEAL = _true_ring_seal()


#: Young's modulus (Pa) of the simulated foam pad: a soft flexible polyurethane foam (such
#: foams span about 10–100 kPa).  The value puts the paper's 8 mm pad under the cup's 12.45 mm
#: lip at 3000 N/m axially: E = 3000 N/m · 8 mm / (π · 12.45² mm²) = 49.3 kPa.
PAD_MODULUS = 3000.0 * 0.008 / (math.pi * 0.01245**2)


def pad_compliance(thickness, modulus, radius):
    """Series compliance of a foam pad of ``thickness`` (m) and Young's modulus ``modulus``
    (Pa) under the cup's lip of ``radius`` (m): a layer compressed by a rigid disc of area
    A = π r², axial ``t / (E A)`` (m/N) and in bending about a lip diameter
    ``t / (E I)`` = 4 t / (E A r²) (rad/(N·m), I = π r⁴ / 4).  Linear in the thickness (no
    pad, no compliance); works on floats and traced arrays.  Returns (axial, bending)."""
    area = math.pi * radius**2
    axial = thickness / (modulus * area)
    return axial, 4.0 * axial / radius**2


def plant_seal(cup: CupParams) -> RingSeal:
    """The plant's true seal that goes with a cup law (the one place that pairs them):
    :data:`PAPER_CUP_SEAL` (the ring holding every real calibration sample) for the law fitted to
    the real cup (``FittedCupParams``), :data:`ANALYTIC_CUP_SEAL` for the analytic law."""
    if isinstance(cup, FittedCupParams):
        return PAPER_CUP_SEAL
    if isinstance(cup, CupTruthParams):
        return ANALYTIC_CUP_SEAL
    raise ValueError(f"Scenario.cup must be a CupTruthParams or a FittedCupParams, got {type(cup).__name__}")


@dataclass(frozen=True)
class Scenario:
    """One simulated experiment (SI units).  Use :meth:`wood` / :meth:`metal` presets.

    Nominal task (the controller knows these):
      block: preset name; half_size (m) of the block; mass (kg);
      contact_position (m): cup contact point on the top face in the object frame;
      gripper_length (m): flange to the undeformed cup lip (C = H·(I, (0,0,L)));
      start_compression (m): the start hand pose compresses the nominal cup by this.
    Errors (unknown to the controller):
      table_offset (m): true table height minus nominal (the paper: ±2 mm);
      pad_thickness (m), pad_modulus (Pa): compliant foam pad on the top face (paper: 8 mm
        foam), a layer of Young's modulus E under the cup's lip: its stiffness E π r² / t falls
        with its thickness t (:func:`pad_compliance`; default :data:`PAD_MODULUS`);
      mass_scale, size_scale (–): true mass / size = nominal × scale;
      friction (–): block–table Coulomb coefficient;
      cup_stiffness_scale (–): multiplies the cup's elastic energy;
      cup: the true cup law: ``CupTruthParams`` (analytic) or ``FittedCupParams`` (fitted to the
        real cup); default ``cup_law.plant_cup_params()`` (``cup_law.DEFAULT_PLANT_CUP``);
      seal: the true (ring) seal limits; None (default): the cup law's own, :func:`plant_seal`
        (the fitted law gets :data:`PAPER_CUP_SEAL`, the analytic law :data:`ANALYTIC_CUP_SEAL`);
        :meth:`replace` with a new ``cup`` and no ``seal`` gives the new law's seal;
      sensor_seed: noise seed of the wrist sensor.
    Sensor: ft_lowpass_hz (Hz): the F/T's on-board first-order low-pass filter (the Net F/T
      firmware offers one); 0 = off (raw samples).
    Rates (s): physics_dt, control_dt (the controller's period), sensor_dt (F/T rate),
      robot_dt (robot feedback rate).  Hand: hand_tau (s) first-order lag (40 ms: a robot
      fed one target per 0.1 s control period moves there smoothly; with 10 ms the hand
      jumped each step's 3 mm in ≈ 30 ms and the cup's damping (10 N·s/m) put 1–4 N
      transients on a 108 g block, enough to slide its pivot),
      hand_max_speed (m/s), hand_max_rate (rad/s).
    Contact model (MuJoCo soft contacts): contact_cone "pyramidal" | "elliptic",
      contact_impratio (–, ≥ 1: larger makes friction harder, less creep), contact_solimp
      (MuJoCo solimp dmin, dmax, width (m)).  The defaults keep the original plant; the
      tilt experiment uses elliptic cones with impratio 10 and solimp (0.99, 0.9999, 0.001),
      which cut the pivot edge's creep over a 60° tilt from 4.7 mm to 0.2 mm.
    """

    block: str = "wood"
    half_size: tuple[float, float, float] = (0.0384, 0.0384, 0.0384)
    mass: float = 0.108
    contact_position: tuple[float, float, float] = (0.02304, 0.0, 0.0384)
    gripper_length: float = 0.124
    start_compression: float = 0.016
    table_offset: float = 0.0
    pad_thickness: float = 0.0
    pad_modulus: float = PAD_MODULUS
    mass_scale: float = 1.0
    size_scale: float = 1.0
    friction: float = 1.0
    cup_stiffness_scale: float = 1.0
    cup: CupParams = field(default_factory=plant_cup_params)
    seal: RingSeal | None = None
    sensor_seed: int = 0
    ft_lowpass_hz: float = 0.0
    physics_dt: float = 0.001
    control_dt: float = 0.1
    sensor_dt: float = 0.001
    robot_dt: float = 0.004
    hand_tau: float = 0.04
    hand_max_speed: float = 0.5
    hand_max_rate: float = 4.0
    contact_cone: str = "pyramidal"
    contact_impratio: float = 1.0
    contact_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)

    # ------------------------------------------------------------------ presets
    @classmethod
    def wood(cls, contact: int = 0, **kw) -> Scenario:
        """The paper's 76.8 mm, 108 g wooden cube; ``contact`` 0 = task_normal, 1..6 = contact1..6."""
        if not 0 <= int(contact) < len(WOOD_CONTACT_X):
            raise ValueError(f"contact must be 0..{len(WOOD_CONTACT_X) - 1}, got {contact}")
        return cls(block="wood", half_size=(0.0384, 0.0384, 0.0384), mass=0.108,
                   contact_position=(WOOD_CONTACT_X[int(contact)], 0.0, 0.0384), **kw)

    @classmethod
    def metal(cls, **kw) -> Scenario:
        """The paper's 54.5 × 62 × 50 mm, 0.978 kg metal block (task_heavy)."""
        return cls(block="metal", half_size=(0.02725, 0.031, 0.025), mass=0.978,
                   contact_position=(0.013625, 0.0, 0.025), **kw)

    def replace(self, **kw) -> Scenario:
        """A copy with ``kw`` changed; a new ``cup`` without a ``seal`` brings its own seal (:func:`plant_seal`)."""
        if "cup" in kw and "seal" not in kw:
            kw["seal"] = None
        return dataclasses.replace(self, **kw)

    # ------------------------------------------------------------------ validation
    def __post_init__(self):
        def finite(name, v):
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"Scenario.{name} must be a number, got {v!r}") from None
            if not math.isfinite(x):
                raise ValueError(f"Scenario.{name} must be finite, got {x}")
            return x

        def positive(name, v):
            x = finite(name, v)
            if x <= 0:
                raise ValueError(f"Scenario.{name} must be positive, got {x}")
            return x

        for name in ("half_size", "contact_position"):
            v = getattr(self, name)
            if len(tuple(v)) != 3:
                raise ValueError(f"Scenario.{name} must have 3 entries, got {len(tuple(v))}")
            for i, x in enumerate(v):
                (positive if name == "half_size" else finite)(f"{name}[{i}]", x)
        for name in ("mass", "gripper_length", "pad_modulus", "mass_scale", "size_scale", "cup_stiffness_scale",
                     "physics_dt", "control_dt", "sensor_dt", "robot_dt", "hand_tau", "hand_max_speed",
                     "hand_max_rate", "start_compression"):
            positive(name, getattr(self, name))
        for name in ("table_offset",):
            x = finite(name, getattr(self, name))
            if abs(x) > 0.05:
                raise ValueError(f"Scenario.table_offset={x} m is implausible (|offset| > 50 mm); give metres")
        if self.contact_cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"Scenario.contact_cone must be 'pyramidal' or 'elliptic', got {self.contact_cone!r}")
        if not finite("contact_impratio", self.contact_impratio) >= 1.0:
            raise ValueError(f"Scenario.contact_impratio must be ≥ 1, got {self.contact_impratio}")
        si = tuple(float(x) for x in self.contact_solimp)
        if len(si) != 3 or not (0 < si[0] <= si[1] < 1 and si[2] > 0):
            raise ValueError(f"Scenario.contact_solimp must be (dmin, dmax, width) with 0 < dmin ≤ dmax < 1, width > 0; got {self.contact_solimp}")
        lp = finite("ft_lowpass_hz", self.ft_lowpass_hz)
        if lp < 0 or (lp > 0 and lp * float(self.sensor_dt) > 0.5):
            raise ValueError(f"Scenario.ft_lowpass_hz={lp} must be 0 (off) or below the sensor's Nyquist rate "
                             f"{0.5 / float(self.sensor_dt)} Hz")
        f = finite("friction", self.friction)
        if f < 0:
            raise ValueError(f"Scenario.friction must be ≥ 0, got {f}")
        t = finite("pad_thickness", self.pad_thickness)
        if t < 0:
            raise ValueError(f"Scenario.pad_thickness must be ≥ 0, got {t}")
        h = 2 * self.half_size[2] * self.size_scale
        if t >= h:
            raise ValueError(f"Scenario.pad_thickness={t} m is not thinner than the block ({h} m tall)")
        cx, cy, cz = self.contact_position
        lx, ly, lz = self.half_size
        if abs(cx) > lx or abs(cy) > ly:
            raise ValueError(f"Scenario.contact_position {self.contact_position} is off the top face (half size {self.half_size})")
        if abs(cz - lz) > 1e-9:
            raise ValueError(f"Scenario.contact_position z={cz} must be on the top face z = half_size[2] = {lz}")
        if not float(self.control_dt) >= float(self.physics_dt):
            raise ValueError(f"Scenario.control_dt={self.control_dt} must be ≥ physics_dt={self.physics_dt}")
        for name in ("control_dt", "sensor_dt", "robot_dt"):
            r = float(getattr(self, name)) / float(self.physics_dt)
            if abs(r - round(r)) > 1e-6:
                raise ValueError(f"Scenario.{name}={getattr(self, name)} must be a multiple of physics_dt={self.physics_dt}")
        if float(self.physics_dt) > 0.002:
            raise ValueError(f"Scenario.physics_dt={self.physics_dt} s is too large for the stiff cup (≤ 2 ms)")
        if not isinstance(self.cup, (CupTruthParams, FittedCupParams)):
            raise ValueError("Scenario.cup must be a CupTruthParams or a FittedCupParams")
        self.cup.validate()
        if self.seal is None:
            object.__setattr__(self, "seal", plant_seal(self.cup))
        if not isinstance(self.seal, RingSeal):
            raise ValueError("Scenario.seal must be a RingSeal (the plant's true seal model)")
        for name in ("mu", "vacuum_force", "radius", "kappa"):
            positive(f"seal.{name}", getattr(self.seal, name))
        if int(self.sensor_seed) != self.sensor_seed:
            raise ValueError(f"Scenario.sensor_seed must be an integer, got {self.sensor_seed}")

    # ------------------------------------------------------------------ derived (truth)
    @property
    def true_half_size(self) -> np.ndarray:
        """True half sizes (m)."""
        return np.asarray(self.half_size, float) * float(self.size_scale)

    @property
    def true_mass(self) -> float:
        return float(self.mass) * float(self.mass_scale)

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return int(round(self.control_dt / self.physics_dt))

    def true_cup(self) -> CupParams:
        """The cup law the plant applies: the scenario's cup, stiffness scaled, in series with the pad.

        The pad (:func:`pad_compliance`, thickness t, modulus E) is a linear spring of
        stiffness k_p = E π r² / t (N/m) in series axially, and k_pb = k_p r²/4 (N·m/rad) in
        series in bending (r = seal radius).  Analytic law: its k_z, k_b (and k_c) are
        replaced by the series values; fitted law: the exact series combination (an inner
        minimisation over the pad's deformation, ``cup_fitted.sealed_energy``).
        """
        c_ax, c_b = pad_compliance(float(self.pad_thickness), float(self.pad_modulus), float(self.seal.radius))
        if isinstance(self.cup, FittedCupParams):
            import jax.numpy as jnp

            cup = self.cup.replace(stiffness_scale=jnp.asarray(float(self.cup.stiffness_scale) * float(self.cup_stiffness_scale)))
            if self.pad_thickness > 0:
                cup = cup.replace(pad_compliance=jnp.asarray([c_ax, c_b, c_b]), pad_iters=PAD_ITERS)
            return cup
        cup = dataclasses.replace(self.cup, stiffness_scale=float(self.cup.stiffness_scale) * float(self.cup_stiffness_scale))
        if self.pad_thickness > 0:
            kz = float(cup.k_axial) * float(cup.stiffness_scale)
            kb = float(cup.k_bend) * float(cup.stiffness_scale)
            fz = 1.0 / (1.0 + kz * c_ax)  # = k_p / (k_z + k_p)
            fb = 1.0 / (1.0 + kb * c_b)
            cup = dataclasses.replace(cup, k_axial=float(cup.k_axial) * fz, k_bend=float(cup.k_bend) * fb,
                                      k_couple=float(cup.k_couple) * math.sqrt(fb * 1.0))
        return cup

    def true_contact_in_object(self) -> tuple[np.ndarray, np.ndarray]:
        """(R_oc, p_oc): true contact frame C' in the true object frame (on the pad if any)."""
        lz = self.true_half_size[2]
        p = np.array([self.contact_position[0], self.contact_position[1], lz + self.pad_thickness])
        return R_CONTACT.copy(), p

    def true_block_start(self) -> np.ndarray:
        """qpos (7,) of the block at rest on the true table: position (m) + quaternion w-first."""
        return np.array([0.0, 0.0, self.table_offset + self.true_half_size[2], 1.0, 0.0, 0.0, 0.0])

    # ------------------------------------------------------------------ nominal (controller-known)
    def nominal_object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, p) of the block on the nominal table (what the controller assumes at t = 0)."""
        return np.eye(3), np.array([0.0, 0.0, self.half_size[2]])

    def nominal_contact_in_object(self) -> tuple[np.ndarray, np.ndarray]:
        """(R_oc, p_oc) of the task's contact frame (nominal; no pad)."""
        return R_CONTACT.copy(), np.asarray(self.contact_position, float)

    def start_hand_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(p (m), q w-first) of the flange at the start: nominal C' with ``start_compression``.

        g_C' = g_o·g_oc (nominal), g_C = g_C'·(I, (0, 0, −c))⁻¹, g_h = g_C·g_hc⁻¹.
        """
        Ro, po = self.nominal_object_pose()
        Roc, poc = self.nominal_contact_in_object()
        Rc1 = Ro @ Roc
        pc1 = Ro @ poc + po
        # C' in C is (I, (0,0,-c)): C = C' ∘ (I, (0,0,+c))
        pC = pc1 + Rc1 @ np.array([0.0, 0.0, self.start_compression])
        RC = Rc1
        ph = pC - RC @ np.array([0.0, 0.0, self.gripper_length])

        return ph, np.asarray(matrix_to_quat(RC))


def _f(x) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.atleast_1d(x))


def build_mjcf(sc: Scenario, fixture: bool = False) -> str:
    """MJCF text of the scene.  ``fixture=True``: the block is replaced by a fixed body
    carrying the contact site (the calibrated point of the self-supervised collection)."""
    lx, ly, lz = sc.true_half_size
    R_oc, p_oc = sc.true_contact_in_object()

    q_oc = np.asarray(matrix_to_quat(R_oc))
    mu = float(sc.friction)
    ph, qh = sc.start_hand_pose()
    bpos = sc.true_block_start()[:3]
    pad = ""
    if sc.pad_thickness > 0:
        pad = (f'<geom name="pad" type="box" pos="0 0 {lz + sc.pad_thickness / 2:.10g}" '
               f'size="{lx:.10g} {ly:.10g} {sc.pad_thickness / 2:.10g}" contype="0" conaffinity="0" '
               f'mass="0" rgba="0.9 0.9 0.3 1"/>')
    if fixture:
        body = f"""
    <body name="fixture" pos="{_f(bpos)}">
      <geom name="fixture" type="box" size="{lx:.10g} {ly:.10g} {lz:.10g}" contype="0" conaffinity="0" rgba="0.5 0.5 0.5 1"/>
      <site name="contact" pos="{_f(p_oc)}" quat="{_f(q_oc)}" size="0.003"/>
    </body>"""
    else:
        body = f"""
    <body name="block" pos="{_f(bpos)}">
      <freejoint name="block"/>
      <geom name="block" type="box" size="{lx:.10g} {ly:.10g} {lz:.10g}" mass="{sc.true_mass:.10g}"
            friction="{mu:.10g} 0.005 0.0001" rgba="0.7 0.5 0.3 1"/>
      {pad}
      <site name="contact" pos="{_f(p_oc)}" quat="{_f(q_oc)}" size="0.003"/>
    </body>"""
    return f"""<mujoco model="cupjax_{sc.block}{'_fixture' if fixture else ''}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{sc.physics_dt:.10g}" gravity="0 0 -9.81" integrator="Euler" cone="{sc.contact_cone}" impratio="{sc.contact_impratio:.10g}"
          solver="Newton" iterations="50" ls_iterations="20" tolerance="1e-10"/>
  <default><geom solref="0.01 1" solimp="{' '.join(f'{x:.10g}' for x in sc.contact_solimp)}"/></default>
  <worldbody>
    <geom name="table" type="plane" pos="0 0 {sc.table_offset:.10g}" size="0.5 0.5 0.01"
          friction="{mu:.10g} 0.005 0.0001" rgba="0.8 0.8 0.8 1"/>{body}
    <body name="hand" mocap="true" pos="{_f(ph)}" quat="{_f(qh)}">
      <site name="flange" size="0.004"/>
      <geom name="gripper" type="cylinder" fromto="0 0 0 0 0 {sc.gripper_length:.10g}" size="0.006"
            contype="0" conaffinity="0" rgba="0.3 0.3 0.9 0.5"/>
    </body>
  </worldbody>
</mujoco>
"""


def build_model(sc: Scenario, fixture: bool = False):
    """Compile the scene into a ``mujoco.MjModel``."""

    return mujoco.MjModel.from_xml_string(build_mjcf(sc, fixture))


def pivot_tilt_commands(sc: Scenario, final_angle: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop flange targets rotating the start pose rigidly about the *nominal* pivot edge.

    A simple kinematic rule (not the controller): target k (1..steps) is the start flange
    pose rotated by ``k·final_angle/steps`` (rad) about the world +y axis through the
    nominal pivot edge ``(l_x, 0, 0)``.  Returns positions (steps, 3) m and w-first
    quaternions (steps, 4).
    """

    p0, q0 = sc.start_hand_pose()
    R0 = np.asarray(quat_to_matrix(q0))
    pivot = np.array([sc.half_size[0], 0.0, 0.0])
    ps, qs = [], []
    for k in range(1, int(steps) + 1):
        Ry = np.asarray(so3_exp(np.array([0.0, final_angle * k / steps, 0.0])))
        ps.append(pivot + Ry @ (p0 - pivot))
        qs.append(np.asarray(matrix_to_quat(Ry @ R0)))
    return np.array(ps), np.array(qs)

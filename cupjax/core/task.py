"""A manipulation task as a pytree, and the loader of the paper's task JSON files.

A :class:`Task` is everything the estimator and the controller know about the
scene (SI, frames of ``docs/conventions.md``):

* the rigid object: mass (kg), inertia about its centre of mass (kg·m², object
  axes), half sizes (m), centre of mass in the object frame (m);
* the cup contact frame C' on the object, ``g_oc`` (object frame);
* the environment point contacts: positions in the object frame (m), the
  environment's surface normal at each in **world** axes (pointing into the
  object, e.g. the table's +z), a static mode per contact (``"sticking"`` or
  ``"sliding"``) and, for sliding ones, the sliding direction in the contact
  tangent plane (unit 2-vector in the contact frame, see ``cupjax.core.contacts``);
* the table height ``table_z`` (m, world), the friction coefficient μ, the
  gripper length L (m, flange to undeformed cup lip) and the seal model
  (``cupjax.core.seal.BoxSeal`` / ``RingSeal``).

The world frame of a task loaded from the paper's files is the paper's *task
origin* frame: z up, table top at z = 0, the block initially centred above the
origin.  ``TaskFile.origin`` (m) is that origin in the robot base frame (the
shell converts robot poses with it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from cupjax.core import seal as _seal
from cupjax.core.spatial import Pose

__all__ = ["Task", "TaskFile", "load_task", "load_task_file", "box_task", "REQUIRED_KEYS"]

STICKING = "sticking"
SLIDING = "sliding"


@dataclass(frozen=True)
class Task:
    """Scene description (see module doc).  Array leaves; ``env_modes`` is static."""

    mass: jnp.ndarray  # () kg
    inertia: jnp.ndarray  # (3, 3) kg m², about the COM in object axes
    half_sizes: jnp.ndarray  # (3,) m
    com: jnp.ndarray  # (3,) m, object frame
    oc_R: jnp.ndarray  # (3, 3) rotation of C' in O
    oc_p: jnp.ndarray  # (3,) m, origin of C' in O
    env_points: jnp.ndarray  # (nc, 3) m, object frame
    env_normals: jnp.ndarray  # (nc, 3) world axes, unit, pointing into the object
    slide_dirs: jnp.ndarray  # (nc, 2) unit, contact tangent frame (used by sliding contacts)
    table_z: jnp.ndarray  # () m
    mu: jnp.ndarray  # () environment friction coefficient
    gripper_length: jnp.ndarray  # () m
    seal: Any  # BoxSeal / RingSeal pytree
    env_modes: tuple[str, ...] = field(default=(), metadata=dict(static=True))

    @property
    def g_oc(self) -> Pose:
        return Pose(self.oc_R, self.oc_p)

    @property
    def n_contacts(self) -> int:
        return len(self.env_modes)

    def initial_object_pose(self) -> Pose:
        """The block at rest on the table, axes aligned with the world (m)."""
        return Pose(jnp.eye(3), jnp.stack([jnp.zeros(()), jnp.zeros(()), self.table_z + self.half_sizes[2]]))


jax.tree_util.register_dataclass(
    Task,
    data_fields=["mass", "inertia", "half_sizes", "com", "oc_R", "oc_p", "env_points", "env_normals",
                 "slide_dirs", "table_z", "mu", "gripper_length", "seal"],
    meta_fields=["env_modes"],
)


def _box_inertia(m, h):
    a, b, c = (2 * np.asarray(h, float)) ** 2
    return m / 12.0 * np.diag([b + c, a + c, a + b])


def box_task(
    mass: float,
    half_sizes: ArrayLike,
    cup_position: ArrayLike,
    cup_rotation: ArrayLike=((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    env_points: ArrayLike=None,
    *,
    mu: float = 1.0,
    gripper_length: float = 0.124,
    table_z: float = 0.0,
    seal: Any=None,
    env_modes: tuple[str, ...] | None = None,
    slide_dirs: ArrayLike=None,
) -> Task:
    """A box on the table (SI).  Default environment contacts: the two bottom corners of
    the +x edge (the pivot edge), normals +z, both sticking; default seal: the paper's box."""
    h = np.asarray(half_sizes, float)
    if h.shape != (3,) or np.any(h <= 0):
        raise ValueError(f"half_sizes must be 3 positive lengths (m), got {half_sizes}")
    if env_points is None:
        env_points = [[h[0], h[1], -h[2]], [h[0], -h[1], -h[2]]]
    env_points = np.asarray(env_points, float).reshape(-1, 3)
    nc = env_points.shape[0]
    env_modes = tuple([STICKING] * nc) if env_modes is None else tuple(env_modes)
    if len(env_modes) != nc or any(m not in (STICKING, SLIDING) for m in env_modes):
        raise ValueError(f"env_modes must be {nc} of 'sticking'/'sliding', got {env_modes}")
    R = np.asarray(cup_rotation, float)
    if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"cup_rotation must be a proper rotation matrix, got {R.tolist()}")
    slide = np.tile([1.0, 0.0], (nc, 1)) if slide_dirs is None else np.asarray(slide_dirs, float).reshape(nc, 2)
    return Task(
        mass=jnp.asarray(float(mass)),
        inertia=jnp.asarray(_box_inertia(mass, h)),
        half_sizes=jnp.asarray(h),
        com=jnp.zeros(3),
        oc_R=jnp.asarray(R),
        oc_p=jnp.asarray(np.asarray(cup_position, float)),
        env_points=jnp.asarray(env_points),
        env_normals=jnp.tile(jnp.array([0.0, 0.0, 1.0]), (nc, 1)),
        slide_dirs=jnp.asarray(slide / np.linalg.norm(slide, axis=1, keepdims=True)),
        table_z=jnp.asarray(float(table_z)),
        mu=jnp.asarray(float(mu)),
        gripper_length=jnp.asarray(float(gripper_length)),
        seal=_seal.PAPER_BOX if seal is None else seal,
        env_modes=env_modes,
    )


REQUIRED_KEYS = (
    "object_mass", "object_lx", "object_ly", "object_lz", "fric_coef", "finger_contact_position",
    "finger_contact_rotm", "gripper_length", "env_contact1", "env_contact2", "origin", "object_trajectory",
)


@dataclass(frozen=True)
class TaskFile:
    """A loaded paper task file (SI): the :class:`Task` plus the plan data it carries.

    origin: (3,) m, the task origin in the robot base frame.
    trajectory_p: (T, 3) m, desired object position per step (task-origin frame).
    trajectory_q: (T, 4) desired object orientation per step (w-first).
    start_p, start_q: the recorded robot start pose (flange, robot base frame, m / w-first), if any.
    extra: the remaining keys, unconverted.
    """

    task: Task
    origin: np.ndarray
    trajectory_p: np.ndarray
    trajectory_q: np.ndarray
    start_p: np.ndarray | None
    start_q: np.ndarray | None
    extra: dict


def _vec(d, key, n, path):
    a = np.asarray(d[key], float).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: key {key!r} must hold {n} finite numbers, got {d[key]!r}")
    return a


def load_task_file(path: str | Path, *, seal: Any=None, env_modes: tuple[str, ...] | None = None) -> TaskFile:
    """Load a paper task JSON (mm, kg, quaternions w-first) into SI.

    Refuses files with missing keys (naming them), non-finite numbers, a non-rotation
    ``finger_contact_rotm``, contact points off the box, or sizes that look like metres.
    """
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a JSON object at top level")
    missing = [k for k in REQUIRED_KEYS if k not in d]
    if missing:
        raise ValueError(f"{path}: task file is missing key(s) {missing}")
    mm = 1e-3
    mass = float(d["object_mass"])
    if not np.isfinite(mass) or mass <= 0:
        raise ValueError(f"{path}: object_mass must be positive (kg), got {d['object_mass']!r}")
    h_mm = np.array([float(d[k]) for k in ("object_lx", "object_ly", "object_lz")])
    if not np.all(np.isfinite(h_mm)) or np.any(h_mm <= 0):
        raise ValueError(f"{path}: object half sizes must be positive (mm), got {h_mm}")
    if np.all(h_mm < 1.0):
        raise ValueError(f"{path}: object half sizes {h_mm} look like metres; the file format is mm")
    L_mm = float(d["gripper_length"])
    if not (10.0 < L_mm < 2000.0):
        raise ValueError(f"{path}: gripper_length {L_mm} is not a plausible length in mm")
    cup_p = _vec(d, "finger_contact_position", 3, path) * mm
    R = np.asarray(d["finger_contact_rotm"], float)
    if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{path}: finger_contact_rotm is not a rotation matrix: {d['finger_contact_rotm']!r}")
    e1 = _vec(d, "env_contact1", 3, path) * mm
    e2 = _vec(d, "env_contact2", 3, path) * mm
    h = h_mm * mm
    for name, p in (("finger_contact_position", cup_p), ("env_contact1", e1), ("env_contact2", e2)):
        if np.any(np.abs(p) > h + 1e-6):
            raise ValueError(f"{path}: {name} {p / mm} mm lies outside the box of half sizes {h_mm} mm")
    mu = float(d["fric_coef"])
    if not np.isfinite(mu) or mu < 0:
        raise ValueError(f"{path}: fric_coef must be ≥ 0, got {d['fric_coef']!r}")
    traj = np.asarray(d["object_trajectory"], float)
    if traj.ndim != 2 or traj.shape[0] != 7 or not np.all(np.isfinite(traj)):
        raise ValueError(f"{path}: object_trajectory must be 7 rows (x, y, z mm, qw, qx, qy, qz), "
                         f"got shape {traj.shape}")
    origin = _vec(d, "origin", 3, path) * mm
    task = box_task(mass, h, cup_p, R, [e1, e2], mu=mu, gripper_length=L_mm * mm, table_z=0.0, seal=seal,
                    env_modes=env_modes)
    start_p = start_q = None
    if "actual_start" in d:
        s = np.asarray(d["actual_start"], float).reshape(-1)
        if s.shape == (7,):
            start_p, start_q = s[:3] * mm, s[3:]
    q = traj[3:].T
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    extra = {k: v for k, v in d.items() if k not in REQUIRED_KEYS and k != "actual_start"}
    return TaskFile(task, origin, traj[:3].T * mm, q, start_p, start_q, extra)


def load_task(path: str | Path, **kw) -> Task:
    """Load a paper task JSON as a :class:`Task` (SI).  See :func:`load_task_file`."""
    return load_task_file(path, **kw).task

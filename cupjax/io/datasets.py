"""The cup dataset's files: the paper's calibration JSON and bags (mm, N·mm) and cupjax's own
orbax checkpoints (SI).  The pytree itself, :class:`cupjax.core.cup.CupDataset`, lives in the
core; this module converts files to and from it (units converted here, at the edge).

    ds = read_paper_json(path)                      # the paper's calibration (mm, N·mm) → SI
    save_dataset(ds, "data/cup_dataset"); ds = load_dataset("data/cup_dataset")
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from cupjax.core import spatial
from cupjax.core.cup import CupDataset, rows_text, validate_cup_arrays
from cupjax.io.bags import pair_by_time, read_bag
from cupjax.io.checkpoint import is_checkpoint, load_arrays, save_arrays

__all__ = ["read_dataset", "load_dataset", "save_dataset", "read_paper_json", "read_calibration_bags"]


def read_dataset(data: str | Path | list[str | Path], *, option: str = "dataset") -> CupDataset:
    """A :class:`CupDataset` from any of its files: the paper's calibration JSON (mm, N·mm), an
    orbax ``CupDataset`` checkpoint directory (SI), or a list of calibration ``.bag`` files.
    ValueError naming ``option`` and the path otherwise."""
    paths = [Path(d) for d in ([data] if isinstance(data, (str, Path)) else data)]
    if paths and all(p.suffix == ".bag" for p in paths):
        return read_calibration_bags(paths)
    if len(paths) != 1:
        raise ValueError(f"{option} takes one JSON file or checkpoint, or a list of .bag files; got {data}")
    p = paths[0]
    if p.suffix == ".json":
        return read_paper_json(p)
    if is_checkpoint(p):
        return load_dataset(p)
    raise ValueError(f"{option} {p}: not a .json file, a .bag list, or a CupDataset checkpoint directory")


# -- the paper's hardware files (mm, N·mm) ------------------------------------------
def read_paper_json(path: str | Path, *, wrench: str = "tool") -> CupDataset:
    """Load the paper's ``cup_calibration.json`` (mm, N·mm) into our convention (SI).

    The file's columns are samples; rows ``ref_cartesians`` (x, y, z mm, quaternion
    w, x, y, z), ``ref_contact_wrenches`` and ``ref_wrenches`` (N, N·mm). Worked out
    from the data (``docs/cup_model.md``, ``scripts/cup_convention.py``):
    ``ref_cartesians`` is the pose ``(R_q, p_q)`` of the **undeformed tool frame in the
    contact frame** (both z towards the hand at rest), ``ref_wrenches`` is the wrench
    the hand applies to the cup at the tool point (the cup lip, gripper length included)
    in tool axes, and ``ref_contact_wrenches = Ad(R_q, p_q) · ref_wrenches`` (exact to
    1e-10). Our convention (C z towards the object, W = object on cup) is then
    ``X = S·(−R_qᵀ p_q, log R_qᵀ)`` and ``W = −S·ref_wrenches`` with
    ``S = diag(−1, 1, −1)`` on each 3-block (the calibration robot's flange turned
    180° about y). ``wrench="contact"`` first maps ``ref_contact_wrenches`` back through
    the same transform (same result up to rounding, a cross-check).
    """

    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read the paper's calibration JSON: {e}") from e
    need = {"ref_cartesians": 7, "ref_wrenches": 6, "ref_contact_wrenches": 6}
    missing = [k for k in need if k not in raw]
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing} (has {sorted(raw)})")
    arr = {}
    for k, rows in need.items():
        try:
            a = np.asarray(raw[k], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {k!r} is not a numeric table: {e}") from e
        if a.ndim != 2 or a.shape[0] != rows:
            raise ValueError(f"{path}: {k!r} must have {rows} rows (one per coordinate), got shape {a.shape}")
        bad = np.nonzero(~np.all(np.isfinite(a), axis=0))[0]
        if bad.size:
            raise ValueError(f"{path}: {k!r} has NaN/Inf in sample(s) {rows_text(bad)}")
        arr[k] = a.T
    n = {a.shape[0] for a in arr.values()}
    if len(n) != 1:
        raise ValueError(f"{path}: the tables have different sample counts {sorted(n)}")
    cart = arr["ref_cartesians"]
    qn = np.linalg.norm(cart[:, 3:], axis=1)
    if np.any(np.abs(qn - 1) > 1e-3):
        raise ValueError(f"{path}: non-unit quaternions in sample(s) {rows_text(np.nonzero(np.abs(qn - 1) > 1e-3)[0])}")
    to_si = np.r_[1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3]
    Rq = np.asarray(spatial.quat_to_matrix(cart[:, 3:]))
    pq = cart[:, :3] * 1e-3
    if wrench == "tool":
        Wt = arr["ref_wrenches"] * to_si
    elif wrench == "contact":
        inv = spatial.pose_inverse(spatial.Pose(Rq, pq))
        Wt = np.asarray(spatial.transform_wrench(inv, arr["ref_contact_wrenches"] * to_si))
    else:
        raise ValueError(f"wrench must be 'tool' or 'contact', got {wrench!r}")
    Rt = np.swapaxes(Rq, -1, -2)
    S = np.diag([-1.0, 1.0, -1.0])
    p = -np.einsum("nij,nj->ni", Rt, pq) @ S.T
    th = np.asarray(spatial.so3_log(Rt)) @ S.T
    f = -Wt[:, :3] @ S.T
    tq = -Wt[:, 3:] @ S.T
    meta = {"source": str(path), "format": "paper cup_calibration.json", "wrench": wrench,
            "convention": "X = S(-R^T p, log R^T), W = -S ref_wrenches, S = diag(-1,1,-1); docs/cup_model.md"}
    return CupDataset(np.c_[p, th], np.c_[f, tq], meta)

def read_calibration_bags(
    paths: str | Path | list[str | Path],
    *,
    reference: tuple[Any, Any] | None = None,
    wrench_bias: Any = None,
    pose_topic: str = "position",
    wrench_topic: str = "wrench",
    torque_scale: float = 1.0,
    sensor_offset_m: float = 0.0,
    tool_offset_m: float = 0.165,
    max_dt: float = 0.05,
) -> CupDataset:
    """Pair the raw self-supervised calibration bags' poses and wrenches (best effort).

    Each bag has ``position`` (PoseStamped: the robot tool pose in ``world``, mm,
    flange pointing down) and ``wrench`` (WrenchStamped, ``ft_tool`` frame). Samples are
    paired by header stamp (≤ ``max_dt`` s). Per bag:

    * ``X = deformation(g_tool, g_ref)``: the reference pose (the undeformed cup on the
      stuck point) in the current tool frame, i.e. ``C' = g_ref``, ``C = g_tool``. The
      bags do not record the calibrated stuck point, so ``reference`` (position mm,
      w-first quaternion, world) defaults to the bag's first pose — then X is the
      displacement relative to that start, **not** the paper's absolute deformation.
      ``tool_offset_m`` moves both frames along the recorded frame's z axis first
      (``g_C = g_recorded · (I, (0, 0, tool_offset_m))``): the recorded pose is the
      flange — the rotation runs pivot about a point 0.164–0.167 m along it.
    * ``W = (f, τ·torque_scale) − bias`` moved by ``sensor_offset_m`` along the tool z
      axis (moment about the cup lip); ``bias`` defaults to the bag's first wrench. The
      recorded torques are N·m (|τ| ≤ 0.54 with |f| ≤ 15 N; the README's "N·mm" does
      not fit them), hence ``torque_scale = 1``.

    See ``docs/cup_model.md`` for what could and could not be established.
    """

    if isinstance(paths, (str, Path)):
        paths = [paths]
    Xs, Ws = [], []
    for bag in paths:
        tr = read_bag(bag, [pose_topic, wrench_topic])
        P, Wt = tr[pose_topic], tr[wrench_topic]
        ia, ib = pair_by_time(P.t, Wt.t, max_dt)
        if ia.size == 0:
            raise ValueError(f"{bag}: no pose/wrench pairs within {max_dt} s")
        tool = spatial.Pose(jnp.eye(3), jnp.array([0.0, 0.0, tool_offset_m]))
        g = spatial.pose_compose(spatial.pose_from_quat(P.position[ia] * 1e-3, P.quat[ia]), tool)
        if reference is None:
            gref = spatial.pose_from_quat(P.position[0] * 1e-3, P.quat[0])
        else:
            gref = spatial.pose_from_quat(np.asarray(reference[0], float) * 1e-3, np.asarray(reference[1], float))
        gref = spatial.pose_compose(gref, tool)
        gref = spatial.Pose(jnp.broadcast_to(gref.R, g.R.shape), jnp.broadcast_to(gref.p, g.p.shape))
        Xs.append(np.asarray(spatial.deformation(g, gref)))
        w = Wt.wrench[ib] * np.r_[1.0, 1.0, 1.0, torque_scale, torque_scale, torque_scale]
        bias = w[0] if wrench_bias is None else np.asarray(wrench_bias, float)
        w = w - bias
        shift = spatial.Pose(np.eye(3), np.array([0.0, 0.0, -sensor_offset_m]))
        Ws.append(np.asarray(spatial.transform_wrench(shift, w)))
    meta = {"source": [str(p) for p in paths], "format": "paper calibration bags",
            "reference": "first pose" if reference is None else [list(map(float, reference[0])), list(map(float, reference[1]))],
            "wrench_bias": "first wrench" if wrench_bias is None else list(map(float, wrench_bias)),
            "sensor_offset_m": sensor_offset_m, "tool_offset_m": tool_offset_m}
    return CupDataset(np.concatenate(Xs), np.concatenate(Ws), meta)

# -- checkpoints -----------------------------------------------------------------------
def save_dataset(ds: CupDataset, path: str | Path, *, overwrite: bool = True) -> Path:
    """Save as an orbax checkpoint directory (atomic; SI units; see :mod:`cupjax.io.checkpoint`)."""

    meta = dict(ds.meta)
    meta.setdefault("units", {"X": ["m", "m", "m", "rad", "rad", "rad"], "W": ["N", "N", "N", "N·m", "N·m", "N·m"]})
    arrays = {"X": np.asarray(ds.X), "W": np.asarray(ds.W)}
    if ds.slips_recorded:  # orbax cannot store a zero-size array: "none slipped" is the header's
        meta["slips_recorded"] = True
        if len(ds.slipped_X):
            arrays.update(slipped_X=np.asarray(ds.slipped_X), slipped_W=np.asarray(ds.slipped_W))
    return save_arrays(path, arrays, kind="CupDataset", meta=meta, overwrite=overwrite)

def load_dataset(path: str | Path) -> CupDataset:
    """Load a checkpoint written by :func:`save_dataset`; validates like the constructor.

    Raises ``ValueError`` naming the problem (not a checkpoint, missing keys X/W, wrong
    shape, NaN rows, mm instead of m, N·mm instead of N·m).
    """

    arrays, meta = load_arrays(path, kind="CupDataset", required=("X", "W"))
    X, W = validate_cup_arrays(arrays["X"], arrays["W"], what=f"CupDataset checkpoint {path}")
    none = np.zeros((0, 6)) if meta.get("slips_recorded") else None  # recorded, none slipped / not recorded
    return CupDataset(X, W, meta, arrays.get("slipped_X", none), arrays.get("slipped_W", none))

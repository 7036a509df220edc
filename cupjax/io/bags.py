"""ROS 1 bag reading (no ROS needed): PoseStamped and WrenchStamped topics as numpy arrays.

An imperative-shell module: it opens files and returns plain numpy arrays, **in the
recorder's own units** (the paper's bags use mm and N·mm on the calibration topics,
while the ``/netft/data`` driver topic of ``sensorNoise.bag`` is in N and N·m) —
converting is the caller's job (e.g. :func:`cupjax.io.datasets.read_calibration_bags`). The one
convention change made here: quaternions are reordered from ROS's ``(x, y, z, w)`` to
cupjax's w-first ``(w, x, y, z)`` (``docs/conventions.md``).

>>> from cupjax.io.bags import read_bag
>>> tracks = read_bag("calibration/sensorNoise.bag", ["/netft/data"])
>>> tracks["/netft/data"].wrench.shape     # (N, 6): force (3), torque (3)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import NamedTuple

import numpy as np
from rosbags.highlevel import AnyReader

__all__ = ["BagError", "PoseTrack", "WrenchTrack", "read_bag", "read_topic", "list_topics", "pair_by_time"]

POSE_TYPES = {"geometry_msgs/msg/PoseStamped"}
WRENCH_TYPES = {"geometry_msgs/msg/WrenchStamped"}


class PoseTrack(NamedTuple):
    """Poses of one PoseStamped topic, in the recorder's units (the paper: mm).

    ``t`` (N,) header stamps (s, float64 since the epoch); ``t_bag`` (N,) the bag's receive
    times (s); ``position`` (N, 3); ``quat`` (N, 4) **w-first**; ``frame_id`` of the first
    message; ``seq`` (N,) header sequence numbers.
    """

    t: np.ndarray
    t_bag: np.ndarray
    position: np.ndarray
    quat: np.ndarray
    frame_id: str
    seq: np.ndarray


class WrenchTrack(NamedTuple):
    """Wrenches of one WrenchStamped topic, in the recorder's units.

    ``t``, ``t_bag``, ``seq`` as in :class:`PoseTrack`; ``force`` (N, 3), ``torque`` (N, 3);
    ``wrench`` is the (N, 6) concatenation ``(f, τ)``.
    """

    t: np.ndarray
    t_bag: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    frame_id: str
    seq: np.ndarray

    @property
    def wrench(self) -> np.ndarray:
        return np.concatenate([self.force, self.torque], axis=-1)


class BagError(ValueError):
    """A file that is not a readable ROS 1 bag (empty, truncated, or another format); the
    message is one line and names the file."""


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


@contextmanager
def _reader(paths: Sequence[Path]):
    """rosbags' ``AnyReader`` over ``paths``; any failure of the reader itself (empty file,
    damaged index of a truncated bag, wrong file magic, a message that does not
    deserialize) becomes a :class:`BagError` naming the file(s)."""

    names = ", ".join(str(p) for p in paths)
    try:
        r = AnyReader(list(paths))
        r.open()
    except Exception as e:  # rosbags raises its own error classes (and struct/Unicode errors)
        raise BagError(f"{names}: not a readable ROS 1 bag ({_one_line(e)})") from e
    try:
        yield r
    except ValueError:
        raise
    except Exception as e:
        raise BagError(f"{names}: reading the bag failed ({_one_line(e)}); the file may be truncated") from e
    finally:
        with suppress(Exception):  # closing a damaged reader must not mask the error above
            r.close()


def _as_paths(path: str | Path | Iterable[str | Path]) -> list[Path]:
    if isinstance(path, (str, Path)):
        paths = [Path(path)]
    else:
        paths = [Path(p) for p in path]
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"bag file not found: {p}")
    return paths


def list_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """``{topic: (message type, message count)}`` of a bag."""
    with _reader(_as_paths(path)) as r:
        out: dict[str, tuple[str, int]] = {}
        for c in r.connections:
            typ, n = out.get(c.topic, (c.msgtype, 0))
            out[c.topic] = (typ, n + c.msgcount)
        return out


def read_bag(
    path: str | Path | Iterable[str | Path], topics: Sequence[str] | None = None
) -> dict[str, PoseTrack | WrenchTrack]:
    """Read PoseStamped / WrenchStamped topics of one bag (or several bags merged in time).

    ``topics``: the topics to read (default: every PoseStamped and WrenchStamped topic).
    Raises ``ValueError`` naming the requested topics that the bag lacks (and listing the
    ones it has), or a requested topic whose type is neither PoseStamped nor WrenchStamped.
    Values are returned in the recorder's units; quaternions w-first.
    """
    paths = _as_paths(path)
    with _reader(paths) as r:
        available: dict[str, str] = {c.topic: c.msgtype for c in r.connections}
        if topics is None:
            wanted = [t for t, typ in available.items() if typ in POSE_TYPES | WRENCH_TYPES]
        else:
            wanted = list(topics)
            missing = [t for t in wanted if t not in available]
            if missing:
                have = ", ".join(f"{t!r} ({typ})" for t, typ in sorted(available.items()))
                raise ValueError(
                    f"bag {', '.join(str(p) for p in paths)} has no topic(s) {missing}; it has: {have}"
                )
            bad = [t for t in wanted if available[t] not in POSE_TYPES | WRENCH_TYPES]
            if bad:
                raise ValueError(
                    f"topic(s) {[(t, available[t]) for t in bad]} are neither "
                    "geometry_msgs/PoseStamped nor geometry_msgs/WrenchStamped"
                )
        rows: dict[str, list] = {t: [] for t in wanted}
        frames: dict[str, str] = {}
        conns = [c for c in r.connections if c.topic in rows]
        for conn, t_bag, raw in r.messages(connections=conns):
            msg = r.deserialize(raw, conn.msgtype)
            h = msg.header
            stamp = h.stamp.sec + 1e-9 * h.stamp.nanosec
            frames.setdefault(conn.topic, h.frame_id)
            seq = getattr(h, "seq", -1)
            if conn.msgtype in POSE_TYPES:
                p, q = msg.pose.position, msg.pose.orientation
                rows[conn.topic].append((stamp, 1e-9 * t_bag, seq, p.x, p.y, p.z, q.w, q.x, q.y, q.z))
            else:
                f, tq = msg.wrench.force, msg.wrench.torque
                rows[conn.topic].append((stamp, 1e-9 * t_bag, seq, f.x, f.y, f.z, tq.x, tq.y, tq.z))
    out: dict[str, PoseTrack | WrenchTrack] = {}
    for topic in wanted:
        is_pose = available[topic] in POSE_TYPES
        a = np.asarray(rows[topic], dtype=np.float64).reshape(-1, 10 if is_pose else 9)
        order = np.argsort(a[:, 1], kind="stable")  # receive order across merged bags
        a = a[order]
        common = dict(t=a[:, 0], t_bag=a[:, 1], frame_id=frames.get(topic, ""), seq=a[:, 2].astype(np.int64))
        if is_pose:
            out[topic] = PoseTrack(position=a[:, 3:6], quat=a[:, 6:10], **common)
        else:
            out[topic] = WrenchTrack(force=a[:, 3:6], torque=a[:, 6:9], **common)
    return out


def read_topic(path: str | Path | Iterable[str | Path], topic: str) -> PoseTrack | WrenchTrack:
    """One topic of :func:`read_bag`."""
    return read_bag(path, [topic])[topic]


def pair_by_time(t_a: np.ndarray, t_b: np.ndarray, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Pair each sample of ``t_a`` with the nearest-in-time sample of ``t_b`` (both s, sorted).

    Returns index arrays ``(ia, ib)`` of the pairs whose time difference is ≤ ``max_dt`` (s);
    each ``t_b`` sample is used at most once (the closest ``t_a`` wins).
    """
    t_a, t_b = np.asarray(t_a, float), np.asarray(t_b, float)
    if t_b.size == 0 or t_a.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    j = np.clip(np.searchsorted(t_b, t_a), 1, len(t_b) - 1) if len(t_b) > 1 else np.zeros(len(t_a), int)
    if len(t_b) > 1:
        left = j - 1
        use_left = np.abs(t_a - t_b[left]) <= np.abs(t_a - t_b[j])
        j = np.where(use_left, left, j)
    dt = np.abs(t_a - t_b[j])
    ok = dt <= max_dt
    ia, ib, dt = np.nonzero(ok)[0], j[ok], dt[ok]
    # keep one a per b: the closest
    order = np.lexsort((dt, ib))
    ia, ib = ia[order], ib[order]
    first = np.ones(len(ib), bool)
    first[1:] = ib[1:] != ib[:-1]
    ia, ib = ia[first], ib[first]
    s = np.argsort(ia)
    return ia[s], ib[s]

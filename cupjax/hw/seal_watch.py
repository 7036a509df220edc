"""Seal loss from the wrist wrench alone (no vacuum sensor needed).

Physics (``docs/hardware.md`` §Seal loss from the wrench).  While the cup is sealed the
vacuum pulls it onto the object with ``V = ΔP · A`` (≈ 12 N for the paper's 25 mm
Buna-N cup) and the bellows carry whatever the object and the hand exchange: the
axial force ``F_z`` on the flange (flange z points along the cup towards the object,
``docs/conventions.md``; ``F_z > 0`` is a pull, ``< 0`` a push) can be a pull of up to
about ``V`` or a push.  When the seal breaks the pull is gone at once: either the cup
leaves the surface (the pull collapses to ≈ 0) or it stays pressed and pushes with the
compression the vacuum had been holding (the simulated plant: ``F_z`` from +0.1 N to
−10 N within 50 ms, its sensor low-passed at 10 Hz).  Either way ``F_z`` **drops** by
a large fraction of ``V`` within tens of milliseconds, while a quasi-static hand moving
at ≤ 250 mm/s changes it by ``k_z · v · τ`` (≈ 1.7 N/mm × 25 mm in 0.1 s only at the loop's
speed limit, far less at the tilt's few mm/s).  A cup that was bent and pushing when the
seal went (the simulated metal block's preload: F_z ≈ −8 N, 0.3 N·m of bending) instead
lets its **bending torque** spring back: τ_xy jumps by ≈ 1 N·m while F_z changes by 5 N.

The detector: at every new wrench sample (time ``t``, s) the **drop**
``d = max(F_z over [t − window_s, t)) − F_z(t)`` and the **bending release**
``b = max |τ_xy(t) − τ_xy(t_j)|`` over the same samples, where the reference always
includes the previous sample (so sparse recordings are judged on consecutive samples, a
conservative test).  Seal loss is declared when ``d ≥ drop_n`` or ``b ≥ bend_nm`` has
held on every sample since a time ``≥ confirm_s`` ago (taking the onset at the last sample before the
first one that met it: on a sparse stream one sample suffices).  Latency and false-alarm
rate on the simulated plant's seal breaks and on the paper's recordings: the table in
``docs/hardware.md`` (``scripts/seal_watch_eval.py``).  Plain numpy, O(window) per sample.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["SealWatchConfig", "SealWatch", "detect_seal_loss"]


@dataclass(frozen=True)
class SealWatchConfig:
    """Seal-loss detector settings (SI).

    drop_n: the axial-force drop that means seal loss (N); default 0.5 × the paper cup's
        12 N vacuum force (the paper's runs change F_z by at most 4.5 N between samples).
    bend_nm: the bending-torque change that means seal loss (N·m; the paper's runs change
        τ_xy by at most 0.28 N·m between samples, in a run saturating the sensor).
    window_s: how far back the reference maximum looks (s).
    confirm_s: how long the drop must persist before it is declared (s; 3 cycles at 250 Hz).

    The cup axis is the flange z axis (``docs/conventions.md``): F_z is wrench[2], the
    bending torques wrench[3:5], N and N·m.
    """

    drop_n: float = 6.0
    bend_nm: float = 0.4
    window_s: float = 0.1
    confirm_s: float = 0.012

    def __post_init__(self) -> None:
        for name in ("drop_n", "bend_nm", "window_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SealWatchConfig.{name} must be positive and finite, got {v}")
        if not (math.isfinite(self.confirm_s) and self.confirm_s >= 0):
            raise ValueError(f"SealWatchConfig.confirm_s must be ≥ 0 (s), got {self.confirm_s}")


class SealWatch:
    """Streaming detector (see the module doc).  ``update(t, wrench) -> bool`` (latched True)."""

    def __init__(self, config: SealWatchConfig | None = None) -> None:
        self.cfg = config or SealWatchConfig()
        self._hist: deque[tuple[float, float, float, float]] = deque()
        self._prev_t: float | None = None
        self._onset: float | None = None
        self.lost = False
        self.detected_at: float | None = None
        self.last_drop = 0.0
        self.last_bend = 0.0

    def update(self, t: float, wrench) -> bool:
        """Feed one valid sample at time ``t`` (s, increasing); True once seal loss is declared."""
        if self.lost:
            return True
        w = np.asarray(wrench, dtype=np.float64)
        f, tx, ty = float(w[2]), float(w[3]), float(w[4])
        t = float(t)
        if not all(math.isfinite(x) for x in (f, tx, ty, t)):
            return False  # the loop's own checks deal with non-finite samples
        h = self._hist
        while len(h) > 1 and h[0][0] < t - self.cfg.window_s:  # keep at least the previous sample
            h.popleft()
        drop = bend = 0.0
        for _, fj, txj, tyj in h:
            drop = max(drop, fj - f)
            bend = max(bend, math.hypot(tx - txj, ty - tyj))
        self.last_drop, self.last_bend = drop, bend
        if drop >= self.cfg.drop_n or bend >= self.cfg.bend_nm:
            if self._onset is None:
                self._onset = self._prev_t if self._prev_t is not None else t
            if t - self._onset >= self.cfg.confirm_s - 1e-12:
                self.lost = True
                self.detected_at = t
                return True
        else:
            self._onset = None
        h.append((t, f, tx, ty))
        self._prev_t = t
        return False


def detect_seal_loss(t: np.ndarray, wrench: np.ndarray, config: SealWatchConfig | None = None) -> float | None:
    """Run :class:`SealWatch` over a recorded stream (``t`` (N,) s, ``wrench`` (N, 6) N and N·m,
    flange frame); the time of the first declaration (s) or None."""
    w = SealWatch(config)
    for ti, wi in zip(np.asarray(t, float), np.asarray(wrench, float), strict=True):
        if w.update(ti, wi):
            return float(ti)
    return None

"""The plant's seal against the paper's real calibration samples (docs/plant.md §Seal).

Every kept real sample of ``cup_calibration.json`` was held by the real seal, so the plant's
seal must contain all of them.  This script carries each sample to the constrained wrench
``λ_c = T_c(X) W`` (``cupjax.io.datasets.read_paper_json``; equal to ``S·ref_contact_wrenches`` with
``S = diag(−1, 1, −1)`` per 3-block, checked here), then reports

* the tightest ring (``cupjax.core.seal_id.tightest_ring``) at the paper's V = 12 N, and how many
  samples no ring of that V can contain (pull ≥ V);
* the tightest ring with V free (the smallest friction cross-section over the samples);
* the margins of the real samples under a given seal (default: the current plant seal,
  ``cupjax.sim.scene.Scenario().seal``) and under the tightest rings.

    python scripts/plant_seal.py [--data FILE] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT = HERE.parent.parent / "shared" / "data" / "paper-hardware" / "calibration" / "cup_calibration.json"


def seal_dict(s) -> dict:
    return {k: float(getattr(s, k)) for k in ("mu", "vacuum_force", "radius", "kappa")}


def margins(seal, lam) -> dict:
    import jax.numpy as jnp

    from cupjax.core.seal import margin

    m = np.asarray(margin(seal, jnp.asarray(lam)))
    return dict(min_margin_N=float(m.min()), outside=int(np.sum(m < 0)), p1_margin_N=float(np.percentile(m, 1)),
                median_margin_N=float(np.median(m)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT, help="the paper's cup_calibration.json (mm, N·mm)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    if not a.data.is_file():
        print(f"plant_seal: --data {a.data} not found", file=sys.stderr)
        return 2
    import jax

    jax.config.update("jax_enable_x64", True)
    from cupjax.core.seal_id import CUP_RADIUS, contact_wrenches, tightest_ring
    from cupjax.io.datasets import read_paper_json
    from cupjax.sim.scene import Scenario

    ds = read_paper_json(a.data)
    lam = contact_wrenches(ds.X, ds.W)
    raw = json.loads(a.data.read_text())
    S = np.r_[-1.0, 1.0, -1.0, -1.0, 1.0, -1.0]
    cw = np.asarray(raw["ref_contact_wrenches"], float).T * np.r_[1, 1, 1, 1e-3, 1e-3, 1e-3]
    out = dict(n=len(lam), check_ref_contact_wrenches_max_abs=float(np.abs(lam - S * cw).max()),
               range_min=lam.min(0).round(5).tolist(), range_max=lam.max(0).round(5).tolist())
    s12, i12 = tightest_ring(lam, CUP_RADIUS, vacuum_force=12.0)
    sfree, ifree = tightest_ring(lam, CUP_RADIUS)
    plant = Scenario().seal
    out.update(tightest_V12=dict(seal=seal_dict(s12), **i12),
               tightest_free_V=dict(seal=seal_dict(sfree), **ifree),
               plant_seal=dict(seal=seal_dict(plant), **margins(plant, lam)))
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{out['n']} real samples; λ_c vs S·ref_contact_wrenches: {out['check_ref_contact_wrenches_max_abs']:.1e}")
    for k in ("tightest_V12", "tightest_free_V", "plant_seal"):
        d = out[k]
        s = d["seal"]
        print(f"{k:16s} μ {s['mu']:.4f}  V {s['vacuum_force']:.3f} N  κ {s['kappa']:.4f} N  r {s['radius'] * 1e3:.2f} mm"
              f"  min margin {d['min_margin_N']:.3f} N  outside {d['outside']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The controller's identified seals on a collection, judged against the plant's true seal.

    python scripts/identify_seal.py [--data DIR] [--json] [--write]

Identifies the ring and the box (``cupjax.core.seal_id.identify``) from the kept and slipped
samples of ``--data`` (default: the shipped ``data/analytic_seal_dataset``), then — evaluation only,
the controller never sees it — measures them against the plant's true seal (the one that goes
with the collection's plant cup law, ``scene.plant_seal``; the law named in its metadata,
``meta["scenario"]["cup"]["law"]``, analytic when absent): the true margins of
the kept and slipped records, whether the identified ring lies inside the true one, and the
true margin at the 64 corners of the identified box (negative: a corner the true seal does not
hold).  ``--write`` stores both identifications in the collection's folder
(``identified_seals.json``, :mod:`cupjax.io.seals`), where the controller's set-up reads them
instead of identifying again (the shipped ``data/analytic_seal_dataset`` carries them).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="CupDataset checkpoint with a slip record")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--write", action="store_true", help="store the identifications in the collection's folder")
    a = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from cupjax.core import seal_id
    from cupjax.core.seal import margin
    from cupjax.io.datasets import load_dataset
    from cupjax.io.seals import identified
    from cupjax.paths import shipped_analytic_seal_dataset
    from cupjax.sim.cup_law import plant_cup_params
    from cupjax.sim.scene import plant_seal

    path = a.data or shipped_analytic_seal_dataset()
    try:
        ds = load_dataset(path)
        lk, ls = seal_id.seal_samples(ds)
    except (FileNotFoundError, ValueError) as e:
        print(f"identify_seal: --data {path}: {e}", file=sys.stderr)
        return 2
    law = ((ds.meta or {}).get("scenario") or {}).get("cup", {}).get("law", "analytic")
    true = plant_seal(plant_cup_params(law))
    mt = lambda s, lam: np.asarray(margin(s, jnp.asarray(lam)))  # noqa: E731
    out = dict(data=str(path), plant_cup=law, kept=len(lk), slipped=len(ls),
               true_margin_kept_min_N=float(mt(true, lk).min()),
               true_margin_slipped_N=np.percentile(mt(true, ls), [0, 50, 100]).round(4).tolist())
    for model in ("ring", "box"):
        r = identified(path, ds, model, write=a.write)
        d = dict(sigma_N=r.sigma, delta_N=r.delta, report=r.report)
        for k, s in (("fit", r.fit), ("seal", r.seal)):
            d[k] = {f: np.asarray(getattr(s, f)).round(6).tolist() for f in
                    (("mu", "vacuum_force", "radius", "kappa") if model == "ring" else ("lb", "ub"))}
        if model == "ring":
            s = r.seal
            d["inside_true_ring"] = bool(float(s.mu) <= float(true.mu) and float(s.vacuum_force) <= float(true.vacuum_force)
                                         and float(s.kappa) <= float(true.kappa))
        else:
            corners = np.array(list(itertools.product(*zip(np.asarray(r.seal.lb), np.asarray(r.seal.ub)))))
            m = mt(true, corners)
            d["true_margin_at_corners_min_N"] = float(m.min())
            d["corners_outside_true"] = int(np.sum(m < 0))
        out[model] = d
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

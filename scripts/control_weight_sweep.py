"""The control QP's cup-force change weight (``ControlWeights.Q_dl_cup[:3]``, J/N²) swept over
the simulated tilts: the wooden cube and the metal block, on the analytic and the fitted plant
cup (docs/estimation_control.md, "The wrench-change weight").

    python scripts/control_weight_sweep.py --fitted-dataset DIR [--weights 1e-4,1e-2] [--seal-margin N | --seal-margin-sigmas C]
        [--init-height observe|off] [--only-fitted] [--out FILE.json]

``--fitted-dataset``: a collection from the fitted plant (``cupjax collect --plant-cup fitted``,
with its slip record): the controller's cup model *and* its identified seal on the fitted plant,
as on hardware.  Without it only the analytic-plant rows run.  Every other setting is
``cupjax tilt``'s default, except ``--seal-margin`` (``ControlWeights.seal_margin``, N in the
seal's scaled space; default ``experiments.config.controller_weights``: σ̂ of the identified seal) and ``--init-height`` (``TiltConfig.init_height``) when given.  Prints one markdown table (final angle, estimate, worst estimation
error, QP failures, how it ended) and writes the rows as JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cupjax

DEFAULT_WEIGHTS = (1e-4, 2.5e-3, 5e-3, 1e-2, 2e-2, 5e-2)


def _weights(text: str) -> tuple[float, ...]:
    try:
        w = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--weights must be comma-separated numbers (J/N²), got {text!r}") from None
    if not w or not all(x > 0 for x in w):
        raise argparse.ArgumentTypeError(f"--weights must be positive (J/N²), got {text!r}")
    return w


def scenarios(fitted_dataset: str | None, only_fitted: bool = False) -> list[tuple[str, dict]]:
    rows = [] if only_fitted else [("analytic, wood", dict(plant_cup="analytic")),
                                   ("analytic, metal", dict(plant_cup="analytic", block="metal"))]
    if fitted_dataset:
        d = dict(plant_cup="fitted", dataset=fitted_dataset, seal_data=fitted_dataset)
        rows += [("fitted, wood", d), ("fitted, metal", dict(d, block="metal"))]
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fitted-dataset", type=str, default=None,
                    help="collection from the fitted plant (CupDataset checkpoint with slips): the fitted rows' cup "
                         "model and seal data (default: no fitted rows)")
    ap.add_argument("--weights", type=_weights, default=DEFAULT_WEIGHTS,
                    help="cup-force change weights to sweep (J/N², comma-separated)")
    ap.add_argument("--seal-margin", type=float, default=None,
                    help="the control QP's seal margin (N in the seal's scaled space; default: "
                         "experiments.config.controller_weights, σ̂ of the identified seal)")
    ap.add_argument("--seal-margin-sigmas", type=float, default=None,
                    help="the seal margin as a multiple of each scenario's identified-seal σ̂ (–; instead of "
                         "--seal-margin; default: experiments.config.SEAL_MARGIN_SIGMAS)")
    ap.add_argument("--init-height", choices=("observe", "off", "table", "pad"), default=None,
                    help="the controller's height handling (default: cupjax tilt's)")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default=None,
                    help="where the controller's stiffness K comes from (TiltConfig.stiffness_from; default cupjax tilt's)")
    ap.add_argument("--only-fitted", action="store_true", help="run the fitted-plant rows only")
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    a = ap.parse_args(argv)
    if a.seal_margin is not None and not 0 <= a.seal_margin <= 10:
        print(f"--seal-margin must lie in [0, 10] N (seal's scaled space), got {a.seal_margin}", file=sys.stderr)
        return 2
    if a.seal_margin_sigmas is not None and (a.seal_margin is not None or not 0 < a.seal_margin_sigmas <= 10):
        print(f"--seal-margin-sigmas must lie in (0, 10] and excludes --seal-margin, got {a.seal_margin_sigmas}",
              file=sys.stderr)
        return 2
    if a.only_fitted and not a.fitted_dataset:
        print("--only-fitted needs --fitted-dataset DIR", file=sys.stderr)
        return 2
    if a.fitted_dataset and not Path(a.fitted_dataset).is_dir():
        print(f"--fitted-dataset: {a.fitted_dataset} is not a directory (a CupDataset checkpoint)", file=sys.stderr)
        return 2
    cupjax.configure()
    import jax.numpy as jnp
    from tqdm import tqdm

    from cupjax.experiments.config import SEAL_MARGIN_SIGMAS, TiltConfig, controller_weights
    from cupjax.experiments.tilt import run_tilt

    extra = {k: v for k, v in (("init_height", a.init_height), ("stiffness_from", a.stiffness_from)) if v is not None}
    jobs = [(name, dict(kw, **extra), q) for name, kw in scenarios(a.fitted_dataset, a.only_fitted) for q in a.weights]
    rows = []
    for name, kw, q in tqdm(jobs, desc="tilts", unit="tilt"):
        cfg = TiltConfig(**kw)
        base = controller_weights(cfg)  # the defaults: the seal margin follows the identified seal's σ̂
        if a.seal_margin is not None:
            base = dataclasses.replace(base, seal_margin=jnp.asarray(a.seal_margin))
        elif a.seal_margin_sigmas is not None:  # the default margin is SEAL_MARGIN_SIGMAS·σ̂: rescale it
            base = dataclasses.replace(base, seal_margin=base.seal_margin * (a.seal_margin_sigmas / SEAL_MARGIN_SIGMAS))
        w = dataclasses.replace(base, Q_dl_cup=base.Q_dl_cup.at[:3].set(jnp.asarray(q)))
        s = run_tilt(cfg, ctl_weights=w).summary()
        rows.append(dict(scenario=name, weight=q, seal_margin=float(base.seal_margin), **{k: s[k] for k in (
            "final_angle_deg", "estimated_final_angle_deg", "max_abs_estimation_error_deg", "qp_failures",
            "seal_lost", "stop_reason", "steps")}))
    print(f"init height {a.init_height or 'default'}")
    print("| plant, block | seal margin (N) | Q_dl force (J/N²) | final (°) | estimate (°) | max est. error (°) | QP failures | end |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        end = ("seal lost" if r["seal_lost"] else f"STOP {r['stop_reason']} at step {r['steps']}"
               if r["stop_reason"] else f"{r['steps']} steps")
        print(f"| {r['scenario']} | {r['seal_margin']:.3g} | {r['weight']:g} | {r['final_angle_deg']:.2f} | {r['estimated_final_angle_deg']:.2f} "
              f"| {r['max_abs_estimation_error_deg']:.2f} | {r['qp_failures']} | {end} |")
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

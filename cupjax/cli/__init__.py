"""The command line: ``cupjax <verb> [options]``.

Each verb lives in its own module ``cupjax.cli.<verb>`` exposing ``main`` (a
function whose annotated, documented parameters tyro turns into options) and a
one-line ``SUMMARY``.  Verbs are imported when
run (``importlib``), not at start-up, so ``cupjax --help`` does not import JAX's solvers or MuJoCo.
"""

from __future__ import annotations

import importlib
import sys

import tyro

from cupjax._version import __version__
from cupjax.config import configure, low_latency_cpu

# verb -> (module, one-line summary shown by `cupjax --help`)
VERBS: dict[str, tuple[str, str]] = {
    "tilt": ("cupjax.cli.tilt", "closed-loop block tilt on the simulated plant (the main job); final angle (deg), errors, forces (N)"),
    "fit": ("cupjax.cli.fit", "fit the local cup model on a dataset; cross-validated errors (mm, deg)"),
    "collect": ("cupjax.cli.collect", "self-supervised cup dataset collection on the simulated plant; slips detected and discarded"),
    "replay": ("cupjax.cli.replay", "replay a recorded run (paper hardware bag or cupjax run log) through the estimator; tilt (deg) vs the paper's"),
    "run": ("cupjax.cli.run", "real-time loop on EGM + Net F/T, the MuJoCo plant, or loopback fakes; timing (ms), faults, run log"),
    "sweep": ("cupjax.cli.sweep", "robustness sweep of closed-loop tilts on the MJX plant (vmapped, sharded); success fraction, scenarios/s"),
    "sensitivity": ("cupjax.cli.sensitivity", "d(final tilt (rad), peak forces (N))/d(scenario) by forward-mode autodiff through the closed loop, vs finite differences"),
    "calibrate": ("cupjax.cli.calibrate", "recover table offset (mm) and cup stiffness scale from a logged run by least squares through the MJX plant"),
    "baseline": ("cupjax.cli.baseline", "open-loop baseline (paper §7.4): max-margin wrench plan + cup inversion, no feedback; angle (deg), forces (N), offline (s)"),
    "bench": ("cupjax.cli.bench", "speed of the jitted control step (ms) vs numpy+CVXOPT, per component, per QP backend, vmap throughput (steps/s)"),
}


def _usage() -> str:
    lines = ["usage: cupjax <verb> [options]   (cupjax <verb> --help for each verb's options)", "", "verbs:"]
    width = max(len(v) for v in VERBS)
    for verb, (_, summary) in VERBS.items():
        lines.append(f"  {verb.ljust(width)}  {summary}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in {"-h", "--help", "help"}:
        print(_usage())
        return 0
    if argv[0] in {"-V", "--version"}:
        print(__version__)
        return 0
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"cupjax: unknown verb {verb!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    # float64, the compile cache and the low-latency CPU settings precede the first JAX computation
    configure()
    low_latency_cpu()

    module = importlib.import_module(VERBS[verb][0])
    result = tyro.cli(module.main, args=rest, prog=f"cupjax {verb}", description=VERBS[verb][1])
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())

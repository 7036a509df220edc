"""The command line: ``cupjax <verb> [options]``.

Each verb lives in its own module ``cupjax.cli.<verb>`` exposing ``main`` (a
function whose annotated, documented parameters tyro turns into options) and a
one-line ``SUMMARY``.  Verbs are imported when
run (``importlib``), not at start-up, so ``cupjax --help`` does not import JAX's solvers or MuJoCo.
The options shared by several verbs are defined once, in :mod:`cupjax.cli.options`.

Errors: a bad command-line value (tyro's parse errors, :class:`~cupjax.cli.options.UsageError`
and the library's ``ValueError`` / ``FileNotFoundError`` raised while checking an option) is
printed here as one line, ``cupjax <verb>: <option> <value>: <what is expected>``, with exit
code 2 (``CUPJAX_TRACEBACK=1`` re-raises it instead).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import re
import sys
from collections.abc import Iterator

import tyro

from cupjax._version import __version__
from cupjax.cli.options import EXIT_CODES, EXIT_INTERRUPTED, EXIT_USAGE, UsageError
from cupjax.config import configure, low_latency_cpu

__all__ = ["VERBS", "UsageError", "main"]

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
    lines += ["", "results: --out DIR (or FILE.json) writes the JSON summary and any plot; --json prints the summary",
              "", "exit codes:"]
    lines += [f"  {code:<3d} {text}" for code, text in EXIT_CODES.items()]
    return "\n".join(lines)


def one_line(message: object) -> str:
    """``message`` on one line (newlines and runs of blanks collapsed)."""
    return re.sub(r"\s+", " ", str(message)).strip()


def _help_of(argument) -> str:
    """The help text of a tyro argument, without tyro's ``(default: …)`` tail ('' if none)."""
    h = getattr(getattr(argument, "lowered", None), "help", None)
    h = h() if callable(h) else h
    return re.sub(r"\s*\((default|required|sets|fixed)[^()]*\)\s*$", "", one_line(h or ""))


def _flag_of(argument) -> str:
    names = getattr(getattr(argument, "lowered", None), "name_or_flags", ()) or ()
    return str(names[0]) if names else "argument"


def _parse_error_line(verb: str, event) -> str:
    """One line for one of tyro's parse-error events (option, value, what is expected)."""
    from tyro import _errors as E

    if isinstance(event, E.InvalidChoice):
        return f"{_flag_of(event.argument)} {event.value!r}: expected one of {', '.join(event.choices)}"
    if isinstance(event, E.InstantiationFailure):
        a = event.argument
        if a is None:
            return one_line(event.message)
        metavar = getattr(a.lowered, "metavar", None) or "a value"
        return f"{_flag_of(a)}: {one_line(event.message)}; expected {metavar}: {_help_of(a)}"
    if isinstance(event, E.BadValue):
        a = event.argument
        metavar = getattr(a.lowered, "metavar", None) or "a value"
        return f"{_flag_of(a)}: missing value; expected {metavar}: {_help_of(a)}"
    if isinstance(event, E.MissingArgs):
        names = [f"{_flag_of(x.arg)} ({_help_of(x.arg)})" for x in event.missing_arguments]
        return f"missing required option {', '.join(names)}"
    if isinstance(event, E.UnrecognizedArgs):
        return f"unrecognised argument(s) {' '.join(event.tokens)} (cupjax {verb} --help lists the options)"
    return f"bad arguments ({type(event).__name__}; cupjax {verb} --help lists the options)"


@contextlib.contextmanager
def _one_line_parse_errors(verb: str) -> Iterator[None]:
    """Turn tyro's boxed parse errors into a :class:`UsageError` of one line (tyro's private,
    experimental hook; without it tyro's own message and exit code 2 stand)."""
    try:
        from tyro import _errors as E

        hook = E.on_parse_error
    except (ImportError, AttributeError):  # another tyro: its own error box, still exit 2
        yield
        return

    def raise_one_line(event) -> None:
        try:
            line = _parse_error_line(verb, event)
        except Exception:  # an event shape this code does not know: tyro's own message
            return
        raise UsageError(line)

    with hook(raise_one_line):
        yield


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
        return EXIT_USAGE
    # float64, the compile cache and the low-latency CPU settings precede the first JAX computation
    configure()
    low_latency_cpu()

    module = importlib.import_module(VERBS[verb][0])
    try:
        with _one_line_parse_errors(verb):
            result = tyro.cli(module.main, args=rest, prog=f"cupjax {verb}", description=VERBS[verb][1])
    except UsageError as e:
        print(f"cupjax {verb}: {one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError) as e:
        # the library's checks of an option's value (they name the option or the file)
        if os.environ.get("CUPJAX_TRACEBACK"):
            raise
        print(f"cupjax {verb}: {one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"cupjax {verb}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())

"""The command line's one vocabulary: each concept shared by several verbs is one option here
(one name, one set of choices, one help text with its unit), and every verb imports it.

* :data:`CONCEPTS` maps each shared option (``--block``, ``--dataset``, ``--out``, …) to its
  help text; :func:`arg` makes the ``tyro.conf.arg`` of a concept (optionally with a
  verb-specific tail after ``"; "``), and the ``Annotated`` aliases below (``Block``,
  ``Estimator``, ``Out``, …) are the ready-made types.  ``tests/test_cli.py`` checks every verb
  against this table.
* :class:`UsageError` is a bad command-line value: one line naming the option, the value and
  the unit or choices expected.  The checks every verb runs on its options before any work
  live here too: :data:`RANGES` holds the physical range and unit of each shared numeric
  concept (:func:`check` applies it), and :func:`check_range`, :func:`check_int_range`,
  :func:`check_count`, :func:`check_fraction`, :func:`check_pin_core`, :func:`check_path` and :func:`check_parent` the
  verb-specific ones; each raises :class:`OptionError` (a ``UsageError``).  :func:`cupjax.cli.main` prints it as
  ``cupjax <verb>: <message>`` and exits 2; it does the same for a ``ValueError`` raised by
  the library while checking an option (set ``CUPJAX_TRACEBACK=1`` to see the traceback).
* :class:`~cupjax.io.results.Results` (re-exported) resolves ``--out`` (a directory, or a
  ``.json`` file) into the files a verb writes.
* :data:`EXIT_OK`, :data:`EXIT_FAILED`, :data:`EXIT_USAGE`: the exit codes (documented in
  ``cupjax --help`` and the README).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from cupjax.experiments.config import PLANT_CUP_HELP, STIFFNESS_FROM_HELP
from cupjax.io.results import OUT_HELP, Results

__all__ = ["CONCEPTS", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_INTERRUPTED", "EXIT_CODES", "UsageError",
           "OptionError", "RANGES", "check", "check_range", "check_int_range", "check_count", "check_fraction",
           "check_height_prior", "check_pin_core", "check_path", "check_parent", "Results", "arg", "within_goal", "tilt_exit_code", "save_results", "print_written",
           "Block", "Task", "Contact", "GoalDeg", "RateDeg", "Estimator", "Backend", "CupCoords", "Dataset", "PlantDataset", "K",
           "StiffnessFrom", "FtLowpassHz", "PlantContact", "InitHeight", "PlantCup", "HeightPriorMm", "SettleSteps", "Noise", "Out", "Plot",
           "JsonFlag", "BLOCKS", "ESTIMATORS", "BACKENDS", "CUP_COORDS", "PLANT_CONTACTS", "PLANT_CUPS", "INIT_HEIGHTS",
           "GOAL_TOLERANCE_DEG"]

EXIT_OK = 0
"""The verb ran and met its goal."""
EXIT_FAILED = 1
"""The verb ran but missed its goal (e.g. ``cupjax tilt`` not within 1° of the goal, or the seal lost)."""
EXIT_USAGE = 2
"""Bad input or usage: one line on stderr naming the option, the value and what is expected."""
EXIT_INTERRUPTED = 130
"""Interrupted (Ctrl-C); nothing half-written is left behind."""
EXIT_CODES = {EXIT_OK: "success", EXIT_FAILED: "the job ran but missed its goal (tilt/baseline: not within 1° "
              "of the goal or seal lost; run: the loop ended in STOP or got no robot feedback; sensitivity: a derivative disagrees with "
              "its finite difference; bench: the jitted step's commands differ from the reference)",
              EXIT_USAGE: "bad input or usage (one line on stderr naming the option, the value and the unit)",
              EXIT_INTERRUPTED: "interrupted (Ctrl-C)"}

GOAL_TOLERANCE_DEG = 1.0
"""A tilt succeeds when its true final angle is within this of the goal (deg) and the seal held."""

BLOCKS = ("wood", "metal")
ESTIMATORS = ("energy", "paper", "fit")
BACKENDS = ("boxosqp", "boxosqp-jaxopt", "interior", "interior-scan")
CUP_COORDS = ("conjugate", "physical")
PLANT_CONTACTS = ("sticky", "soft")
PLANT_CUPS = ("analytic", "fitted")
INIT_HEIGHTS = ("observe", "off", "table", "pad")

# option name (without "--") -> help text; a verb may append "; <detail>" (tests/test_cli.py checks the prefix)
CONCEPTS: dict[str, str] = {
    "block": "the block: wood = the paper's wooden cube (76.8 mm, 108 g), metal = its metal block "
             "(54.5 × 62 × 50 mm, 0.978 kg)",
    "task": "a paper task JSON (mm, kg: the object, the cup contact, the pivot and the task origin; tasks/*.json "
            "of the paper's recordings)",
    "contact": "cup position preset on the wooden cube: 0 = task_normal, 1..6 = task_normal_contact1..6 (index)",
    "goal-deg": "final tilt angle of the block (deg)",
    "rate-deg": "planned tilt per control step of 0.1 s (deg/step)",
    "estimator": "state-estimation QP: energy = the cup's elastic energy, paper = the paper's eq. 6 as printed, "
                 "fit = our reading of the paper's hardware code (docs/estimation_control.md)",
    "backend": "QP backend of the estimation and control QPs: boxosqp = jaxopt BoxOSQP (its iteration fused, "
               "five ADMM steps per loop pass; a QP it leaves unsolved is polished, then handed to the interior point), "
               "boxosqp-jaxopt = the same with jaxopt's own one-step iteration (the "
               "same iterates, slower), interior = the dense interior point (early exit), interior-scan = the "
               "interior point with a fixed 25 iterations (reverse-mode differentiable)",
    "cup-coords": "wrench coordinates of the cup model's SPD fit: conjugate = the strain energy's conjugate "
                  "force Γ(X)W (the simulated main job's), physical = the measured wrench W (the paper's; "
                  "docs/cup_model.md)",
    "dataset": "cup data of the local cup model: a CupDataset checkpoint directory (SI) or the paper's "
               "cup_calibration.json (mm, N·mm)",
    "k": "neighbours of the local cup model (count)",
    "stiffness-from": STIFFNESS_FROM_HELP,
    "table-offset-mm": "true table height minus nominal, unknown to the controller (mm; + = higher)",
    "pad-mm": "compliant foam pad on the block's top face, unknown to the controller (mm thick; a foam layer of Young's modulus 49.3 kPa under the cup's lip, so 3000 N/m at 8 mm, stiffer when thinner)",
    "mass-scale": "true block mass / nominal, unknown to the controller (ratio)",
    "stiffness-scale": "true cup stiffness / nominal, unknown to the controller (ratio)",
    "friction": "true block–table friction coefficient (dimensionless; nominal 1.0)",
    "ft-lowpass-hz": "wrist sensor's on-board low-pass cut-off (Hz; 0 = raw 1 kHz samples)",
    "plant-contact": "plant's block–table contact: sticky = the main job's (elliptic cones, impratio 10), "
                     "soft = MuJoCo's pyramidal default",
    "init-height": "how the controller handles table-height and pad errors: observe = estimate the table height, "
                   "the contact point's offset along the face normal, the block's offset across the pivot edge "
                   "and the contact's compliance online by recursive least squares (mm, mm, mm, mm/N in the "
                   "JSON's height_estimate_mm); off = ignore them (the paper's method); table / pad = take the "
                   "first wrench's height error once as a table height error or as a pad on the top face",
    "height-prior-mm": "height observer's prior std devs: table height δ (mm), contact offset ε along the face "
                       "normal (mm), block offset ξ across the pivot edge (mm), contact compliance κ along the "
                       "normal (mm/N); fewer values drop the last unknowns (two = δ, ε only)",
    "settle-steps": "control steps of 0.1 s after the plan, holding the goal (count)",
    "probe-mm": "scale probe before the tilt (mm; 0 = none): the cup is pressed and released along its axis "
                "by 0, ±1, ±2 × this depth, one control period each, with the block at rest, and the controller's "
                "cup model is rescaled by the elastic scale it identifies (the JSON's cup_scale_estimate; "
                "docs/plant.md §3c)",
    "noise": "sensor noise on the simulated wrist wrench (--no-noise: exact readings)",
    "plant-cup": PLANT_CUP_HELP,
    "seed": "random seed (integer)",
    "out": OUT_HELP,
    "plot": "also write the PNG plot to this file (.png)",
    "json": "print the summary as JSON on stdout (no progress bar)",
}


def arg(concept: str, detail: str | None = None, **kw: Any) -> Any:
    """``tyro.conf.arg`` of a shared concept: its help text, then ``"; " + detail`` if given."""
    text = CONCEPTS[concept] + (f"; {detail}" if detail else "")
    return tyro.conf.arg(help=text, **kw)


Block = Annotated[Literal["wood", "metal"], arg("block")]
Task = Annotated[Path | None, arg("task")]
Contact = Annotated[int, arg("contact")]
GoalDeg = Annotated[float, arg("goal-deg")]
RateDeg = Annotated[float, arg("rate-deg")]
Estimator = Annotated[Literal["energy", "paper", "fit"], arg("estimator")]
Backend = Annotated[Literal["boxosqp", "boxosqp-jaxopt", "interior", "interior-scan"], arg("backend")]
CupCoords = Annotated[Literal["conjugate", "physical"], arg("cup-coords")]
Dataset = Annotated[Path | None, arg("dataset", "default: the shipped data/cup_dataset")]
#: a simulated experiment's --dataset: its default follows the plant's cup law
PlantDataset = Annotated[Path | None, arg("dataset", "default: the shipped collection of the plant's cup law, "
                                                     "data/analytic_cup_dataset (analytic) or data/cup_dataset (fitted)")]
K = Annotated[int, arg("k")]
StiffnessFrom = Annotated[Literal["wrench", "deformation"], arg("stiffness-from")]
FtLowpassHz = Annotated[float, arg("ft-lowpass-hz")]
PlantContact = Annotated[Literal["sticky", "soft"], arg("plant-contact")]
InitHeight = Annotated[Literal["observe", "off", "table", "pad"], arg("init-height")]
PlantCup = Annotated[Literal["analytic", "fitted"] | None, arg("plant-cup")]
HeightPriorMm = Annotated[tuple[float, ...], arg("height-prior-mm")]
SettleSteps = Annotated[int, arg("settle-steps")]
Noise = Annotated[bool, arg("noise")]
Out = Annotated[Path | None, arg("out")]
Plot = Annotated[Path | None, arg("plot", "--out writes it as <verb>.png")]
JsonFlag = Annotated[bool, arg("json", name="json")]


class UsageError(ValueError):
    """A bad command-line value; the message is the one line printed (option, value, expected unit)."""


class OptionError(UsageError):
    """A bad command-line value found by the checks below (the message is the one line printed)."""


def _fmt(x) -> str:
    return "∞" if x == math.inf else "−∞" if x == -math.inf else f"{x:g}"


def check_range(option: str, value, lo: float, hi: float, unit: str, *, lo_open: bool = False,
                hi_open: bool = False) -> float:
    """``value`` as a finite float inside ``[lo, hi]`` (``(`` / ``)`` for open ends), else OptionError."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise OptionError(f"{option} must be a number in {unit}, got {value!r}") from None
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        interval = f"{'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if hi_open else ']'}"
        raise OptionError(f"{option} = {value!r} is outside {interval} {unit}")
    return v


def check_int_range(option: str, value, lo: int, hi: int | None, unit: str) -> int:
    """``value`` as an int in ``[lo, hi]`` (``hi`` None: no upper bound), else OptionError."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise OptionError(f"{option} must be an integer ({unit}), got {value!r}")
    if value < lo or (hi is not None and value > hi):
        raise OptionError(f"{option} = {value} is outside [{lo}, {'∞' if hi is None else hi}] {unit}")
    return int(value)


def check_count(option: str, value, lo: int = 1, unit: str = "(count)") -> int:
    """A count: an integer ≥ ``lo`` (default 1)."""
    return check_int_range(option, value, lo, None, unit)


def check_fraction(option: str, value, unit: str = "(fraction)") -> float:
    """A fraction or probability in [0, 1]."""
    return check_range(option, value, 0.0, 1.0, unit)


#: physical range of each shared numeric concept of :data:`CONCEPTS`: (lo, hi, unit, lo open,
#: hi open); integers are those whose bounds are ints.  Goal (0, 90) deg (90° lays the block on
#: its side); tilt per step (0, 10] deg; table offset ±20 mm (the cup's compression range is
#: 7–22 mm: a larger error leaves it off the block or crushed); pad [0, 20] mm; mass and
#: stiffness scales (0, 10]; friction (0, 5]; low-pass [0, 500] Hz (the 1 kHz sensor's Nyquist).
RANGES: dict[str, tuple[float, float, str, bool, bool]] = {
    "goal-deg": (0.0, 90.0, "deg", True, True),
    "rate-deg": (0.0, 10.0, "deg/step", True, False),
    "table-offset-mm": (-20.0, 20.0, "mm", False, False),
    "pad-mm": (0.0, 20.0, "mm", False, False),
    "mass-scale": (0.0, 10.0, "(ratio)", True, False),
    "stiffness-scale": (0.0, 10.0, "(ratio)", True, False),
    "friction": (0.0, 5.0, "(friction coefficient)", True, False),
    "ft-lowpass-hz": (0.0, 500.0, "Hz", False, False),
    "k": (1, 100_000, "(neighbours)", False, False),
    "contact": (0, 6, "(preset index)", False, False),
    "settle-steps": (0, 10_000, "(control steps)", False, False),
    "probe-mm": (0.0, 4.0, "mm", False, False),
}


def check(concept: str, value, option: str | None = None):
    """``value`` of the shared concept ``concept`` checked against :data:`RANGES` (``option``
    names it in the message; default ``--<concept>``)."""
    lo, hi, unit, lo_open, hi_open = RANGES[concept]
    option = option or f"--{concept}"
    if isinstance(lo, int) and isinstance(hi, int):
        return check_int_range(option, value, lo, hi, unit)
    return check_range(option, value, lo, hi, unit, lo_open=lo_open, hi_open=hi_open)


def check_pin_core(value, option: str = "--pin-core") -> int:
    """A CPU core index of this machine to pin the process to, or -1 for no pinning."""
    return check_int_range(option, value, -1, (os.cpu_count() or 1) - 1, "(CPU core index; -1 = no pinning)")


def check_height_prior(values, option: str = "--height-prior-mm") -> tuple[float, ...]:
    """The height observer's prior std devs: 2 to 4 positive values (mm, mm, mm, mm/N)."""
    if not 2 <= len(values) <= 4:
        raise OptionError(f"{option} takes 2 to 4 values (mm, mm, mm, mm/N), got {len(values)}")
    return tuple(check_range(option, v, 0.0, 1000.0, "mm (mm/N for the fourth)", lo_open=True) for v in values)


def check_path(option: str, path, what: str, kind: str = "any") -> Path:
    """An input path that exists and is readable: ``kind`` "file", "dir" or "any" (either);
    ``what`` says what it should be (the message's tail)."""
    p = Path(path)
    if not p.exists():
        raise OptionError(f"{option} {str(p)!r}: no such file or directory (expected {what})")
    if kind == "file" and not p.is_file():
        raise OptionError(f"{option} {str(p)!r}: not a file (expected {what})")
    if kind == "dir" and not p.is_dir():
        raise OptionError(f"{option} {str(p)!r}: not a directory (expected {what})")
    if not os.access(p, os.R_OK):
        raise OptionError(f"{option} {str(p)!r}: not readable (expected {what})")
    return p


def check_parent(option: str, path, what: str) -> Path:
    """An output path whose folder exists and is writable (so the result is not lost at the end)."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise OptionError(f"{option} {str(p)!r}: its folder {str(parent)!r} does not exist or is not writable "
                          f"(expected {what})")
    return p


def within_goal(final_deg: float, goal_deg: float, seal_lost: bool) -> bool:
    """The tilt's goal: true final angle within :data:`GOAL_TOLERANCE_DEG` of the goal, seal held."""
    return bool(abs(float(final_deg) - float(goal_deg)) <= GOAL_TOLERANCE_DEG and not seal_lost)


def stopped_before_first_step(summary: dict, cfg, json_out: bool) -> bool:
    """A tilt-like run that stopped at cycle 0 has no angle to judge: mark its goal unmet and
    print its summary (JSON) or its stop reason; True when that is the case (exit 1)."""
    if summary.get("final_angle_deg") is not None:
        return False
    summary["goal_met"] = False
    if json_out:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{cfg.block} block, goal {cfg.goal_deg:.1f}°: stopped before the first step: {summary['stop_reason']}")
    return True


def tilt_exit_code(summary: dict, goal_deg: float) -> int:
    """Set ``summary["goal_met"]`` (:func:`within_goal` on ``final_angle_deg`` (deg) and
    ``seal_lost``) and return the exit code: :data:`EXIT_OK` when met, else :data:`EXIT_FAILED`."""
    summary["goal_met"] = within_goal(summary["final_angle_deg"], goal_deg, summary["seal_lost"])
    return EXIT_OK if summary["goal_met"] else EXIT_FAILED


def save_results(summary: dict, results: Results | None, plot: Path | None = None,
                 draw: Callable[[Path], Path] | None = None) -> None:
    """Draw the verb's plot with ``draw(path)`` (to ``--plot``, else ``<--out>/<verb>.png``; none
    without either) into ``summary["plot"]``, then write the summary to ``--out``'s JSON."""
    png = plot if plot is not None else results.path(".png") if results is not None and draw is not None else None
    if png is not None and draw is not None:
        summary["plot"] = str(draw(png))
    if results is not None:
        results.write_json(summary)


def print_written(summary: dict, results: Results | None) -> None:
    """The text output's last lines: where the plot and the results were written."""
    if summary.get("plot"):
        print(f"  plot: {summary['plot']}")
    if results is not None:
        print(f"  results: {summary['out']}")

"""Option checks shared by the command-line verbs: one line naming the option, the value and
the expected range with its unit, raised before any work (the verbs print it and exit 2)."""

from __future__ import annotations

import math

from cupjax.cli.options import UsageError

__all__ = ["OptionError", "check_range", "check_int_range"]


class OptionError(UsageError):
    """A bad command-line value (the message is the one line the verb prints), a
    :class:`cupjax.cli.options.UsageError` (``cupjax.cli.main`` prints it and exits 2)."""


def _fmt(x) -> str:
    return "∞" if x == math.inf else "−∞" if x == -math.inf else f"{x:g}"


def check_range(option: str, value, lo: float, hi: float, unit: str, *, lo_open: bool = False,
                hi_open: bool = False) -> float:
    """``value`` as a float inside ``[lo, hi]`` (``(`` / ``)`` for open ends), else OptionError."""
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

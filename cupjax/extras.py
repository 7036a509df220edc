"""Optional parts of cupjax, each in a named extra of the package, and the one line that names it.

* ``reference``: the numpy + CVXOPT reference controller (``cvxopt``), which ``cupjax bench``
  times the jitted step against (:mod:`cupjax.experiments.reference`).

Everything else — the simulated plants, the drivers and loopback fakes of ``cupjax run``, the
``--video`` writer (imageio, imageio-ffmpeg) — is in the base install.
"""

from __future__ import annotations

import importlib.util

__all__ = ["MissingExtra", "EXTRAS", "require"]

#: importable module → the extra that installs it
EXTRAS = {"cvxopt": "reference"}


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


def require(module: str, what: str) -> None:
    """:class:`MissingExtra` (one line: ``what`` needs ``module``, ``pip install 'cupjax[extra]'``)
    unless ``module`` is importable.  Checks only (``find_spec``): nothing is imported."""
    if importlib.util.find_spec(module) is None:
        extra = EXTRAS.get(module)
        hint = f"pip install 'cupjax[{extra}]'" if extra else f"pip install {module}"
        raise MissingExtra(f"{what} needs the optional package {module!r}: {hint}")

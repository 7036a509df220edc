"""Where cupjax finds its data: one function per location, all resolved here.

* :func:`data_dir` — the shipped data.  In a checkout (and an editable install) that is the
  repository's top-level ``data/``; a built wheel carries the same files as package data in
  ``cupjax/_data/`` (``pyproject.toml`` maps ``data/`` onto the package ``cupjax._data``), and
  that copy, when present, is the one used.
* :func:`shipped_dataset` — the shipped cup dataset (``<data>/cup_dataset``, collected from the
  default plant, whose cup is fitted to the paper's real cup); :func:`shipped` — any other
  shipped entry by name (e.g. ``"plant_cup"``).
* :func:`repo_root` — the directory holding the ``cupjax`` package (the checkout's root; in an
  installed wheel, ``site-packages``).
* :func:`shipped_analytic_dataset`, :func:`shipped_analytic_seal_dataset` — the analytic plant's
  collections (``<data>/analytic_cup_dataset``; ``<data>/analytic_seal_dataset``, with its slips).
* :func:`shipped_plant_cup` — the plant's cup law fitted to the paper's real cup (``<data>/plant_cup``).
* :func:`paper_hardware` — the paper's hardware recordings, *beside* the checkout
  (``../shared/data/paper-hardware``): only ever a default of a command-line option that names
  a file, checked for existence by the caller; never read by library code on its own.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["repo_root", "data_dir", "shipped", "shipped_dataset", "shipped_analytic_dataset", "shipped_analytic_seal_dataset", "shipped_plant_cup",
           "paper_hardware"]

_PACKAGE_DIR = Path(__file__).resolve().parent


def repo_root() -> Path:
    """The directory holding ``cupjax/`` (the repository root in a checkout)."""
    return _PACKAGE_DIR.parent


def data_dir() -> Path:
    """The shipped data: ``cupjax/_data`` of an installed wheel if present, else ``<repo>/data``."""
    installed = _PACKAGE_DIR / "_data"
    return installed if installed.is_dir() else repo_root() / "data"


def shipped(name: str) -> Path:
    """A shipped data entry by name: ``<data>/<name>`` (may not exist; see ``data/README.md``)."""
    return data_dir() / name


def shipped_dataset() -> Path:
    """The cup dataset shipped with cupjax: ``<data>/cup_dataset``, an orbax ``CupDataset``
    checkpoint collected from the default simulated plant (its cup fitted to the paper's real
    cup), with its slips recorded: the controller's default cup model and seal data
    (``data/README.md``)."""
    return shipped("cup_dataset")


def shipped_analytic_dataset() -> Path:
    """The collection from the plant with the analytic cup law (``cupjax.sim.cup_truth``),
    ``<data>/analytic_cup_dataset`` (no slip record; ``data/README.md``): the controller's cup
    model when the plant cup is the analytic one."""
    return shipped("analytic_cup_dataset")


def shipped_analytic_seal_dataset() -> Path:
    """A collection of the analytic plant that records its slips, ``<data>/analytic_seal_dataset``:
    where the controller identifies its seal on that plant, whose ``analytic_cup_dataset``
    records none (``data/README.md``)."""
    return shipped("analytic_seal_dataset")


def shipped_plant_cup() -> Path:
    """The plant's cup law fitted to the paper's real cup: ``<data>/plant_cup`` (an orbax
    ``PlantCup`` checkpoint; see ``data/plant_cup/README.md``)."""
    return shipped("plant_cup")


def paper_hardware(*parts: str) -> Path:
    """``<repo>/../shared/data/paper-hardware/<parts...>`` (may not exist)."""
    base = repo_root().parent / "shared" / "data" / "paper-hardware"
    return base / Path(*parts) if parts else base

"""Where cupjax finds its data: one function per location, all resolved here.

* :func:`repo_root` — the repository checkout this package runs from.
* :func:`shipped_dataset` — the cup dataset shipped in the repository (``data/cup_dataset``).
* :func:`shipped_seal_dataset` — the shipped collection with its slips (``data/seal_dataset``).
* :func:`paper_hardware` — the paper's hardware recordings, *beside* the checkout
  (``../shared/data/paper-hardware``): only ever a default of a command-line option that names
  a file, checked for existence by the caller; never read by library code on its own.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["repo_root", "shipped_dataset", "shipped_seal_dataset", "paper_hardware"]


def repo_root() -> Path:
    """The repository root (the directory holding ``cupjax/`` and ``data/``)."""
    return Path(__file__).resolve().parents[1]


def shipped_dataset() -> Path:
    """The cup dataset shipped with the repository: ``<repo>/data/cup_dataset`` (an orbax
    ``CupDataset`` checkpoint collected from the simulated plant; see ``data/README.md``)."""
    return repo_root() / "data" / "cup_dataset"


def shipped_seal_dataset() -> Path:
    """The shipped collection that records its slips, ``<repo>/data/seal_dataset``: where the
    controller identifies its seal while ``data/cup_dataset`` records none (data/README.md)."""
    return repo_root() / "data" / "seal_dataset"


def paper_hardware(*parts: str) -> Path:
    """``<repo>/../shared/data/paper-hardware/<parts...>`` (may not exist)."""
    return repo_root().parent / "shared" / "data" / "paper-hardware" / Path(*parts) if parts else \
        repo_root().parent / "shared" / "data" / "paper-hardware"

"""Identified seals stored beside the collection they were identified from.

:func:`cupjax.core.seal_id.identify` is deterministic (a fixed bootstrap seed) but takes
20–60 s of CPU per model (Powell searches over 21 refits).  Its result is a handful of
derived numbers, so it is written once into the collection's checkpoint folder as
``identified_seals.json`` and read back when the same data and the same procedure settings
ask for it again:

    {"format": "cupjax-identified-seals", "version": 1,
     "entries": {"<key>": {"model": "ring"|"box", "seal": {...}, "fit": {...},
                           "sigma": σ (N), "delta": [...] (N), "report": {...}}}}

``<key>`` is a SHA-256 over the SHA-256 of each array the identification reads (X, W,
slipped_X, slipped_W), the model and every setting of :func:`~cupjax.core.seal_id.identify`
(radius, σ floor, margin, bootstrap count and seed, :data:`~cupjax.core.seal_id.PROCEDURE`).
A different dataset or setting never matches a stored entry: it is identified afresh.  A file
that cannot be read, or an entry of the wrong shape, is ignored (identified afresh), never
trusted.  Units: SI (N, N·m, m), as :class:`~cupjax.core.seal.BoxSeal` /
:class:`~cupjax.core.seal.RingSeal`.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from cupjax.core import seal_id
from cupjax.core.seal import BoxSeal, RingSeal
from cupjax.io.checkpoint import array_digest

__all__ = ["FILENAME", "identification_key", "load_identified", "save_identified", "identified"]

FILENAME = "identified_seals.json"
FORMAT = "cupjax-identified-seals"


def identification_key(dataset, model: str, **settings) -> str:
    """SHA-256 (hex) naming one identification: the dataset's arrays, the model, the settings
    of :func:`cupjax.core.seal_id.identify` (defaults filled in)."""
    full = dict(radius=seal_id.CUP_RADIUS, sigma_floor=seal_id.SIGMA_FLOOR, margin_se=seal_id.MARGIN_SE,
                n_boot=seal_id.N_BOOT, seed=seal_id.BOOT_SEED)
    full.update(settings)
    h = hashlib.sha256()
    for name in ("X", "W", "slipped_X", "slipped_W"):
        a = getattr(dataset, name)
        h.update(name.encode())
        h.update(b"-" if a is None else array_digest(np.asarray(a)).encode())
    h.update(json.dumps(dict(model=model, procedure=seal_id.PROCEDURE,
                             **{k: float(v) for k, v in sorted(full.items())}), sort_keys=True).encode())
    return h.hexdigest()


def _seal_to_json(seal) -> dict:
    if isinstance(seal, RingSeal):
        return dict(kind="ring", mu=float(seal.mu), vacuum_force=float(seal.vacuum_force), radius=float(seal.radius),
                    kappa=float(seal.kappa), length_scale=float(seal.length_scale))
    return dict(kind="box", lb=np.asarray(seal.lb, float).tolist(), ub=np.asarray(seal.ub, float).tolist(),
                length_scale=float(seal.length_scale))


def _seal_from_json(d: dict):
    if d["kind"] == "ring":
        return RingSeal(mu=float(d["mu"]), vacuum_force=float(d["vacuum_force"]), radius=float(d["radius"]),
                        kappa=float(d["kappa"]), length_scale=float(d["length_scale"]))
    lb, ub = np.asarray(d["lb"], float), np.asarray(d["ub"], float)
    if lb.shape != (6,) or ub.shape != (6,):
        raise ValueError("box bounds must have six entries")
    return BoxSeal(lb=lb, ub=ub, length_scale=float(d["length_scale"]))


def _read(folder: Path) -> dict:
    try:
        doc = json.loads((Path(folder) / FILENAME).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("entries"), dict):
        return {}
    return doc["entries"]


def load_identified(folder: str | Path, key: str) -> seal_id.IdentifiedSeal | None:
    """The stored identification ``key`` in ``folder`` (a collection's checkpoint folder), or
    None when absent or unreadable."""
    e = _read(Path(folder)).get(key)
    if not isinstance(e, dict):
        return None
    try:
        return seal_id.IdentifiedSeal(seal=_seal_from_json(e["seal"]), fit=_seal_from_json(e["fit"]),
                                      sigma=float(e["sigma"]), delta=tuple(float(x) for x in e["delta"]),
                                      report=dict(e.get("report") or {}))
    except (KeyError, TypeError, ValueError):
        return None


def save_identified(folder: str | Path, key: str, result: seal_id.IdentifiedSeal) -> Path:
    """Add (or replace) entry ``key`` in ``folder``'s ``identified_seals.json``, atomically
    (a temporary file in the same folder, then ``os.replace``)."""
    folder = Path(folder)
    entries = _read(folder)
    entries[key] = dict(model=result.report.get("model"), seal=_seal_to_json(result.seal), fit=_seal_to_json(result.fit),
                        sigma=float(result.sigma), delta=[float(x) for x in result.delta],
                        report=json.loads(json.dumps(result.report, default=float)))
    doc = dict(format=FORMAT, version=1, entries=entries)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{FILENAME}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=1, sort_keys=True)
        os.replace(tmp, folder / FILENAME)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return folder / FILENAME


def identified(folder: str | Path, dataset, model: str, write: bool = False) -> seal_id.IdentifiedSeal:
    """:func:`cupjax.core.seal_id.identify` of ``dataset`` (loaded from ``folder``) for
    ``model``, read from ``folder``'s stored identifications when the same data and settings
    were identified before; otherwise identified now, and stored when ``write``."""
    key = identification_key(dataset, model)
    hit = load_identified(folder, key)
    if hit is not None:
        return hit
    result = seal_id.identify(dataset, model)
    if write:
        save_identified(folder, key, result)
    return result

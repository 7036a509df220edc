"""Atomic orbax checkpoints of named numpy arrays plus a small JSON header.

Imperative shell used by :class:`cupjax.CupDataset` (``ds.save`` / ``load_dataset``)
and by anything else that wants to store a flat dict of arrays (fitted models, run logs).

Layout of a checkpoint directory ``PATH``::

    PATH/cupjax.json     {"format": "cupjax-checkpoint", "version": 1, "kind": ..., "keys": [...],
                          "shapes": {...}, "meta": {...}}
    PATH/arrays/         an orbax (``StandardCheckpointer``) checkpoint of the arrays

Saving is atomic: everything is written into a hidden sibling temporary directory, and
only a complete checkpoint takes the place of ``PATH`` — by an atomic exchange of the two
directories (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere the old one is renamed aside
for the instant of the swap), after which the previous checkpoint is deleted, so ``PATH``
always holds either the old or the new complete checkpoint and nothing is left beside it.
Only a previous checkpoint **of the same kind** is ever replaced: a file, a directory
that is not a cupjax checkpoint, or a checkpoint of another kind at ``PATH`` is refused
(``FileExistsError``), whatever ``overwrite`` says.

Integrity: the header stores a SHA-256 of every array (dtype, shape and C-order bytes);
:func:`load_arrays` recomputes them and raises ``ValueError`` naming the file and the
array on a mismatch (a flipped bit), as for any other problem (format, kind, the keys and
shapes the header promises); the caller validates the values.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import orbax.checkpoint as ocp

__all__ = ["save_arrays", "load_arrays", "is_checkpoint", "checkpoint_kind", "array_digest", "HEADER", "FORMAT",
           "VERSION"]

HEADER = "cupjax.json"
ARRAYS = "arrays"
FORMAT = "cupjax-checkpoint"
VERSION = 1


def is_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a directory holding a cupjax checkpoint header."""
    return (Path(path) / HEADER).is_file()


def checkpoint_kind(path: str | Path) -> str | None:
    """The ``kind`` of the cupjax checkpoint at ``path``, or None if it is not one."""
    try:
        header = json.loads((Path(path) / HEADER).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        return None
    return header.get("kind")


def array_digest(a: np.ndarray) -> str:
    """SHA-256 (hex) of an array's dtype, shape and C-order bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256()
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    if fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL / ENOSYS / EOPNOTSUPP: the file system cannot exchange
        return False
    raise OSError(err, os.strerror(err), str(b))


def save_arrays(
    path: str | Path,
    arrays: Mapping[str, Any],
    *,
    kind: str,
    meta: Mapping[str, Any] | None = None,
    overwrite: bool = True,
) -> Path:
    """Atomically save ``arrays`` (name → array-like) and JSON-able ``meta`` under ``path``.

    ``kind`` names what is stored (e.g. ``"CupDataset"``); :func:`load_arrays` checks it.
    Returns the checkpoint path. ``overwrite=False`` refuses an existing ``path``; with
    ``overwrite=True`` only a previous checkpoint of the same ``kind`` is replaced (anything
    else at ``path`` is refused with ``FileExistsError``, never deleted).
    """

    path = Path(path).absolute()
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise FileExistsError(f"checkpoint {path} exists (overwrite=False)")
        if path.is_symlink() or not path.is_dir():
            raise FileExistsError(f"{path} exists and is not a checkpoint directory: refusing to replace it")
        old_kind = checkpoint_kind(path)
        if old_kind is None:
            raise FileExistsError(f"{path} exists and is not a cupjax checkpoint: refusing to replace it")
        if old_kind != kind:
            raise FileExistsError(f"{path} holds a {old_kind!r} checkpoint, not a {kind!r}: refusing to replace it")
    arrays = {str(k): np.asarray(v) for k, v in arrays.items()}
    header = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind,
        "keys": sorted(arrays),
        "shapes": {k: list(v.shape) for k, v in arrays.items()},
        "dtypes": {k: str(v.dtype) for k, v in arrays.items()},
        "sha256": {k: array_digest(v) for k, v in arrays.items()},
        "meta": dict(meta or {}),
    }
    text = json.dumps(header, indent=1, sort_keys=True)  # fail before touching the disk
    path.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:10]
    tmp = path.parent / f".{path.name}.tmp-{tag}"
    old = path.parent / f".{path.name}.old-{tag}"
    try:
        tmp.mkdir()
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(tmp / ARRAYS, arrays)
        ckptr.wait_until_finished()
        ckptr.close()
        with open(tmp / HEADER, "w") as f:  # header last: its presence marks completeness
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if not path.exists():
            os.rename(tmp, path)
        elif _exchange(tmp, path):  # tmp now holds the previous checkpoint
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            os.rename(path, old)
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not path.exists():
            os.rename(old, path)
        shutil.rmtree(old, ignore_errors=True)
        raise
    return path


def load_arrays(
    path: str | Path, *, kind: str, required: tuple[str, ...] = ()
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load ``(arrays, meta)`` saved by :func:`save_arrays`, checking the header.

    Raises ``FileNotFoundError`` for a missing path and ``ValueError`` naming the problem
    for: not a cupjax checkpoint (no header), unreadable/garbled header, wrong format,
    version or ``kind``, keys in ``required`` missing, arrays whose shape or dtype differ
    from the header's, or an arrays directory orbax cannot read.
    """

    path = Path(path).absolute()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if not path.is_dir():
        raise ValueError(f"{path} is not a checkpoint directory (it is a file)")
    hp = path / HEADER
    if not hp.is_file():
        raise ValueError(f"{path} is not a cupjax checkpoint: missing {HEADER}")
    try:
        header = json.loads(hp.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable {HEADER}: {e}") from e
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{path}: {HEADER} is not a {FORMAT} header")
    if header.get("version") != VERSION:
        raise ValueError(f"{path}: checkpoint version {header.get('version')!r}, expected {VERSION}")
    if header.get("kind") != kind:
        raise ValueError(f"{path}: checkpoint holds a {header.get('kind')!r}, expected a {kind!r}")
    keys = header.get("keys")
    if not isinstance(keys, list):
        raise ValueError(f"{path}: {HEADER} lacks the list of keys")
    missing = [k for k in required if k not in keys]
    if missing:
        raise ValueError(f"{path}: checkpoint is missing key(s) {missing} (has {keys})")
    if not (path / ARRAYS).is_dir():
        raise ValueError(f"{path}: missing the '{ARRAYS}' directory")
    try:
        ckptr = ocp.StandardCheckpointer()
        raw = ckptr.restore(path / ARRAYS)
        ckptr.close()
    except Exception as e:  # orbax raises many types for a damaged directory
        raise ValueError(f"{path}: cannot read the arrays: {type(e).__name__}: {e}") from e
    if not isinstance(raw, Mapping):
        raise ValueError(f"{path}: arrays are not a name → array mapping")
    arrays = {str(k): np.asarray(v) for k, v in raw.items()}
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ValueError(f"{path}: checkpoint is missing key(s) {missing} (header lists {keys})")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ValueError(f"{path}: checkpoint is missing key(s) {missing}")
    for k, shape in (header.get("shapes") or {}).items():
        if k in arrays and list(arrays[k].shape) != list(shape):
            raise ValueError(f"{path}: array {k!r} has shape {arrays[k].shape}, header says {tuple(shape)}")
    for k, digest in (header.get("sha256") or {}).items():  # absent in checkpoints written before checksums
        if k in arrays and array_digest(arrays[k]) != digest:
            raise ValueError(f"{path}: array {k!r} fails its SHA-256 check: the checkpoint is damaged")
    return arrays, dict(header.get("meta") or {})

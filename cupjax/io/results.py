"""Result files of the command-line verbs: ``--out DIR`` or ``--out FILE.json``.

``--out DIR`` (a path without a suffix, or an existing directory): the verb writes
``DIR/<verb>.json`` (its JSON summary) and ``DIR/<verb>.<ext>`` for its other files
(``.png`` plot, ``.npz`` arrays, ``.ckpt`` checkpoint).  ``--out FILE.json``: the summary goes
to ``FILE.json`` and the other files beside it as ``FILE.<ext>``.  Any other suffix is refused
(``ValueError`` naming ``--out``), before any work is done.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["OUT_HELP", "Results"]

OUT_HELP = ("write the results here: a directory (created) receives <verb>.json (the JSON summary) and "
            "<verb>.png / <verb>.npz where the verb makes them; a path ending in .json names the summary "
            "file, the others go beside it")
"""The help text of ``--out``, the same on every verb."""


@dataclass(frozen=True)
class Results:
    """Where one verb writes its results; ``stem`` is the path without extension."""

    stem: Path

    @classmethod
    def of(cls, out: Path | str | None, verb: str) -> Results | None:
        """The :class:`Results` of an ``--out`` value for ``verb`` (``None`` stays ``None``)."""
        if out is None:
            return None
        p = Path(out)
        if p.suffix == ".json":
            return cls(p.with_suffix(""))
        if p.suffix and not p.is_dir():
            raise ValueError(f"--out {str(out)!r}: expected a directory or a .json file, not a {p.suffix} file")
        return cls(p / verb)

    def path(self, ext: str) -> Path:
        """The result file with extension ``ext`` (``".png"``, ``".npz"``, ``".ckpt"``); its folder is created."""
        self.stem.parent.mkdir(parents=True, exist_ok=True)
        return self.stem.parent / (self.stem.name + ext)

    def write_json(self, summary: dict) -> Path:
        """Write ``summary`` as JSON (``summary["out"]`` set to its path first); returns the path."""
        p = self.path(".json")
        summary["out"] = str(p)
        p.write_text(json.dumps(summary, indent=2, default=_jsonable) + "\n")
        return p


def _jsonable(x: Any) -> Any:
    tolist = getattr(x, "tolist", None)
    return tolist() if callable(tolist) else str(x)

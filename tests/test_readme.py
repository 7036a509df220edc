"""The README's code runs exactly as written: every ```python block, in a fresh interpreter,
from the repository root; and the figure it shows at the top exists."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
BLOCKS = re.findall(r"^```python\n(.*?)^```", README, re.S | re.M)


def test_the_readme_has_python_blocks_and_a_figure_at_the_top():
    assert len(BLOCKS) >= 2
    head = README.split("\n## ", 1)[0]  # before the first section
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", head)
    assert images, "no figure at the top of the README"
    for img in images:
        assert (REPO / img).is_file() and (REPO / img).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", img


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_python_block_runs_as_written(i):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    p = subprocess.run([sys.executable, "-c", BLOCKS[i]], cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, f"README block {i} failed:\n{BLOCKS[i]}\n--- stderr\n{p.stderr[-3000:]}"

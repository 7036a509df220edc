"""Every story in examples/ runs as a user runs it (a fresh interpreter, from the repository
root) and prints the figure it is about; each figure is checked against what the story claims."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
NUM = r"([-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)"


def run_example(name: str, *args: str) -> str:
    """Run ``examples/<name>`` with this checkout first on the path; its stdout (asserting exit 0)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
               MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, str(EXAMPLES / name), *args], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, f"{name} exited {p.returncode}\n--- stdout\n{p.stdout[-3000:]}\n--- stderr\n{p.stderr[-3000:]}"
    return p.stdout


def figure(out: str, pattern: str) -> tuple[float, ...]:
    m = re.search(pattern, out)
    assert m, f"no match for {pattern!r} in\n{out}"
    return tuple(float(g) for g in m.groups())


def check_01(out, tmp):
    ratios = figure(out, r"global / local-conjugate RMSE per axis:" + 6 * rf"\s+{NUM}")
    assert min(ratios) > 1.0  # the conjugate local model beats the global line on every axis
    local, glob = figure(out, rf"held-out compression error \(z\): {NUM} mm local \(conjugate\) vs {NUM} mm global")
    assert local < 0.1 and local < 0.5 * glob  # compression to a tenth of a millimetre


def check_02(out, tmp):
    (tilt,) = figure(out, rf"estimated tilt: {NUM} deg")
    assert abs(tilt) < 1.0  # the block has not moved yet
    assert figure(out, rf"estimation QP status {NUM}, control QP status {NUM}") == (1.0, 1.0)
    (ms,) = figure(out, rf"median {NUM} ms")
    assert ms > 0


def check_03(out, tmp):
    true, est = figure(out, rf"final angle \(plant truth\): {NUM} deg; estimated {NUM} deg")
    assert abs(true - 30.0) <= 1.0 and abs(est - true) <= 1.0
    assert "seal lost: False" in out
    (table,) = figure(out, rf"height observer: table {NUM} mm")
    assert abs(table) < 10.0  # inside its clip; on the fitted plant it also absorbs the cup model's error
    png = tmp / "03_tilt.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def check_04(out, tmp):
    rows = re.findall(rf"^\s*{NUM}\s+{NUM}\s+{NUM}\s+{NUM}\s+(True|False)\s*$", out, re.M)
    assert len(rows) == 6  # 3 table offsets × 2 pads
    ok = [abs(float(final) - 5.0) <= 1.0 and sealed == "True" for _, _, final, _, sealed in rows]
    (frac,) = figure(out, rf"success fraction: {NUM}")
    assert frac == pytest.approx(sum(ok) / 6, abs=0.01)  # the printed fraction is the table's
    assert all(ok)  # the closed loop absorbs ±2 mm of table and a 5 mm pad at 5°


def check_05(out, tmp):
    (j, fd) = figure(out, rf"d final tilt / d table offset:\s+jacfwd {NUM} deg/mm,\s+FD {NUM} deg/mm")
    assert abs(j - fd) <= 0.05 * abs(fd) + 1e-4
    (j, fd) = figure(out, rf"d final tilt / d stiffness scale: jacfwd {NUM} deg,\s+FD {NUM} deg")
    assert abs(j - fd) <= 0.05 * abs(fd) + 1e-4


def check_06(out, tmp):
    v, se, t = figure(out, rf"table offset:\s+recovered {NUM} ± {NUM} mm \(truth {NUM} mm\)")
    assert abs(v - t) < max(3 * se, 0.02) and se < 0.2
    v, se, t = figure(out, rf"stiffness scale: recovered {NUM} ± {NUM} \(truth {NUM}\)")
    assert abs(v - t) < max(3 * se, 0.005)


def check_07(out, tmp):
    assert "final state STOP" not in out and "final state RUNNING" in out
    received, lost = figure(out, rf"robot link: received {NUM}, lost {NUM}")
    assert received > 0 and lost > 0  # the 2 % drop happened and the loop rode through it
    goal, est, true = figure(out, rf"tilt: goal {NUM} deg, estimated {NUM} deg, plant truth {NUM} deg")
    assert abs(true - goal) <= 1.0 and abs(est - true) <= 1.0


def check_08(out, tmp):
    knee, plateau = figure(out, rf"stiffness: {NUM} N/mm at the knee \(8–10 mm\), {NUM} N/mm on the plateau")
    assert knee > 5 * plateau > 0  # the real cup's shape: a stiff zone, then a soft plateau
    mu, V, kappa = figure(out, rf"identified ring: mu {NUM}, V {NUM} N, kappa {NUM} N")
    assert 0 < mu < 1 and V > 0 and kappa > 0
    true, est = figure(out, rf"final angle \(plant truth\): {NUM} deg; estimated {NUM} deg")
    assert abs(true - 30.0) <= 1.0 and abs(est - true) <= 1.0
    assert "seal lost: False" in out


CHECKS = {
    "01_fit_cup.py": check_01,
    "02_jitted_step.py": check_02,
    "03_closed_loop_tilt.py": check_03,
    "04_vmap_sweep.py": check_04,
    "05_sensitivity.py": check_05,
    "06_calibrate.py": check_06,
    "07_hardware_loop.py": check_07,
    "08_fitted_plant.py": check_08,
}
SLOW = {"02_jitted_step.py", "03_closed_loop_tilt.py", "04_vmap_sweep.py", "05_sensitivity.py", "06_calibrate.py",
        "07_hardware_loop.py", "08_fitted_plant.py"}  # each compiles the whole controller or an MJX closed loop in a fresh interpreter


def test_every_example_is_checked_and_listed():
    names = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert names == sorted(CHECKS)
    readme = (EXAMPLES / "README.md").read_text()
    for n in names:
        assert n in readme, f"examples/README.md does not list {n}"
        src = (EXAMPLES / n).read_text()
        assert src.startswith('"""'), f"{n} does not start with its story (a docstring)"
        assert "cupjax.configure()" in src, f"{n} does not call cupjax.configure() before computing"


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in CHECKS])
def test_example_runs_and_prints_its_figure(name, tmp_path):
    out = run_example(name, str(tmp_path))
    CHECKS[name](out, tmp_path)

"""Safety of the user's data and of the command line (issue 21): checkpoints replace only a
previous checkpoint of the same kind, atomically, leaving nothing behind, and carry
checksums; an interrupted parallel collection ends at once and keeps the old dataset;
the verbs refuse bad values in one line (exit 2) before any work."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cupjax.core.cup import CupDataset
from cupjax.io.checkpoint import save_arrays
from cupjax.io.datasets import load_dataset, save_dataset

REPO = Path(__file__).resolve().parents[1]


def arrays(n=40, seed=0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-3e-3, 3e-3, (n, 2)), rng.uniform(-0.02, -0.008, n),
                         rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(-0.03, 0.03, n)])
    W = X * np.r_[800.0, 800.0, 1200.0, 0.5, 0.5, 0.1] + rng.normal(0, 1e-3, (n, 6))
    return X, W


def test_save_never_replaces_what_is_not_a_checkpoint_of_the_same_kind(tmp_path):
    X, W = arrays()
    f = tmp_path / "notes.txt"
    f.write_text("precious")
    d = tmp_path / "photos"
    d.mkdir()
    (d / "a.jpg").write_bytes(b"\xff\xd8")
    other = save_arrays(tmp_path / "model", {"a": np.zeros(3)}, kind="ScenarioCalibration")
    for target in (f, d, other):
        with pytest.raises(FileExistsError, match="refusing to replace"):
            save_dataset(CupDataset(X, W), target)  # overwrite=True by default, still refused
    assert f.read_text() == "precious" and (d / "a.jpg").read_bytes() == b"\xff\xd8"
    assert sorted(os.listdir(tmp_path)) == ["model", "notes.txt", "photos"]  # nothing hidden left behind
    p = save_dataset(CupDataset(X, W), tmp_path / "ds")
    save_dataset(CupDataset(X[:7], W[:7]), p)  # a previous CupDataset is replaced
    assert load_dataset(p).n == 7
    assert sorted(os.listdir(tmp_path)) == ["ds", "model", "notes.txt", "photos"]


def test_a_flipped_bit_or_a_tampered_checksum_is_refused_naming_the_file(tmp_path):
    X, W = arrays()
    p = save_dataset(CupDataset(X, W), tmp_path / "ds")
    hdr = json.loads((p / "cupjax.json").read_text())
    assert set(hdr["sha256"]) == {"X", "W"}
    hdr["sha256"]["W"] = "0" * 64
    (p / "cupjax.json").write_text(json.dumps(hdr))
    with pytest.raises(ValueError, match=r"ds: array 'W' fails its SHA-256 check"):
        load_dataset(p)
    # a bit flipped inside the stored array data: refused (checksum or unreadable), naming the path
    p = save_dataset(CupDataset(X, W), tmp_path / "ds2")
    files = sorted((f for f in (p / "arrays").rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    big = files[-1]
    b = bytearray(big.read_bytes())
    b[len(b) // 2] ^= 0x10
    big.write_bytes(bytes(b))
    with pytest.raises(ValueError) as e:
        load_dataset(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.slow
def test_interrupted_parallel_collection_exits_quickly_and_keeps_the_old_dataset(tmp_path):
    X, W = arrays()
    out = save_dataset(CupDataset(X, W), tmp_path / "ds")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "cupjax", "collect", "--workers", "2", "--samples", "400",
                             "--out", str(out), "--overwrite", "--json"], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    time.sleep(12.0)  # workers spawned (importing JAX and MuJoCo) or collecting
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
    t0 = time.monotonic()
    try:
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0 and time.monotonic() - t0 < 30
    assert load_dataset(out).n == 40  # the previous dataset, intact
    assert sorted(os.listdir(tmp_path)) == ["ds"]


@pytest.mark.parametrize("verb, argv, option", [
    ("tilt", ["--goal-deg", "-10"], "--goal-deg"),
    ("tilt", ["--goal-deg", "1000"], "--goal-deg"),
    ("tilt", ["--table-offset-mm", "50"], "--table-offset-mm"),
    ("tilt", ["--mass-scale", "0"], "--mass-scale"),
    ("tilt", ["--friction", "-1"], "--friction"),
    ("tilt", ["--rate-deg", "nan"], "--rate-deg"),
    ("baseline", ["--stiffness-scale", "-2"], "--stiffness-scale"),
    ("baseline", ["--s-cap", "0"], "--s-cap"),
    ("baseline", ["--pad-mm", "-1"], "--pad-mm"),
    ("collect", ["--samples", "0"], "--samples"),
    ("collect", ["--bend-deg", "95"], "--bend-deg"),
    ("collect", ["--z-max-mm", "5"], "--z-max-mm"),
])
def test_verbs_refuse_bad_values_in_one_line_with_exit_2(verb, argv, option, tmp_path, capsys):
    import importlib

    import tyro

    main = importlib.import_module(f"cupjax.cli.{verb}").main
    extra = ["--out", str(tmp_path / "new")] if verb == "collect" else []
    rc = tyro.cli(main, args=argv + extra)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and option in err[0] and "Traceback" not in err[0], err
    assert not (tmp_path / "new").exists()


def test_a_tilt_summary_of_a_run_stopped_at_cycle_zero_has_its_reason():
    from cupjax.experiments.config import TiltConfig
    from cupjax.experiments.tilt import TiltResult

    e = np.zeros(0)
    res = TiltResult(config=TiltConfig(), true_tilt=e, est_tilt=e, plan_tilt=e, cup_wrench=np.zeros((0, 6)),
                     pred_cup_wrench=np.zeros((0, 6)), env_normal=e, sealed=np.zeros(0, bool), modes=e,
                     cmd_p=np.zeros((0, 3)), cmd_q=np.zeros((0, 4)), est_status=e, ctl_status=e, step_ms=e,
                     compile_s=1.0, loop={"final_state": "STOP", "stop_reason": "tracking_error"}, wall_s=1.0)
    s = res.summary()
    assert s["steps"] == 0 and s["final_angle_deg"] is None and s["stop_reason"] == "tracking_error"
    json.dumps(s)

"""scripts/height_study.py and scripts/random_tilts.py pass the plant and stiffness options to
every run's TiltConfig (the runs themselves replaced by a stub: each is a full closed loop)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


def _stub(seen):
    def run_tilt(cfg, cup=None):
        seen.append(cfg)
        t = np.radians(np.array([0.0, 30.0, 60.0]))
        return SimpleNamespace(true_tilt=t, est_tilt=t, sealed=np.ones(3, bool), height=np.zeros((3, 4)))

    return run_tilt


@pytest.mark.parametrize("name, argv", [("random_tilts", ["--n", "2"]),
                                        ("height_study", ["--seeds", "0", "--modes", "observe"])])
def test_the_plant_and_stiffness_options_reach_every_run(name, argv, load_script, monkeypatch, capsys):
    from cupjax.experiments import tilt
    from cupjax.experiments.config import TiltConfig

    m = load_script(name)
    seen: list = []
    monkeypatch.setattr(tilt, "run_tilt", _stub(seen))
    assert m.main(argv) == 0
    assert seen and all(c.plant_cup == TiltConfig().plant_cup and c.stiffness_from == TiltConfig().stiffness_from
                        for c in seen)
    n = len(seen)
    assert m.main(argv + ["--plant-cup", "fitted", "--stiffness-from", "deformation"]) == 0
    assert len(seen) == 2 * n
    assert all(c.plant_cup == "fitted" and c.stiffness_from == "deformation" for c in seen[n:])
    with pytest.raises(SystemExit):
        m.main(argv + ["--plant-cup", "glued"])
    capsys.readouterr()


def test_the_height_study_runs_only_the_chosen_conditions(load_script, monkeypatch, capsys):
    from cupjax.experiments import tilt

    m = load_script("height_study")
    seen: list = []
    monkeypatch.setattr(tilt, "run_tilt", _stub(seen))
    assert m.main(["--seeds", "0", "--modes", "observe", "--conditions", "4 mm pad", "10 mm pad"]) == 0
    assert [c.pad_mm for c in seen] == [4.0, 10.0]
    assert "| 4 mm pad |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        m.main(["--conditions", "5 mm pad"])
    assert "--conditions: unknown '5 mm pad'" in capsys.readouterr().err


def test_the_scale_probe_recovers_the_scale_of_a_linear_cup_whatever_its_suction_pull(load_script, capsys):
    """scripts/scale_probe_study.py's secant match against a closed form: a linear cup
    X₀(W) = C (W − V e_z), probed on a cup whose elastic part is s times as stiff
    (W = V e_z + s C⁻¹ X), gives back s exactly; for a linear cup V cancels from the centred
    deformations, so every V gives the same ŝ (only the law's curvature makes V matter)."""
    m = load_script("scale_probe_study")
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    C = 1e-3 * (A @ A.T + 6 * np.eye(6))
    V, s = 12.0, 1.23
    ez = np.zeros(6)
    ez[2] = V
    X = 1e-3 * rng.normal(size=(9, 6)) + np.array([0, 0, -0.016, 0, 0, 0])
    W = ez + s * X @ np.linalg.inv(C).T
    grid = np.linspace(0.6, 1.6, 101)
    for v in (0.0, V, 30.0):  # the pull assumed by the probe; the model's own is V
        s_hat, cost = m.secant_scale(lambda q: (q - ez) @ C.T, X, W, v, grid)
        assert s_hat == pytest.approx(s, abs=1e-9) and cost.min() < 1e-20
    s_hat, _ = m.secant_scale(lambda q: (q - ez) @ C.T, X, W, V, grid[grid < 1.2])
    assert s_hat == pytest.approx(1.19)  # the grid's edge when s is off it (the test can fail)
    with pytest.raises(SystemExit):
        m.main(["--depth-mm", "0"])
    assert "--depth-mm must be > 0 mm, got 0.0" in capsys.readouterr().err

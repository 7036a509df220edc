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


def test_the_scale_probe_study_refuses_a_depth_that_is_not_positive(load_script, capsys):
    m = load_script("scale_probe_study")
    with pytest.raises(SystemExit):
        m.main(["--depth-mm", "0"])
    assert "--depth-mm must be > 0 mm, got 0.0" in capsys.readouterr().err

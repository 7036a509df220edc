"""scripts/reproduce_paper.py: the generated section of the results file, option parsing, and
one experiment end to end in quick mode (written into a tmp dir, never docs/)."""

import importlib.util
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "reproduce_paper.py"


@pytest.fixture(scope="module")
def rp():
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


def _section(rp, blocks):
    return rp.BEGIN + "\nold header\n\n" + "".join(
        f"{rp._block_begin(n)}\n{t}\n{rp._block_end(n)}\n" for n, t in blocks.items()) + rp.END


def test_update_rewrites_only_the_named_blocks(rp):
    before, after = "# Results\n\nhand-written intro\n\n", "\n\n## Later section\nby hand\n"
    text = before + _section(rp, {1: "### 1. old one", 3: "### 3. old three"}) + after
    new = rp.update_results(text, {3: "### 3. new three", 2: "### 2. new two"}, "HEADER")
    assert new.startswith(before) and new.endswith(after)
    assert new.count(rp.BEGIN) == new.count(rp.END) == 1
    assert "old header" not in new and "HEADER" in new
    blocks = rp.parse_blocks(new)
    assert sorted(blocks) == [1, 2, 3]
    assert blocks[1].strip() == "### 1. old one"
    assert blocks[3].strip() == "### 3. new three" and "old three" not in new
    # blocks in numeric order; idempotent
    assert [int(m) for m in re.findall(r"reproduce_paper:exp (\d+) -->", new)] == [1, 2, 3]
    assert rp.update_results(new, {}, "HEADER") == new


def test_update_appends_a_section_and_refuses_broken_markers(rp):
    new = rp.update_results("# Results\n\nby hand\n", {4: "four"}, "HEADER")
    assert new.startswith("# Results\n\nby hand\n") and rp.parse_blocks(new) == {4: "four\n\n"}
    with pytest.raises(ValueError, match="broken generated section"):
        rp.update_results("x " + rp.BEGIN + " y", {1: "z"}, "H")
    with pytest.raises(ValueError, match="broken generated section"):
        rp.update_results(rp.END + rp.BEGIN, {1: "z"}, "H")


def test_the_fitted_plants_section_stands_beside_the_analytic_one(rp):
    """``--plant-cup fitted`` rewrites only its own section; the analytic section, its blocks and
    the hand-written text around both stay as they were."""
    text = "# Results\n\nintro\n\n" + _section(rp, {1: "### 1. analytic one"}) + "\n\nby hand\n"
    fb, fe = rp.markers("fitted")
    assert (fb, fe) != (rp.BEGIN, rp.END) and rp.markers("analytic") == (rp.BEGIN, rp.END)
    new = rp.update_results(text, {1: "### 1. fitted one"}, rp.header("fitted", "deformation"), "fitted")
    assert new.startswith(text.rstrip())  # appended, nothing before it touched
    i, j = new.index(fb), new.index(fe)
    assert rp.parse_blocks(new[i:j]) == {1: "### 1. fitted one\n\n"}
    assert rp.parse_blocks(new[:i])[1].strip() == "### 1. analytic one"
    assert "deformation-space neighbours" in new[i:j] and "fitted" in new[i:j]  # the header names the configuration
    again = rp.update_results(new, {2: "### 2. fitted two"}, rp.header("fitted", "deformation"), "fitted")
    assert sorted(rp.parse_blocks(again[again.index(fb):again.index(fe)])) == [1, 2]
    assert again[:i] == new[:i]  # the analytic section is untouched
    assert rp.update_results(again, {1: "### 1. analytic again"}, "HEADER").count("fitted one") == 1


def test_only_is_parsed_in_priority_order_and_bad_numbers_are_refused(rp):
    assert rp.parse_only(None) == [1, 3, 4, 6, 5, 7, 2]
    assert rp.parse_only("2,1, 4") == [1, 4, 2]
    with pytest.raises(SystemExit, match="no experiment"):
        rp.parse_only("1,8")
    with pytest.raises(SystemExit, match="experiment numbers"):
        rp.parse_only("one")


def test_quick_experiment_one_end_to_end(rp, tmp_path):
    """Experiment 1 in quick mode (4° goal, 2 seeds) on the default (fitted) plant: the block
    tilts to the goal in every run, the table's mean ± std is that of the runs' final angles,
    the Fig. 3 PNG is written; the block names the plant and the stiffness source it ran with."""
    res, figs, raw = tmp_path / "results.md", tmp_path / "figs", tmp_path / "raw.json"
    res.write_text("# Results\n\nkept by hand\n")
    assert rp.main(["--quick", "--only", "1", "--results", str(res), "--figures", str(figs), "--json", str(raw),
                    "--no-progress"]) == 0
    text = res.read_text()
    assert text.startswith("# Results\n\nkept by hand\n")
    block = rp.parse_blocks(text)[1]
    assert "quick mode" in block and "seed 0" in block and "seed 1" in block
    cmd = "python scripts/reproduce_paper.py --plant-cup fitted --stiffness-from deformation --only 1 --quick"
    assert f"_Command: `{cmd}`" in block and "commit" not in block
    runs = json.loads(raw.read_text())["1"]
    finals = np.array([runs[k]["final_angle_deg"] for k in ("seed 0", "seed 1")])
    assert np.all(np.abs(finals - 4.0) < 1.0), finals
    assert all(not r["seal_lost"] and r["qp_failures"] == 0 for r in runs.values())
    assert f"{finals.mean():.2f}° ± {finals.std(ddof=1):.2f}°" in block
    png = figs / "paper_fitted_fig3_wood.png"
    assert png.stat().st_size > 10_000
    assert "](figs/paper_fitted_fig3_wood.png)" in block  # linked relative to the results file


def test_wrench_figure_takes_runs_of_unequal_length(tmp_path):
    """Figs. 4/5 helper: a stopped (shorter) run and a full one on the same axes."""
    from types import SimpleNamespace

    from cupjax.experiments.tilt import plot_wrench_conditions

    rng = np.random.default_rng(0)
    runs = {"long": SimpleNamespace(cup_wrench=rng.normal(size=(70, 6)), pred_cup_wrench=rng.normal(size=(70, 6))),
            "stopped": SimpleNamespace(cup_wrench=rng.normal(size=(7, 6)), pred_cup_wrench=np.zeros((0, 6)))}
    p = plot_wrench_conditions(runs, tmp_path / "sub" / "w.png", title="t", predicted=True)
    assert p.exists() and p.stat().st_size > 10_000

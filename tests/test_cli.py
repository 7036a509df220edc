"""The command line's contract (docs: README "Command line"; ``cupjax --help``): every verb's
``--help`` works and documents every option; the concepts shared by several verbs use one
name, one set of choices and one help text (``cupjax.cli.options.CONCEPTS``); bad values exit
with code 2 and one line naming the option and the value; a tilt that misses its goal exits 1;
``--out`` writes the summary (and plot) where it says; no package code defaults to a path
outside the repository."""

from __future__ import annotations

import ast
import importlib
import json
import re
import typing
import warnings
from pathlib import Path

import pytest

from cupjax import cli
from cupjax.cli import options as O
from cupjax.io.results import Results

REPO = Path(__file__).resolve().parents[1]

# concept -> its shared choices (the Literal of cupjax.cli.options)
CHOICES = {"block": O.BLOCKS, "estimator": O.ESTIMATORS, "backend": O.BACKENDS, "cup-coords": O.CUP_COORDS,
           "plant-contact": O.PLANT_CONTACTS, "plant-cup": O.PLANT_CUPS, "init-height": O.INIT_HEIGHTS}
# where a verb's option of a shared name is, on purpose, something else (with the reason)
EXCEPTIONS = {
    ("bench", "backend"): "a list of backend specs to time (interior:ITERS, boxosqp:TOL, …)",
    ("collect", "out"): "collect's result is the dataset checkpoint directory itself",
    ("plant-cup", "out"): "plant-cup fit's result is the parameter checkpoint directory itself",
}
# names that once said a shared concept in other words (must not come back)
SYNONYMS = {"--coords", "--task-file", "--calibration", "--data", "--no-no-noise", "--json-out", "--dataset-dir"}


def _options(verb: str) -> dict[str, object]:
    """option name (without --) -> argparse action of ``cupjax <verb>``."""
    import tyro.extras

    module = importlib.import_module(cli.VERBS[verb][0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        parser = tyro.extras.get_parser(module.main)
    out = {}
    for a in parser._actions:
        if "-h" in a.option_strings:
            continue
        names = [s for s in a.option_strings if s.startswith("--")] or [a.dest]
        out[names[0].removeprefix("--")] = a
    return out


def _help(action) -> str:
    return re.sub(r"\s*\((default|required)[^()]*\)\s*$", "", " ".join(str(action.help or "").split()))


@pytest.fixture(scope="module")
def options():
    return {verb: _options(verb) for verb in cli.VERBS}


def test_cupjax_help_lists_every_verb_and_the_exit_codes(capsys):
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert all(v in text for v in cli.VERBS)
    for code in (0, 1, 2):
        assert re.search(rf"^\s+{code}\s+\S", text, re.M), code
    assert "--out" in text


@pytest.mark.parametrize("verb", list(cli.VERBS))
def test_every_verb_has_help_and_every_option_has_help_text(verb, options, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([verb, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert f"cupjax {verb}" in text
    missing = [name for name, a in options[verb].items() if len(_help(a)) < 8]
    assert not missing, f"cupjax {verb}: options without help: {missing}"


def test_shared_concepts_use_one_name_one_set_of_choices_and_one_help(options):
    seen = {}
    for verb, opts in options.items():
        assert not (set(f"--{n}" for n in opts) & SYNONYMS), (verb, set(f"--{n}" for n in opts) & SYNONYMS)
        for name, a in opts.items():
            if (verb, name) in EXCEPTIONS:
                continue
            text = _help(a)
            if name in O.CONCEPTS:
                assert text.startswith(O.CONCEPTS[name]), f"cupjax {verb} --{name}: help is not the shared one"
                if name in CHOICES and a.choices is not None:
                    # an optional choice (default: the plant's) lists "None" too, in no fixed order
                    assert sorted(c for c in a.choices if c != "None") == sorted(CHOICES[name]), (verb, name, a.choices)
                seen.setdefault(name, set()).add(verb)
            else:  # another name carrying a shared concept's text is a synonym
                for concept, shared in O.CONCEPTS.items():
                    assert not text.startswith(shared), f"cupjax {verb} --{name} says --{concept} in other words"
    # the concepts the verbs share are used by more than one verb (the vocabulary is real)
    for concept in ("block", "goal-deg", "estimator", "backend", "cup-coords", "dataset", "k", "out", "json", "plant-cup"):
        assert len(seen.get(concept, ())) >= 2, (concept, seen.get(concept))


def test_verbs_that_produce_results_take_out(options):
    for verb in ("tilt", "baseline", "fit", "replay", "sweep", "sensitivity", "calibrate", "bench"):
        assert "out" in options[verb], verb
        assert _help(options[verb]["out"]).startswith(O.CONCEPTS["out"]), verb


def test_the_option_types_say_what_they_are():
    """Choices are Literals and files are Paths, not plain strings (for the shared concepts)."""
    from cupjax.cli import options as opts

    for alias, base in ((opts.Block, typing.Literal), (opts.Backend, typing.Literal), (opts.CupCoords, typing.Literal)):
        assert typing.get_origin(typing.get_args(alias)[0]) is base
    assert Path in typing.get_args(typing.get_args(opts.Dataset)[0])
    assert Path in typing.get_args(typing.get_args(opts.Out)[0])


BAD = [  # (argv, text the one line must hold)
    (["tilt", "--block", "plastic"], "--block 'plastic'"),
    (["tilt", "--goal-deg", "abc"], "--goal-deg"),
    (["tilt", "--backend", "osqp"], "--backend 'osqp'"),
    (["tilt", "--no-such-option"], "--no-such-option"),
    (["tilt", "--out", "results.txt"], "--out 'results.txt'"),
    (["tilt", "--video", "tilt.avi"], "--video 'tilt.avi'"),
    (["baseline", "--settle-steps", "many"], "--settle-steps"),
    (["fit", "--cup-coords", "body"], "--cup-coords 'body'"),
    (["fit", "--dataset", "no/such/file.json"], "no/such/file.json"),
    (["collect", "--block", "plastic"], "--block 'plastic'"),
    (["replay", "--bag", "x.bag"], "--task"),
    (["run", "--robot", "ur5"], "--robot 'ur5'"),
    (["sweep", "--estimator", "kalman"], "--estimator 'kalman'"),
    (["sensitivity", "--plant-contact", "glue"], "--plant-contact 'glue'"),
    (["calibrate", "--iters", "1.5"], "--iters"),
    (["sweep", "--plant-cup", "glued"], "--plant-cup 'glued'"),
    (["sensitivity", "--plant-cup", "glued"], "--plant-cup 'glued'"),
    (["calibrate", "--plant-cup", "glued"], "--plant-cup 'glued'"),
    (["tilt", "--stiffness-from", "torque"], "--stiffness-from 'torque'"),
    (["replay", "--task", "t.json", "--stiffness-from", "torque"], "--stiffness-from 'torque'"),
    (["bench", "--steps", "x"], "--steps"),
]


@pytest.mark.parametrize("argv,text", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_values_exit_2_with_one_line_naming_the_option_and_value(argv, text, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    cap = capsys.readouterr()
    lines = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(lines) == 1, cap.err
    assert lines[0].startswith(f"cupjax {argv[0]}: ") and text in lines[0], lines[0]
    assert "Traceback" not in cap.err and cap.out == ""


def test_a_library_value_error_is_one_line_and_cupjax_traceback_shows_it(tmp_path, capsys, monkeypatch):
    bad = tmp_path / "ds.txt"
    bad.write_text("x")
    assert cli.main(["fit", "--dataset", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cupjax fit: --dataset") and "\n" not in err
    monkeypatch.setenv("CUPJAX_TRACEBACK", "1")
    with pytest.raises(ValueError, match="--dataset"):
        cli.main(["fit", "--dataset", str(bad)])


class _FakeTilt:
    """Stands in for run_tilt's result: the CLI's exit code and files, not the physics."""

    def __init__(self, final_deg: float, seal_lost: bool = False):
        self.s = dict(final_angle_deg=final_deg, estimated_final_angle_deg=60.0, max_abs_estimation_error_deg=0.2,
                      seal_lost=seal_lost, peak_env_normal_force_N=2.0, peak_cup_force_N=1.5, qp_failures=0,
                      final_mode="RUNNING", height_estimate_mm=None, step_ms_median=1.0, step_ms_p99=2.0,
                      compile_s=1.0, goal_deg=60.0)

    def summary(self):
        return dict(self.s)


@pytest.mark.parametrize("final,seal_lost,code", [(59.5, False, 0), (60.9, False, 0), (58.7, False, 1),
                                                  (61.2, False, 1), (60.0, True, 1)])
def test_tilt_exits_1_when_it_misses_the_goal(final, seal_lost, code, monkeypatch, capsys):
    from cupjax.cli import tilt

    monkeypatch.setattr(tilt, "run_tilt", lambda cfg, progress, **hooks: _FakeTilt(final, seal_lost))
    assert cli.main(["tilt"]) == code
    text = capsys.readouterr().out
    assert ("NOT within" in text) == (code == 1)
    assert cli.main(["tilt", "--json"]) == code
    assert json.loads(capsys.readouterr().out)["goal_met"] == (code == 0)


def test_out_directory_and_out_json_file(monkeypatch, tmp_path, capsys):
    from cupjax.cli import tilt

    def fake_plot(res, path):
        Path(path).write_bytes(b"\x89PNG")
        return Path(path)

    monkeypatch.setattr(tilt, "run_tilt", lambda cfg, progress, **hooks: _FakeTilt(59.9))
    monkeypatch.setattr(tilt, "plot_tilt", fake_plot)
    assert cli.main(["tilt", "--out", str(tmp_path / "res")]) == 0
    s = json.loads((tmp_path / "res" / "tilt.json").read_text())
    assert s["final_angle_deg"] == 59.9 and s["goal_met"] is True
    assert s["plot"] == str(tmp_path / "res" / "tilt.png") and (tmp_path / "res" / "tilt.png").exists()
    assert "results:" in capsys.readouterr().out
    assert cli.main(["tilt", "--out", str(tmp_path / "a" / "main.json"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["out"] == str(tmp_path / "a" / "main.json")
    assert json.loads((tmp_path / "a" / "main.json").read_text())["out"] == str(tmp_path / "a" / "main.json")
    assert (tmp_path / "a" / "main.png").exists()


def test_results_paths():
    assert Results.of(None, "fit") is None
    r = Results.of("out", "fit")
    assert r.stem == Path("out/fit")
    r = Results.of("x/summary.json", "sweep")
    assert r.stem == Path("x/summary")
    with pytest.raises(ValueError, match="--out"):
        Results.of("sweep.npz", "sweep")


def test_fit_writes_its_summary(tmp_path, capsys):
    import numpy as np

    from cupjax.core.cup import CupDataset
    from cupjax.io.datasets import save_dataset

    rng = np.random.default_rng(5)
    X = np.c_[rng.normal(size=(80, 3)) * 0.003, rng.normal(size=(80, 3)) * 0.1]
    W = X @ np.diag([800.0, 800, 600, 0.3, 0.3, 0.5])
    p = save_dataset(CupDataset(X, W), tmp_path / "ds")
    assert cli.main(["fit", "--dataset", str(p), "--folds", "2", "--k", "10", "--cup-coords", "physical",
                     "--out", str(tmp_path / "r")]) == 0
    s = json.loads((tmp_path / "r" / "fit.json").read_text())
    assert s["n"] == 80 and s["cup_coords"] == "physical" and s["dataset"] == [str(p)]
    assert "results:" in capsys.readouterr().out


def test_no_package_code_defaults_to_a_path_outside_the_repository():
    """Only cupjax.paths knows where the paper's recordings sit beside a checkout (for scripts and
    tests); no other module calls it or holds such a path outside its docstrings."""
    offenders = []
    for path in sorted((REPO / "cupjax").rglob("*.py")):
        if path.name == "paths.py" and path.parent.name == "cupjax":
            continue
        tree = ast.parse(path.read_text())
        docs = {id(n.body[0].value) for n in ast.walk(tree)
                if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)) and n.body
                and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Name) and node.id == "paper_hardware":
                offenders.append(f"{path.relative_to(REPO)}: paper_hardware")
            if isinstance(node, ast.alias) and node.name == "paper_hardware":
                offenders.append(f"{path.relative_to(REPO)}: imports paper_hardware")
            if (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
                    and re.search(r"(\.\./|/)shared/|paper-hardware", node.value)):
                offenders.append(f"{path.relative_to(REPO)}: {node.value[:60]!r}")
    assert not offenders, offenders


def test_readme_says_where_the_recordings_come_from_and_the_exit_codes():
    text = (REPO / "README.md").read_text()
    assert "CaptainCabbage/suctioncup_cal" in text and "../shared/data/paper-hardware" in text
    assert re.search(r"exit code", text, re.I)


def _doc_commands():
    """(file, verb, option) for every ``cupjax <verb> … --option`` written in the docs and READMEs."""
    found = []
    files = [REPO / "README.md", REPO / "data" / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    for path in files:
        if not path.exists() or path.name == "api.md":
            continue
        text = path.read_text().replace("\\\n", " ")
        for m in re.finditer(r"(?:python -m )?cupjax (\w+)((?: +[^\s`|#]+)*)", text):
            verb, rest = m.group(1), m.group(2)
            if verb not in cli.VERBS:
                continue
            for opt in re.findall(r"(?<![\w-])--([a-z][a-z0-9-]*)", rest):
                found.append((path.name, verb, opt))
    return found


def test_the_docs_use_options_that_exist(options):
    """Every option the docs and READMEs write after ``cupjax <verb>`` is one of that verb's."""
    bad = []
    for name, verb, opt in _doc_commands():
        known = set(options[verb]) | {"help"}
        known |= {f"no-{n}" for n in options[verb]}
        if opt not in known:
            bad.append(f"{name}: cupjax {verb} --{opt}")
    assert not bad, sorted(set(bad))

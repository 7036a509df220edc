"""Every verb of ``cupjax --help`` checks its options before any work (issue 21): a value
outside its physical range, or an input path that is missing or unreadable, gives one line on
stderr naming the option and the expected unit or kind, exit code 2, no JAX trace and no
output written.  The ranges are those of ``cupjax.cli.options`` (``RANGES`` and the verb's
own checks); each case below is a value just outside one of them."""

from __future__ import annotations

import importlib

import pytest

from cupjax import cli
from cupjax.hw.loop import JaxCompileCounter

# (verb argv, option the line must name, unit or kind it must state); "{tmp}" is the test's folder
CASES = [
    (["tilt", "--goal-deg", "1000"], "--goal-deg", "deg"),
    (["tilt", "--goal-deg", "90"], "--goal-deg", "deg"),
    (["tilt", "--friction", "0"], "--friction", "friction coefficient"),
    (["tilt", "--seal-data", "{tmp}/none"], "--seal-data", "CupDataset"),
    (["tilt", "--pin-core", "4096"], "--pin-core", "CPU core"),
    (["tilt", "--probe-mm", "5"], "--probe-mm", "mm"),
    (["baseline", "--rate-deg", "0"], "--rate-deg", "deg/step"),
    (["run", "--goal-deg", "95"], "--goal-deg", "deg"),
    (["run", "--rated-force-n", "0,40,120"], "--rated-force-n", "N"),
    (["run", "--log", "{tmp}/no/such/dir/run.npz"], "--log", ".npz"),
    (["collect", "--core-fraction", "1.5"], "--core-fraction", "fraction"),
    (["collect", "--outer-z-min-mm", "3"], "--outer-z-min-mm", "mm"),
    (["sweep", "--goal-deg", "1000"], "--goal-deg", "deg"),
    (["sweep", "--table-offset-mm", "-50:0:3"], "--table-offset-mm", "mm"),
    (["sweep", "--friction", "0"], "--friction", "friction coefficient"),
    (["sweep", "--batch", "0"], "--batch", "count"),
    (["sweep", "--physics-dt-ms", "5"], "--physics-dt-ms", "ms"),
    (["sensitivity", "--goal-deg", "-5"], "--goal-deg", "deg"),
    (["sensitivity", "--mass-scale", "0"], "--mass-scale", "ratio"),
    (["sensitivity", "--rtol", "0"], "--rtol", "ratio"),
    (["calibrate", "--true-stiffness-scale", "0"], "--true-stiffness-scale", "ratio"),
    (["calibrate", "--steps", "0"], "--steps", "count"),
    (["calibrate", "--log", "{tmp}/garbage.npz"], "--log", ".npz"),
    (["fit", "--folds", "1"], "--folds", "count"),
    (["fit", "--k", "0"], "--k", "neighbours"),
    (["fit", "--dataset", "{tmp}/garbage.bag"], "--dataset", "garbage.bag"),
    (["replay", "--task", "{tmp}/none.json", "--bag", "{tmp}/garbage.bag"], "--task", "task JSON"),
    (["replay", "--task", "{tmp}/task.json", "--bag", "{tmp}/none.bag"], "--bag", ".bag"),
    (["replay", "--task", "{tmp}/task.json", "--bag", "{tmp}/garbage.bag"], "--bag", "not a readable ROS 1 bag"),
    (["replay", "--task", "{tmp}/task.json", "--log", "{tmp}/garbage.npz", "--k", "0"], "--k", "neighbours"),
    (["plant-cup", "fit", "--dataset", "{tmp}/none.json"], "--dataset", "JSON"),
    (["plant-cup", "fit", "--dataset", "{tmp}/task.json", "--holdout", "1.5"], "--holdout", "fraction"),
    (["bench", "--jitter", "2"], "--jitter", "fraction"),
    (["bench", "--batch", "0"], "--batch", "steps per call"),
    (["bench", "--backend", "interior:many"], "--backend", "interior:ITERS"),
]


def test_every_verb_is_covered():
    assert {argv[0] for argv, _, _ in CASES} == set(cli.VERBS)


@pytest.fixture(scope="module")
def traces():
    for module, _ in cli.VERBS.values():  # imports (and their module-level constants) outside the count
        importlib.import_module(module)
    counter = JaxCompileCounter()
    yield counter
    counter.close()


@pytest.mark.parametrize("argv,option,unit", CASES, ids=[" ".join(a) for a, _, _ in CASES])
def test_a_bad_option_is_refused_in_one_line_before_any_work(argv, option, unit, traces, tmp_path, monkeypatch,
                                                            capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "garbage.npz").write_bytes(b"\x93NUMPY not really")
    (tmp_path / "garbage.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)))
    (tmp_path / "task.json").write_text("{}")
    out = tmp_path / "out"
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    verb = argv[0]
    extra = {"collect": ["--out", str(out)], "run": [], "plant-cup": ["--out", str(out)] if "fit" in argv else []}
    argv = argv + extra.get(verb, ["--out", str(out)])
    before = traces()
    code = cli.main(argv)
    cap = capsys.readouterr()
    lines = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert code == 2, (code, cap.err)
    assert len(lines) == 1 and "Traceback" not in cap.err, cap.err
    assert lines[0].startswith(f"cupjax {verb}: ") and option in lines[0] and unit in lines[0], lines[0]
    assert traces() == before, f"a JAX trace ran before the refusal: {lines[0]}"
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["garbage.bag", "garbage.npz",
                                                                              "task.json"]


def test_the_trace_counter_sees_a_compile(traces):
    import jax

    before = traces()
    jax.jit(lambda x: x * 3.0 + 1.0)(2.0)
    assert traces() > before


@pytest.mark.parametrize("verb", ["replay", "fit"])
def test_an_unreadable_bag_is_one_line_naming_the_option_and_the_file(verb, hardware_dir, traces, tmp_path, capsys):
    bag = tmp_path / "truncated.bag"
    bag.write_bytes((hardware_dir / "runs" / "heavy_1.bag").read_bytes()[:3000])
    argv = ([verb, "--task", str(hardware_dir / "tasks" / "task_heavy.json"), "--bag", str(bag)] if verb == "replay"
            else [verb, "--dataset", str(bag)])
    before = traces()
    assert cli.main(argv + ["--out", str(tmp_path / "out")]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    option = "--bag" if verb == "replay" else "--dataset"
    assert len(lines) == 1 and lines[0].startswith(f"cupjax {verb}: {option}") and str(bag) in lines[0], lines
    assert traces() == before and not (tmp_path / "out").exists()


def test_bench_passes_checked_options_through_to_the_suite(monkeypatch):
    """The validating wrapper of ``cupjax bench`` keeps the suite's signature and forwards the
    parsed values unchanged (the suite itself is replaced: no benchmark runs)."""
    from cupjax.benchmarks import controller

    seen = {}
    monkeypatch.setattr(controller, "main", lambda **kw: seen.update(kw) or 0)
    assert cli.main(["bench", "--steps", "7", "--batch", "1", "3", "--backend", "interior:12@physical",
                     "--skip-reference"]) == 0
    assert seen["steps"] == 7 and seen["batch"] == (1, 3) and seen["backend"] == ("interior:12@physical",)
    assert seen["skip_reference"] is True and seen["k"] == 20

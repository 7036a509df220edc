"""Regenerate the paper's experiments (Cheng, Hou & Mason, §7.4; issue #5) on the simulated plant.

    python scripts/reproduce_paper.py                       # everything (order 1, 3, 4, 6, 5, 7, 2), default plant
    python scripts/reproduce_paper.py --only 1,3 --quick    # a subset, small goal and few seeds (smoke test)
    python scripts/reproduce_paper.py --results R.md --figures DIR --json RAW.json
    python scripts/reproduce_paper.py --plant-cup analytic --stiffness-from wrench   # the analytic plant

Writes one generated section of ``docs/results.md`` between the markers
``<!-- reproduce_paper:begin -->`` and ``<!-- reproduce_paper:end -->`` (the rest of the file
is left alone; ``--plant-cup fitted`` writes its own section, ``<!-- reproduce_paper
fitted:begin -->`` … ``end -->``, and ``docs/figures/paper_fitted_*.png``) and the figures ``docs/figures/paper_*.png``.  Inside the section each
experiment is its own block (``<!-- reproduce_paper:exp N -->`` … ``<!-- reproduce_paper:exp N
end -->``): ``--only`` rewrites just those blocks and keeps the others, and the file is
rewritten after every experiment, so an interrupted run keeps what it finished.  Every block
gives its command, its mode (full / quick) and the machine it ran on, and every row its
sensor seed.

Experiments (numbers as in issue #5):
 1. wooden cube, 60°, 5 seeds: final angle mean ± std; the paper's Fig. 3
 2. metal block, 10 seeds: final angle mean ± std (paper 62.19° ± 2.11°), failures reported
 3. table offsets −2…+2 mm and an 8 mm pad: final angles (paper 63.36° ± 0.86°); Fig. 4
 4. closed loop vs the open-loop baseline under ±1, ±2 mm: error ratio (≥ 5×), forces; Fig. 5
 5. the six cup positions of task_normal_contact1..6.json (skipped without the hardware data)
 6. point finger vs suction cup (control-QP feasibility, closed-loop runs) and lifting the
    metal block (static seal check and a lift run on the plant)
 7. estimator variants (energy / paper / fit) under model errors

All runs share one process, so the jitted controller step compiles once per static
configuration (estimator × finger) and the local cup model is fitted once.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
import traceback
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
HW = REPO.parent / "shared" / "data" / "paper-hardware"
BEGIN, END = "<!-- reproduce_paper:begin -->", "<!-- reproduce_paper:end -->"

ORDER = (1, 3, 4, 6, 5, 7, 2)  # priority order (the metal block last)
TITLES = {
    1: "Wooden cube, 60° goal, several seeds (paper Fig. 3)",
    2: "Metal block, 60° goal, several seeds",
    3: "Calibration errors: table offset and foam pad (paper Fig. 4)",
    4: "Closed loop vs the open-loop baseline (paper Fig. 5)",
    5: "Cup positions of task_normal_contact1..6",
    6: "Point finger vs suction cup; lifting the metal block",
    7: "Estimator variants under model error",
}
# the paper's hardware figures (§7.4)
PAPER_METAL = (62.19, 2.11)
PAPER_CALIB = (63.36, 0.86)
PAPER_OPEN = {"closed": 63.0, "open": 40.0}


def markers(plant_cup: str = "analytic") -> tuple[str, str]:
    """The generated section's (begin, end) markers: one section per plant cup, so the runs on
    the analytic and on the fitted plant (``--plant-cup``) stand side by side in one file."""
    if plant_cup == "analytic":
        return BEGIN, END
    return f"<!-- reproduce_paper {plant_cup}:begin -->", f"<!-- reproduce_paper {plant_cup}:end -->"


def _block_begin(n: int) -> str:
    return f"<!-- reproduce_paper:exp {n} -->"


def _block_end(n: int) -> str:
    return f"<!-- reproduce_paper:exp {n} end -->"


# ------------------------------------------------------------------------------------------
# the generated section of the results file


def parse_blocks(section: str) -> dict[int, str]:
    """The experiment blocks ({N: text between its markers}) of a generated section."""
    pat = re.compile(r"<!-- reproduce_paper:exp (\d+) -->\n(.*?)<!-- reproduce_paper:exp \1 end -->", re.S)
    return {int(m.group(1)): m.group(2) for m in pat.finditer(section)}


def update_results(text: str, blocks: dict[int, str], header: str, plant_cup: str = "analytic") -> str:
    """``text`` with its generated section (``markers(plant_cup)``) rebuilt from the old blocks
    updated by ``blocks``.

    Only the part between the section's markers changes; without them the section is appended."""
    begin, end = markers(plant_cup)
    i, j = text.find(begin), text.find(end)
    if (i < 0) != (j < 0) or (i >= 0 and j < i):
        raise ValueError(f"results file has a broken generated section: need both {begin} and {end}, in order")
    old = parse_blocks(text[i:j]) if i >= 0 else {}
    old.update(blocks)
    body = header.rstrip() + "\n\n" + "\n".join(
        f"{_block_begin(n)}\n{old[n].rstrip()}\n\n{_block_end(n)}\n" for n in sorted(old))
    section = f"{begin}\n{body}{end}"
    if i < 0:
        return text.rstrip() + "\n\n" + section + "\n"
    return text[:i] + section + text[j + len(end):]


HEADER = """## The paper's experiments (§7.4) on the analytic plant, regenerated

Generated by `python scripts/reproduce_paper.py --plant-cup analytic --stiffness-from
{stiffness_from}`; everything between the `reproduce_paper` markers is rewritten by it — edit
the script, not this text. The same experiments as the section above on the plant whose cup
is the analytic law (`cupjax.sim.cup_truth`, docs/plant.md §3), kept for comparison, with a
controller that learns from that plant's collection (`data/analytic_cup_dataset`, k = 20, K
from the {stiffness_from}-space neighbours, the seal identified from
`data/analytic_seal_dataset`); sticky pivot contact, BoxOSQP, 10 Hz F/T low-pass; each row
names its sensor seed. "Paper" columns are
the paper's hardware figures (§7.4); the hardware measured the *actual* angle by hand, we
read the plant's truth. Each block gives its command, its mode (`quick` = small goal and few
seeds: a smoke test, not a result) and the machine it ran on."""

HEADER_FITTED = """## The paper's experiments (§7.4) on the default plant, regenerated

Generated by `python scripts/reproduce_paper.py --plant-cup fitted --stiffness-from
{stiffness_from}`; everything between the `reproduce_paper fitted` markers is rewritten by
it — edit the script, not this text. The paper's experiments on the default plant, whose cup
is the law fitted to the paper's real calibration (`data/plant_cup`, docs/plant.md
§3b) with its seal (`PAPER_CUP_SEAL`), and a controller that knows only what it learned from
its own collection on that plant (`data/cup_dataset`: the cup model, k = 20, K from
the {stiffness_from}-space neighbours, and the seal identified from its slips with a σ̂
margin); every other setting `TiltConfig`'s default (BoxOSQP, the height observer, 10 Hz F/T
low-pass). Each row names its sensor seed; "paper" columns are the paper's hardware figures
(§7.4)."""


def header(plant_cup: str = "analytic", stiffness_from: str = "wrench") -> str:
    """The generated section's header for the plant cup and the controller's stiffness source."""
    return (HEADER if plant_cup == "analytic" else HEADER_FITTED).format(stiffness_from=stiffness_from)


# ------------------------------------------------------------------------------------------
# runs


@dataclasses.dataclass
class Failed:
    """A run that raised (its traceback's last line)."""

    error: str


class Context:
    """Runs (memoised by configuration), the cup model, the progress bar, output places."""

    def __init__(self, quick: bool, figures: Path, results: Path, bar=None, plant_cup: str = "analytic",
                 stiffness_from: str = "wrench"):
        from cupjax.experiments.config import TiltConfig, controller_cup

        self.quick = quick
        self.figures = figures
        self.results = results
        self.bar = bar
        self.plant_cup = plant_cup
        base = TiltConfig(goal_deg=4.0, settle_steps=2) if quick else TiltConfig()
        self.base = dataclasses.replace(base, plant_cup=plant_cup, stiffness_from=stiffness_from)
        self.cup = controller_cup(self.base)
        self.memo: dict = {}

    def cfg(self, **kw):
        return dataclasses.replace(self.base, **kw)

    def run(self, kind: str, cfg):
        """A closed-loop tilt (``kind = "tilt"``: TiltResult) or the open-loop baseline
        (``"open"``: OpenLoopResult); a run that raises comes back as :class:`Failed`."""
        key = (kind, cfg)
        if key in self.memo:
            return self.memo[key]
        from cupjax.experiments.baseline import run_open_loop
        from cupjax.experiments.tilt import run_tilt

        if self.bar is not None:
            self.bar.set_postfix_str(f"{kind} {describe(cfg)}"[:60])
        try:
            res = run_tilt(cfg, cup=self.cup) if kind == "tilt" else run_open_loop(cfg, cup=self.cup)
        except Exception as e:  # noqa: BLE001 - a failed run is a result to report, not a crash
            traceback.print_exc(file=sys.stderr)
            res = Failed(f"{type(e).__name__}: {e}".splitlines()[0][:160])
        self.memo[key] = res
        if self.bar is not None:
            self.bar.update(1)
        return res

    def fig(self, name: str) -> Path:
        """The figure's path; on a plant other than the analytic one, ``paper_*.png`` becomes
        ``paper_<plant>_*.png`` so the two sections' figures do not overwrite each other."""
        if self.plant_cup != "analytic":
            name = name.replace("paper_", f"paper_{self.plant_cup}_", 1)
        return self.figures / name

    def link(self, path: Path) -> str:
        rel = os.path.relpath(path, self.results.parent)
        return f"![{path.stem}]({rel})"


def describe(cfg) -> str:
    """Short label of a configuration's non-default fields."""
    from cupjax.experiments.config import TiltConfig

    d0 = dataclasses.asdict(TiltConfig())
    skip = ("goal_deg", "settle_steps", "plant_cup", "stiffness_from")
    parts = [f"{k}={v}" for k, v in dataclasses.asdict(cfg).items() if d0[k] != v and k not in skip]
    return ", ".join(parts) or "nominal"


def summary(res) -> dict:
    """The run's summary (TiltResult / OpenLoopResult), or {'error': ...}."""
    if isinstance(res, Failed):
        return {"error": res.error}
    return res.summary()


def tilt_of(res):
    """The TiltResult of a closed-loop or open-loop run (None for a failed run)."""
    if isinstance(res, Failed):
        return None
    return getattr(res, "tilt", res)


def exec_error_deg(res) -> float:
    r = tilt_of(res)
    if r is None or not len(r.true_tilt):
        return float("nan")
    return float(np.degrees(np.nanmax(np.abs(r.true_tilt - r.plan_tilt))))


def f2(x, unit="°") -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    return f"{x:.2f}{unit}"


def mean_std(xs) -> str:
    xs = np.asarray([x for x in xs if x is not None and np.isfinite(x)], float)
    if len(xs) == 0:
        return "–"
    return f"{xs.mean():.2f}° ± {xs.std(ddof=1) if len(xs) > 1 else 0.0:.2f}°"


def status_cells(s: dict) -> list[str]:
    """seal lost, QP failures / steps, final mode (stop reason)."""
    if "error" in s:
        return ["–", "–", f"error: {s['error']}"]
    mode = s.get("final_mode") or "–"
    if s.get("stop_reason"):
        mode += f" ({s['stop_reason']})"
    return ["yes" if s["seal_lost"] else "no", f"{s['qp_failures']} / {s['steps']}", mode]


def table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def final(s: dict):
    return s.get("final_angle_deg")


def seeds(quick: bool, n: int) -> list[int]:
    return list(range(2 if quick else n))


# ------------------------------------------------------------------------------------------
# experiments: configs_N(ctx) -> {label: (kind, cfg)}, report_N(ctx, runs) -> markdown


def configs_1(ctx):
    return {f"seed {k}": ("tilt", ctx.cfg(seed=k)) for k in seeds(ctx.quick, 5)}


def report_1(ctx, runs):
    from cupjax.experiments.tilt import plot_tilt_seeds

    rows, finals, above = [], [], []
    for label, res in runs.items():
        s = summary(res)
        r = tilt_of(res)
        if r is not None and len(r.true_tilt):
            above.append(float(np.nanmean(r.true_tilt[1:] > r.est_tilt[1:])))
        finals.append(final(s))
        rows.append([label, f2(final(s)), f2(s.get("estimated_final_angle_deg")), f2(s.get("max_abs_estimation_error_deg")),
                     f2(exec_error_deg(res))] + status_cells(s) + [""])
    rows.append(["**mean ± std**", f"**{mean_std(finals)}**", "", "", "", "", "", "", "Fig. 3 only (no number)"])
    goal = ctx.base.goal_deg
    good = [r for r in (tilt_of(x) for x in runs.values()) if r is not None]
    figs = ""
    if good:
        p = plot_tilt_seeds(good, ctx.fig("paper_fig3_wood.png"),
                            title=f"wooden cube, goal {goal:.0f}°, {len(good)} seeds (cf. the paper's Fig. 3)")
        figs = ctx.link(p)
    return "\n".join([
        f"Goal {goal:.0f}°; paper (hardware, 5 runs): angles and errors only as curves (Fig. 3), no"
        " final number printed; it notes that \"the actual angles are almost always larger than"
        " estimated angles\". Here the actual (plant) angle exceeds the estimate at "
        f"{100 * np.mean(above):.0f} % of the steps (mean over seeds)." if above else "",
        "",
        table(["run", "final (truth)", "final (estimate)", "max \\|est. error\\|", "max \\|execution error\\|",
               "seal lost", "QP failures / steps", "final mode", "paper (hardware)"], rows),
        "",
        figs,
    ])


def configs_2(ctx):
    return {f"seed {k}": ("tilt", ctx.cfg(block="metal", seed=k)) for k in seeds(ctx.quick, 10)}


def report_2(ctx, runs):
    from cupjax.experiments.tilt import plot_tilt

    rows, finals = [], []
    for label, res in runs.items():
        s = summary(res)
        finals.append(final(s))
        rows.append([label, f2(final(s)), f2(s.get("estimated_final_angle_deg")), f2(s.get("max_abs_estimation_error_deg")),
                     f2(s.get("peak_env_normal_force_N"), " N"), f2(s.get("peak_cup_force_N"), " N")] + status_cells(s) + [""])
    rows.append(["**mean ± std**", f"**{mean_std(finals)}**", "", "", "", "", "", "", "",
                 f"**{PAPER_METAL[0]:.2f}° ± {PAPER_METAL[1]:.2f}°** (10 runs)"])
    first = tilt_of(next(iter(runs.values()))) if runs else None
    figs = ctx.link(plot_tilt(first, ctx.fig("paper_metal_seed0.png"))) if first is not None and len(first.true_tilt) else ""
    try:
        from cupjax.experiments.config import controller_seal

        seal = f" Controller seal model: `{controller_seal(ctx.cfg(block='metal'))}` (`TiltConfig.seal = {ctx.base.seal!r}`)."
    except ImportError:
        seal = ""
    return "\n".join([
        f"Goal {ctx.base.goal_deg:.0f}°; paper (hardware, 10 runs): **{PAPER_METAL[0]:.2f}° ± {PAPER_METAL[1]:.2f}°**"
        f" (actual final angle).{seal}",
        "",
        table(["run", "final (truth)", "final (estimate)", "max \\|est. error\\|", "peak table normal", "peak cup force",
               "seal lost", "QP failures / steps", "final mode", "paper (hardware)"], rows),
        "",
        figs,
    ])


def _calib_conditions(ctx):
    offs = (-2.0, 0.0, 2.0) if ctx.quick else (-2.0, -1.0, 0.0, 1.0, 2.0)
    out = {f"table {o:+.0f} mm": ctx.cfg(table_offset_mm=o) for o in offs}
    out["8 mm foam pad"] = ctx.cfg(pad_mm=8.0)
    return out


def configs_3(ctx):
    return {k: ("tilt", c) for k, c in _calib_conditions(ctx).items()}


def report_3(ctx, runs):
    from cupjax.experiments.tilt import WRENCH_LABELS, plot_wrench_conditions

    rows, finals = [], []
    for label, res in runs.items():
        s = summary(res)
        if label != "table +0 mm":
            finals.append(final(s))
        rows.append([label, f"seed {ctx.base.seed}", f2(final(s)), f2(s.get("estimated_final_angle_deg")),
                     f2(s.get("max_abs_estimation_error_deg")), f2(s.get("peak_env_normal_force_N"), " N"),
                     f2(s.get("peak_cup_force_N"), " N")] + status_cells(s) + [""])
    rows.append(["**error-added runs (all but 0 mm)**", "", f"**{mean_std(finals)}**", "", "", "", "", "", "", "",
                 f"**{PAPER_CALIB[0]:.2f}° ± {PAPER_CALIB[1]:.2f}°**"])
    good = {k: tilt_of(v) for k, v in runs.items() if tilt_of(v) is not None}
    lines = [
        f"Goal {ctx.base.goal_deg:.0f}°; paper (hardware, ±1, ±2 mm and the 8 mm pad): final angles"
        f" **{PAPER_CALIB[0]:.2f}° ± {PAPER_CALIB[1]:.2f}°**. Table offset = true table height − nominal"
        " (+ = higher: the cup is pressed harder); the paper's \"+1 mm offset of the world frame origin\""
        " corresponds in direction to our −1 mm (our reading).",
        "",
        table(["condition", "seed", "final (truth)", "final (estimate)", "max \\|est. error\\|", "peak table normal",
               "peak cup force", "seal lost", "QP failures / steps", "final mode", "paper (hardware)"], rows),
    ]
    if len(good) > 1:
        n = min(len(r.cup_wrench) for r in good.values())
        W = np.stack([r.cup_wrench[:n] for r in good.values()])  # (conditions, T, 6)
        spread = np.mean(np.std(W, axis=0), axis=0)
        scale = np.mean(np.max(np.abs(W), axis=1), axis=0)
        lines += ["", "How much the cup wrench varies across the conditions (paper: \"the actual contact wrenches"
                  " do not vary a lot among errors\"): per axis, the mean over steps of the std across conditions,"
                  " beside the mean peak |value|:", "",
                  table(["axis"] + list(WRENCH_LABELS),
                        [["std across conditions"] + [f"{x:.3g}" for x in spread],
                         ["peak \\|value\\|"] + [f"{x:.3g}" for x in scale]])]
        p = plot_wrench_conditions(good, ctx.fig("paper_fig4_wrenches.png"),
                                   title="true cup wrench on the block under calibration errors (cf. the paper's Fig. 4)")
        lines += ["", ctx.link(p)]
    return "\n".join(lines)


def _open_offsets(ctx):
    return (-2.0, 2.0) if ctx.quick else (-2.0, -1.0, 0.0, 1.0, 2.0)


def configs_4(ctx):
    out = {}
    for o in _open_offsets(ctx):
        out[f"closed {o:+.0f}"] = ("tilt", ctx.cfg(table_offset_mm=o))
        out[f"open {o:+.0f}"] = ("open", ctx.cfg(table_offset_mm=o))
    return out


def report_4(ctx, runs):
    from cupjax.experiments.tilt import plot_wrench_conditions

    goal = ctx.base.goal_deg
    rows, met = [], []
    for o in _open_offsets(ctx):
        c, op = summary(runs[f"closed {o:+.0f}"]), summary(runs[f"open {o:+.0f}"])
        ec = abs(final(c) - goal) if final(c) is not None else float("nan")
        eo = abs(final(op) - goal) if final(op) is not None else float("nan")
        ratio = float("nan") if not (np.isfinite(ec) and np.isfinite(eo)) else (eo / ec if ec > 0 else float("inf"))
        if o != 0.0:
            ok = ratio >= 5.0
            met.append(ok)
            rtxt = f"{eo:.2f} / {ec:.2f} = **{ratio:.1f}×** ({'met' if ok else 'not met'})"
        else:
            rtxt = f"{eo:.2f} / {ec:.2f} (reference)"
        paper = (f"{PAPER_OPEN['closed']:.0f}° / {PAPER_OPEN['open']:.0f}° (the paper's +1 mm world-frame error)"
                 if o == -1.0 else "")
        rows.append([f"{o:+.0f} mm", f"seed {ctx.base.seed}", f2(final(c)), f2(final(op)), rtxt,
                     f"{f2(c.get('peak_env_normal_force_N'), '')} / {f2(op.get('peak_env_normal_force_N'), ' N')}",
                     f"{f2(c.get('peak_cup_force_N'), '')} / {f2(op.get('peak_cup_force_N'), ' N')}",
                     f"{'yes' if c.get('seal_lost') else 'no'} / {'yes' if op.get('seal_lost') else 'no'}",
                     f2(op.get("offline_s"), " s"), paper])
    lines = [
        f"Goal {goal:.0f}°, the same plant errors for both; open loop = `cupjax.experiments.baseline.run_open_loop`"
        " (max-margin wrench plan + cup inversion offline, executed without feedback). Paper (hardware,"
        f" +1 mm world-frame error, the block lifted): closed loop **{PAPER_OPEN['closed']:.0f}°**, open loop"
        f" **{PAPER_OPEN['open']:.0f}°**, put beside our −1 mm (table lower than planned: the direction in which the"
        " paper's open loop lifted the block; our reading of the sign); target (DESIGN §5): open-loop"
        " |final − goal| ≥ 5× the closed loop's under ±1 and ±2 mm.",
        "",
        table(["table offset", "seed", "closed final", "open final", "\\|error\\| open / closed",
               "peak table normal closed / open", "peak cup force closed / open", "seal lost closed / open",
               "offline plan", "paper closed / open"], rows),
        "",
        f"5× target met at {sum(met)} of {len(met)} offsets.",
    ]
    cl, op = tilt_of(runs["closed -2"]), tilt_of(runs["open -2"])
    if cl is not None and op is not None:
        # drop the open loop's approach periods (run_open_loop's default 5): row k of both is then plan step k + 1
        op = dataclasses.replace(op, cup_wrench=op.cup_wrench[5:], pred_cup_wrench=op.pred_cup_wrench[5:])
        p = plot_wrench_conditions({"closed loop (ours)": cl, "open loop (baseline)": op},
                                   ctx.fig("paper_fig5_closed_vs_open.png"),
                                   title="cup wrench at a −2 mm table offset: closed loop vs open loop (cf. the paper's Fig. 5)")
        lines += ["", ctx.link(p)]
    return "\n".join(lines)


def _contact_tasks():
    """[(task file, block, contact preset)] of task_normal_contact1..6 (empty without the data)."""
    from cupjax.cli._scenario import preset_from_task

    out = []
    for i in range(1, 7):
        p = HW / "tasks" / f"task_normal_contact{i}.json"
        if p.exists():
            block, contact = preset_from_task(p)
            out.append((p, block, contact))
    return out


def configs_5(ctx):
    return {p.name: ("tilt", ctx.cfg(block=b, contact=c)) for p, b, c in _contact_tasks()}


def _paper_logged_final(task_path: Path) -> float | None:
    """The paper's own recorded final estimate (deg) in the matching hardware bag, if present."""
    from cupjax.core.task import load_task_file
    from cupjax.experiments.replay import load_run, paper_tilt

    bag = HW / "runs" / (task_path.stem.replace("task_", "") + ".bag")
    if not bag.exists():
        return None
    try:
        tf = load_task_file(task_path)
        th = paper_tilt(tf.task, load_run(bag, tf))
        return None if th is None else float(np.degrees(th[-1]))
    except Exception as e:  # noqa: BLE001 - the column is informative only
        print(f"reproduce_paper: could not read {bag}: {e}", file=sys.stderr)
        return None


def report_5(ctx, runs):
    from cupjax.sim.scene import WOOD_CONTACT_X

    tasks = _contact_tasks()
    if not tasks:
        return (f"Skipped: the paper's task files `{HW / 'tasks'}/task_normal_contact1..6.json` are not here"
                " (the hardware data is not shipped with the repository).")
    rows, finals = [], []
    for p, _block, contact in tasks:
        s = summary(runs[p.name])
        finals.append(final(s))
        rows.append([f"`{p.name}`", f"{WOOD_CONTACT_X[contact] * 1e3:+.2f}", f"seed {ctx.base.seed}", f2(final(s)),
                     f2(s.get("estimated_final_angle_deg")), f2(s.get("max_abs_estimation_error_deg"))]
                    + status_cells(s) + [f2(_paper_logged_final(p))])
    rows.append(["**mean ± std**", "", "", f"**{mean_std(finals)}**", "", "", "", "", "", ""])
    return "\n".join([
        f"Goal {ctx.base.goal_deg:.0f}°, wooden cube, the cup at each task file's position (mapped onto the"
        " plant's presets by `cupjax.cli._scenario.preset_from_task`). The paper prints no final angle for these"
        " (video only); the last column is the paper's own *estimate* at the end of the matching hardware log"
        " (`object position` in `runs/normal_contactN.bag`), not a measured angle.",
        "",
        table(["task", "cup x (mm)", "seed", "final (truth)", "final (estimate)", "max \\|est. error\\|", "seal lost",
               "QP failures / steps", "final mode", "paper's logged final estimate"], rows),
    ])


def _point_runs(ctx):
    """(label, block, contact) of the closed-loop point-finger / cup comparison."""
    wood = ((0, "wood, cup x = +23.04 mm (task_normal)"), (3, "wood, cup x = 0 (contact3)"),
            (6, "wood, cup x = −23.04 mm (contact6)"))
    if ctx.quick:
        wood = (wood[0], wood[2])
    return [(lab, "wood", c) for c, lab in wood] + [("metal block", "metal", 0)]


def configs_6(ctx):
    out = {}
    for lab, block, c in _point_runs(ctx):
        for finger in ("cup", "point"):
            out[f"{finger}: {lab}"] = ("tilt", ctx.cfg(block=block, contact=c, finger=finger))
    return out


def point_finger_feasibility(cfgs, cases, cup) -> list[list[dict]]:
    """The controller's point-finger control QP (``finger="point"``) for one step of +1°, for each
    configuration in ``cfgs`` (the task) and each ``(angle_deg, press_m)`` in ``cases``: the block
    rotated about its pivot edge by angle_deg (deg), the finger tip at the contact point, the
    flange ``press_m`` (m) closer along the cup axis than that (> 0: as when a compliant cup is
    pressed; a rigid tip would be inside the block).  Solved with the controller's backend and
    the interior point.  Returns per cfg, per case: ``ok_ctl`` / ``ok_ip`` (solved), ``status``
    names, ``finger_force_N`` (the interior point's planned finger force)."""
    import jax
    import jax.numpy as jnp

    from cupjax.core import control as Ct
    from cupjax.core import qp as Q
    from cupjax.core import spatial as sp
    from cupjax.core import system as S
    from cupjax.core.plan import TiltPlan, tilt_goal
    from cupjax.experiments.baseline import object_trajectory
    from cupjax.experiments.config import make_controller, make_scenario

    params = [make_controller(dataclasses.replace(c, finger="point"), make_scenario(c), cup=cup) for c in cfgs]
    p0 = params[0]
    names = ("UNSOLVED", "SOLVED", "DUAL_INFEASIBLE", "PRIMAL_INFEASIBLE", "INVALID")  # cupjax.core.qp status codes

    @jax.jit
    def solve(task, weights, phi, press_m):
        g = object_trajectory(task, phi[None])
        g_o = sp.Pose(g.R[0], g.p[0])
        L = task.gripper_length - press_m
        g_h = sp.pose_compose(S.contact_frame(task, g_o), sp.Pose(jnp.eye(3), -jnp.stack([0.0, 0.0, L])))
        plan = TiltPlan(jnp.stack([0.0, phi + jnp.radians(1.0)]), p0.plan.max_step)
        S_v, v_goal, _ = tilt_goal(plan, task, 0, g_o)
        lam_prev = jnp.zeros(Ct.n_variables(task) - 12)
        anchors = S.env_points_world(task, task.initial_object_pose())
        qp = Ct.control_qp(task, jnp.eye(6), jnp.zeros(6), g_o, g_h, g_h.R, S_v, v_goal, lam_prev, weights,
                           "point", p0.ctl_rank, anchors)
        return Q.solve(qp, p0.ctl_backend), Q.solve(qp, Q.InteriorPointBackend(iters=40))

    out = []
    for pr in params:
        row = []
        for phi, press in cases:
            a, b = solve(pr.task, pr.ctl_weights, jnp.radians(jnp.asarray(float(phi))), jnp.asarray(float(press)))
            f = np.asarray(b.x[-6:-3]) if bool(b.ok) else np.full(3, np.nan)
            row.append({"angle_deg": float(phi), "press_m": float(press), "ok_ctl": bool(a.ok), "ok_ip": bool(b.ok),
                        "status_ctl": names[int(a.status)], "status_ip": names[int(b.status)],
                        "finger_force_N": float(np.linalg.norm(f))})
        out.append(row)
    return out


def lift_check(cfg, steps: int = 30, dz: float = 2e-3) -> dict:
    """Can the cup simply lift the block?  (a) static: the cup wrench that holds the block level
    in the air (env forces zero; N, N·m at C' in C' axes) against the controller's seal model
    (the paper's box) and the plant's true ring seal (margins, N; < 0 = the seal breaks);
    (b) a lift run on the plant: from the start pose (cup compressed) the flange goes straight
    up ``dz`` per control period for ``steps`` periods, no feedback."""
    import jax.numpy as jnp

    from cupjax.core import seal as SE
    from cupjax.core import system as S
    from cupjax.experiments.config import make_scenario, make_task
    from cupjax.sim import MujocoPlant

    sc = make_scenario(cfg)
    task = make_task(sc)
    g_o = task.initial_object_pose()
    nf = 3 * task.n_contacts
    T = np.asarray(S.object_wrench_map(task, g_o))[:, nf:]
    lam = np.linalg.lstsq(T, -np.asarray(S.gravity_wrench(task, g_o)), rcond=None)[0]
    plant = MujocoPlant(sc)
    p0, q0 = sc.start_hand_pose()
    z0 = float(plant.truth().block_pos[2])
    lift, sealed, tb = 0.0, True, None
    for k in range(1, steps + 1):
        plant.robot.command(np.asarray(p0) + np.array([0.0, 0.0, dz * k]), q0)
        plant.advance(sc.control_dt)
        tr = plant.truth()
        lift = max(lift, float(tr.block_pos[2]) - z0)
        sealed = sealed and bool(tr.sealed)
        tb = tb if tb is not None else tr.seal_break_time
    return {"block": cfg.block, "weight_N": float(sc.true_mass * 9.81), "lam_c": lam.tolist(),
            "box_margin_N": float(SE.margin(task.seal, jnp.asarray(lam))),
            "ring_margin_N": float(SE.margin(sc.seal, jnp.asarray(lam))),
            "ring_seal": {k: float(getattr(sc.seal, k)) for k in ("vacuum_force", "mu", "kappa")},
            "start_compression_mm": float(sc.start_compression) * 1e3,
            "hand_rise_mm": steps * dz * 1e3, "max_block_lift_mm": lift * 1e3, "sealed_at_end": sealed,
            "seal_break_time_s": tb}


def _ring_text(d: dict) -> str:
    """The plant's ring seal of a :func:`lift_check` result, in words."""
    r = d.get("ring_seal")
    return "–" if not r else f"V = {r['vacuum_force']:.3g} N, μ = {r['mu']:.2g}, κ = {r['kappa']:.3g} N"


def report_6(ctx, runs):
    from cupjax.sim.scene import WOOD_CONTACT_X

    angles = (0.0, 30.0) if ctx.quick else (0.0, 15.0, 30.0, 45.0, 59.0)
    rows = []
    cases = [(f"wood, x = {x * 1e3:+.2f} mm" + (" (task_normal)" if c == 0 else f" (contact{c})"), "wood", c)
             for c, x in enumerate(WOOD_CONTACT_X)] + [("metal block, x = +13.63 mm", "metal", 0)]
    press = 0.016  # the plant's start compression of the cup (Scenario.start_compression)
    qcases = [(a, 0.0) for a in angles] + [(0.0, press)]
    table_a = point_finger_feasibility([ctx.cfg(block=b, contact=c) for _, b, c in cases], qcases, ctx.cup)
    for (lab, _, _), res in zip(cases, table_a):
        cells = []
        for r in res:
            if r["ok_ctl"] and r["ok_ip"]:
                cells.append(f"yes ({r['finger_force_N']:.1f} N)")
            elif not r["ok_ctl"] and not r["ok_ip"]:
                cells.append(f"**no** ({r['status_ip']})")
            else:
                cells.append(f"backends disagree ({r['status_ctl']} / {r['status_ip']})")
        rows.append([lab] + cells)
    lines = [
        "**(a) The control QP with a rigid point finger** (`finger=\"point\"`: push only, Coulomb friction"
        " μ = 0.5, no torque, the tip moving with the contact point), one +1° step at each tilt, the block"
        " rotated about its pivot edge (+x); solved with the controller's BoxOSQP and the interior point"
        " (\"yes\" = both solve, with the planned finger force; \"no\" = both report the status shown). The"
        " paper: \"a point finger without suction cannot perform counter-clockwise block tilting with the"
        " finger contact location on the right half of the object\"; here the far half from the pivot edge"
        " is x < 0. (From 45° on, the cube's centre of mass is over or past the pivot edge, so gravity"
        " alone carries the tilt and almost no finger force is needed.)",
        "",
        table(["cup / finger position"] + [f"{a:.0f}° → {a + 1:.0f}°" for a in angles]
              + [f"0° → 1°, flange {press * 1e3:.0f} mm closer (the plant's start pose)"], rows),
        "",
        f"**(b) Closed-loop tilts** (goal {ctx.base.goal_deg:.0f}°, seed {ctx.base.seed}) with each finger model in the"
        " controller. The plant always has the compliant cup and starts with it compressed"
        f" {press * 1e3:.0f} mm, a state a rigid point finger cannot be in"
        + (" (last column of (a): infeasible at every position)" if not any(r[-1]["ok_ip"] for r in table_a) else "")
        + "; so the point-finger rows test the controller's start, not the task (in our smoke runs their"
        " outcome differed between two processes for the same configuration; not investigated):",
        "",
    ]
    rr = []
    for lab, _block, _c in _point_runs(ctx):
        for finger in ("cup", "point"):
            s = summary(runs[f"{finger}: {lab}"])
            rr.append([lab, finger, f2(final(s)), f2(s.get("max_abs_estimation_error_deg"))] + status_cells(s))
    lines += [table(["task", "finger in the control QP", "final (truth)", "max \\|est. error\\|", "seal lost",
                     "QP failures / steps", "final mode"], rr), ""]
    lr, d = [], {}
    for block in ("wood", "metal"):
        d = lift_check(ctx.cfg(block=block))
        lc = d["lam_c"]
        lr.append([block, f"{d['weight_N']:.2f} N", f"f_z = {lc[2]:+.2f} N, τ_y = {lc[4]:+.3f} N·m",
                   f"{d['box_margin_N']:+.2f} N", f"{d['ring_margin_N']:+.2f} N",
                   f"{d['max_block_lift_mm']:.1f} mm of {d['hand_rise_mm']:.0f} mm",
                   "held" if d["sealed_at_end"] else f"**broke** at t = {d['seal_break_time_s']:.2f} s"])
    lines += [
        "**(c) Lifting instead of tilting.** Static check: the cup wrench that holds the block level in the"
        " air (no table force), against the paper's box seal bounds (|f_z| ≤ 10 N, |τ_y| ≤ 0.056 N·m) and the"
        f" plant cup's true ring seal ({_ring_text(d)}: the plant's truth; the controller's ring is"
        " identified from a collection, docs/seal.md); margin < 0 means the seal breaks. Lift run: on the plant, the flange"
        " rises straight up 2 mm per 0.1 s from the start"
        f" pose (cup compressed {d.get('start_compression_mm', float('nan')):.0f} mm), no feedback.",
        "",
        table(["block", "weight", "holding wrench (C' axes)", "box-seal margin", "ring-seal margin",
               "block lifted (lift run)", "seal in the lift run"], lr),
    ]
    return "\n".join(lines)


def _est_conditions(ctx):
    c = {"no error": {}, "stiffness ×0.8": {"stiffness_scale": 0.8}}
    if not ctx.quick:
        c.update({"stiffness ×1.2": {"stiffness_scale": 1.2}, "table −2 mm": {"table_offset_mm": -2.0},
                  "table +2 mm": {"table_offset_mm": 2.0}})
    return c


ESTIMATORS = ("energy", "paper", "fit")


def configs_7(ctx):
    return {f"{e}: {k}": ("tilt", ctx.cfg(estimator=e, **kw)) for e in ESTIMATORS for k, kw in _est_conditions(ctx).items()}


def report_7(ctx, runs):
    rows = []
    for k in _est_conditions(ctx):
        cells = [k]
        for e in ESTIMATORS:
            s = summary(runs[f"{e}: {k}"])
            if "error" in s:
                cells.append(f"error: {s['error']}")
                continue
            txt = f"{f2(s['max_abs_estimation_error_deg'])} / {f2(s['estimated_final_angle_deg'] - s['final_angle_deg'])}" \
                  f" / {f2(s['final_angle_deg'])}"
            if s["seal_lost"] or s["qp_failures"] or s["final_mode"] != "RUNNING":
                txt += f" ({'seal lost, ' if s['seal_lost'] else ''}{s['qp_failures']} QP failures, {s['final_mode']})"
            cells.append(txt)
        rows.append(cells)
    return "\n".join([
        f"Goal {ctx.base.goal_deg:.0f}°, wooden cube, seed {ctx.base.seed}. Each cell: max |estimation error| /"
        " final estimation error (estimate − truth) / final angle (truth). `energy`: the library's default"
        " (the cup's elastic energy in the QP); `paper`: the paper's eq. 6 as printed (measurement fit);"
        " `fit`: our reading of the paper's hardware code (`docs/replay.md`). Model errors are the plant's,"
        " unknown to the estimator (stiffness: the true cup's energy scale). The paper reports no estimator"
        " comparison.",
        "",
        table(["model error"] + [f"`{e}`" for e in ESTIMATORS], rows),
    ])


EXPERIMENTS = {n: (globals()[f"configs_{n}"], globals()[f"report_{n}"]) for n in range(1, 8)}


# ------------------------------------------------------------------------------------------


def _machine() -> str:
    """The machine in words, for the blocks' header: a CPU's cores and architecture, or the accelerator."""
    import platform

    import jax

    dev = jax.devices()[0]
    return f"a {os.cpu_count()}-core {platform.machine()} CPU" if dev.platform == "cpu" else f"one {dev.device_kind}"


def parse_only(text: str | None) -> list[int]:
    """``"1,3,4"`` → [1, 3, 4] in the priority order; None → all."""
    if text is None:
        return list(ORDER)
    try:
        want = {int(x) for x in text.split(",") if x.strip()}
    except ValueError:
        raise SystemExit(f"--only: expected experiment numbers 1..7 separated by commas, got {text!r}") from None
    bad = sorted(want - set(ORDER))
    if bad or not want:
        raise SystemExit(f"--only: no experiment {bad or text!r}; choose from 1..7")
    return [n for n in ORDER if n in want]


def main(argv=None) -> int:
    global HW
    from cupjax.experiments.config import TiltConfig
    from cupjax.sim.cup_law import DEFAULT_PLANT_CUP

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke test: 4° goal, 2 settle steps, 2 seeds, fewer conditions")
    ap.add_argument("--only", help="comma-separated experiment numbers (1..7); default all, run in the order 1,3,4,6,5,7,2")
    ap.add_argument("--results", type=Path, default=REPO / "docs" / "results.md", help="markdown file to update")
    ap.add_argument("--figures", type=Path, default=REPO / "docs" / "figures", help="folder for the PNG figures")
    ap.add_argument("--json", type=Path, default=None, help="also write every run's summary (JSON) here")
    ap.add_argument("--hardware", type=Path, default=HW,
                    help="the paper's hardware data (task files, bags; read only); default ../shared/data/paper-hardware")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    ap.add_argument("--plant-cup", choices=("analytic", "fitted"), default=DEFAULT_PLANT_CUP,
                    help="the plant's cup law: fitted (the default plant: the law fitted to the real cup,"
                         " data/plant_cup; the section 'reproduce_paper fitted', figures paper_fitted_*.png) or"
                         f" analytic (cup_truth; the section 'reproduce_paper'); default {DEFAULT_PLANT_CUP}")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default=TiltConfig().stiffness_from,
                    help="where the controller's local stiffness K comes from (TiltConfig.stiffness_from): the"
                         f" wrench-space or the deformation-space neighbours; default {TiltConfig().stiffness_from}")
    args = ap.parse_args(argv)
    only = parse_only(args.only)
    HW = args.hardware
    args.figures.mkdir(parents=True, exist_ok=True)
    if not args.results.exists():
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text("# Results\n")
    head = header(args.plant_cup, args.stiffness_from)
    update_results(args.results.read_text(), {}, head, args.plant_cup)  # refuse a broken file before hours of runs

    from tqdm import tqdm

    import cupjax

    cupjax.configure()  # float64

    ctx = Context(args.quick, args.figures, args.results, plant_cup=args.plant_cup, stiffness_from=args.stiffness_from)
    opts = f" --plant-cup {args.plant_cup} --stiffness-from {args.stiffness_from}"
    plans = {n: EXPERIMENTS[n][0](ctx) for n in only}
    distinct = {job for p in plans.values() for job in p.values()}
    ctx.bar = tqdm(total=len(distinct), desc="reproduce_paper runs", unit="run", disable=args.no_progress,
                   file=sys.stderr)
    raw: dict = {}
    for n in only:
        t0 = time.perf_counter()
        runs = {label: ctx.run(kind, cfg) for label, (kind, cfg) in plans[n].items()}
        body = EXPERIMENTS[n][1](ctx, runs)
        wall = time.perf_counter() - t0
        mode = "**quick mode (smoke test, not a result)**" if args.quick else "full"
        cmd = f"python scripts/reproduce_paper.py{opts} --only {n}" + (" --quick" if args.quick else "")
        block = (f"### {n}. {TITLES[n]}\n\n_Command: `{cmd}` ({mode}, {len(runs)} runs, shared with other"
                 f" experiments where the configuration is the same; {wall / 60:.1f} min on {_machine()})._\n\n{body}")
        args.results.write_text(update_results(args.results.read_text(), {n: block}, head, args.plant_cup))
        raw[n] = {label: summary(r) for label, r in runs.items()}
        if args.json is not None:
            args.json.write_text(json.dumps(raw, indent=1, default=str))
        tqdm.write(f"experiment {n} written to {args.results} ({wall:.0f} s)", file=sys.stderr)
    ctx.bar.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Robustness sweeps: many closed-loop episodes (``cupjax.experiments.rollout``) over scenario grids.

A sweep is a table of scenarios (one row per episode: table offset (m), pad (m), mass
scale, stiffness scale, friction, noise seed), built as a full grid
(:func:`grid_table`) or uniformly at random within ranges (:func:`random_table`), run
in batches of ``batch`` episodes (``rollout.rollout_batch``: vmap, sharded over every
local device), and summarised per episode: final tilt error, seal loss, success
(|final − goal| ≤ 1° without seal loss), peak forces.  The imperative parts (progress
bar, files, plots) are here; the episodes are pure.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cupjax.experiments.rollout import (
    SWEPT,
    EpisodeScenario,
    check_pad,
    place_batch,
    summary_batch_fn,
)

__all__ = ["parse_range", "grid_table", "random_table", "run_sweep", "save_sweep", "plot_sweep", "NOMINAL",
           "PAPER_RANGES"]

#: nominal value of each swept parameter (SI)
NOMINAL = dict(table_offset=0.0, pad=0.0, mass_scale=1.0, stiffness_scale=1.0, friction=1.0)
#: the robustness ranges of the brief (SI): ±3 mm table, 0–10 mm pad, mass ×0.8–1.2, stiffness ×0.7–1.3
PAPER_RANGES = dict(table_offset=(-3e-3, 3e-3), pad=(0.0, 10e-3), mass_scale=(0.8, 1.2), stiffness_scale=(0.7, 1.3))


def parse_range(text: str, scale: float = 1.0, name: str = "range") -> tuple[float, float, int]:
    """``"LO:HI:N"`` (or a single value ``"V"``) → (lo·scale, hi·scale, N)."""
    parts = str(text).split(":")
    try:
        if len(parts) == 1:
            v = float(parts[0]) * scale
            return v, v, 1
        if len(parts) != 3:
            raise ValueError
        lo, hi, n = float(parts[0]) * scale, float(parts[1]) * scale, int(parts[2])
    except ValueError:
        raise ValueError(f"{name}: expected LO:HI:N or a single number, got {text!r}") from None
    if n < 1 or not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
        raise ValueError(f"{name}: need finite LO ≤ HI and N ≥ 1, got {text!r}")
    return lo, hi, n


def _check(table: dict) -> dict:
    n = {len(v) for v in table.values()}
    if len(n) != 1:
        raise ValueError(f"sweep table columns differ in length: { {k: len(v) for k, v in table.items()} }")
    missing = [k for k in (*SWEPT, "seed") if k not in table]
    if missing:
        raise ValueError(f"sweep table lacks columns {missing}")
    if np.any(np.asarray(table["pad"]) < 0) or np.any(np.asarray(table["mass_scale"]) <= 0) \
            or np.any(np.asarray(table["stiffness_scale"]) <= 0) or np.any(np.asarray(table["friction"]) < 0):
        raise ValueError("sweep: pad must be ≥ 0, mass/stiffness scales > 0, friction ≥ 0")
    if np.any(np.abs(np.asarray(table["table_offset"])) > 0.05):
        raise ValueError("sweep: |table offset| > 50 mm is implausible (give metres inside, mm on the command line)")
    return table


def grid_table(ranges: dict[str, tuple[float, float, int]], seeds: int = 1) -> dict[str, np.ndarray]:
    """Full grid over ``ranges`` (name → (lo, hi, n), SI; names of ``rollout.SWEPT``;
    missing ones at :data:`NOMINAL`) × ``seeds`` noise seeds (0..seeds−1)."""
    unknown = set(ranges) - set(SWEPT)
    if unknown:
        raise ValueError(f"unknown swept parameters {sorted(unknown)}; known: {SWEPT}")
    if int(seeds) < 1:
        raise ValueError(f"seeds must be ≥ 1, got {seeds}")
    axes = [np.linspace(*ranges[k][:2], ranges[k][2]) if k in ranges else np.array([NOMINAL[k]]) for k in SWEPT]
    axes.append(np.arange(int(seeds)))
    mesh = np.meshgrid(*axes, indexing="ij")
    out = {k: m.ravel().astype(float) for k, m in zip(SWEPT, mesh[:-1])}
    out["seed"] = mesh[-1].ravel().astype(np.int64)
    return _check(out)


def random_table(ranges: dict[str, tuple[float, float]], n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` scenarios uniform in ``ranges`` (name → (lo, hi), SI), noise seeds 0..n−1."""
    if int(n) < 1:
        raise ValueError(f"random sweep size must be ≥ 1, got {n}")
    rng = np.random.default_rng(int(seed))
    out = {}
    for k in SWEPT:
        lo, hi = ranges.get(k, (NOMINAL[k], NOMINAL[k]))[:2]
        out[k] = rng.uniform(lo, hi, int(n)) if hi > lo else np.full(int(n), float(lo))
    out["seed"] = np.arange(int(n), dtype=np.int64)
    return _check(out)


def _scenarios(table: dict, idx: np.ndarray):


    keys = jax.vmap(lambda s: jax.random.key_data(jax.random.PRNGKey(s)))(jnp.asarray(table["seed"][idx]))
    return EpisodeScenario(*(jnp.asarray(np.asarray(table[k])[idx], jnp.float64) for k in SWEPT), keys)


def run_sweep(params, episode, table: dict[str, np.ndarray], batch: int = 256, progress: bool = True,
              noise: bool = True, tol_deg: float = 1.0) -> dict:
    """Run every row of ``table`` in batches of ``batch`` episodes (rounded up to a multiple
    of the device count; the last batch padded with repeats so one compiled function serves
    all).  The batched function (``rollout.summary_batch_fn``: per-episode summaries only
    leave the device) is compiled ahead of the runs (``lower().compile()``), then every
    batch is dispatched before the previous one's numbers are fetched, so the device does
    not wait on the host between batches.

    Returns the table plus per-episode ``final_tilt``, ``error`` (rad), ``seal_lost``,
    ``success``, ``peak_cup_force``, ``peak_table_normal`` (N), ``min_margin`` (N),
    ``stopped``, ``est_error`` (rad, the last estimate minus the truth it observed),
    ``cup_scale_estimate`` (–, the probe's ŝ; 1 without a probe) and the
    summary numbers ``success_fraction``, ``scenarios``, ``seconds`` (wall, all of it),
    ``compile_seconds`` (tracing + compiling, or loading it from the persistent cache),
    ``run_seconds`` (every batch, after compiling) and ``scenarios_per_s`` (scenarios /
    run_seconds: the steady state after compilation)."""


    table = _check({k: np.asarray(v) for k, v in table.items()})
    check_pad(episode, table["pad"])
    n = len(table["seed"])
    ndev = len(jax.devices())
    batch = max(1, min(int(batch), n))
    batch = -(-batch // ndev) * ndev
    goal = float(params.plan.goal)
    out: dict[str, list] = {}
    bar = None
    if progress:

        bar = tqdm(total=n, desc="sweep", unit="scen")
    t0 = time.perf_counter()
    fn = summary_batch_fn(episode, noise, goal, float(np.radians(tol_deg)))

    def batch_at(s):
        idx = np.minimum(np.arange(s, s + batch), n - 1)  # pad the last batch with repeats
        p, es, _ = place_batch(params, _scenarios(table, idx))
        return p, es, min(batch, n - s)

    p0, es0, _ = batch_at(0)
    compiled = fn.lower(p0, es0).compile()
    t1 = time.perf_counter()
    pending = []

    def collect():
        keep, summ = pending.pop(0)
        for k, v in jax.device_get(summ).items():
            out.setdefault(k, []).append(np.asarray(v)[:keep])
        if bar is not None:
            bar.update(keep)

    for s in range(0, n, batch):
        p, es, keep = (p0, es0, min(batch, n)) if s == 0 else batch_at(s)
        pending.append((keep, compiled(p, es)))  # asynchronous: returns before the batch has run
        if len(pending) > 1:
            collect()
    while pending:
        collect()
    if bar is not None:
        bar.close()
    t2 = time.perf_counter()
    res = {k: np.concatenate(v) for k, v in out.items()}
    res.update({k: np.asarray(v) for k, v in table.items()})
    res.update(success_fraction=float(np.mean(res["success"])), scenarios=int(n), seconds=float(t2 - t0),
               compile_seconds=float(t1 - t0), run_seconds=float(t2 - t1), scenarios_per_s=float(n / (t2 - t1)),
               goal=goal, batch=int(batch), devices=ndev, backend=jax.default_backend())
    return res


def save_sweep(res: dict, path: str | Path) -> Path:
    """Save a sweep's arrays and numbers to ``path`` (.npz, atomic rename)."""

    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{k: np.asarray(v) for k, v in res.items()})
    os.replace(tmp, path)
    return path


_LABEL = dict(table_offset=("table offset (mm)", 1e3), pad=("pad (mm)", 1e3), mass_scale=("mass scale", 1.0),
              stiffness_scale=("stiffness scale", 1.0), friction=("friction", 1.0))


def plot_sweep(res: dict, path: str | Path) -> Path:
    """PNG: heat maps of mean |final − goal| (deg) and seal-loss fraction over the two
    most-varied parameters, and box plots of the final-angle error per bin of each swept one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    err = np.degrees(np.asarray(res["error"]))
    lost = np.asarray(res["seal_lost"], float)
    swept = [k for k in SWEPT if np.ptp(np.asarray(res[k])) > 0]
    nb = max(1, len(swept))
    fig, axes = plt.subplots(2, max(2, nb), figsize=(4.2 * max(2, nb), 7.5), squeeze=False)

    def bins(k, nbin=6):
        v = np.asarray(res[k]) * _LABEL[k][1]
        u = np.unique(v)
        if len(u) <= nbin:
            return np.searchsorted(u, v), u
        edges = np.linspace(v.min(), v.max(), nbin + 1)
        b = np.clip(np.digitize(v, edges) - 1, 0, nbin - 1)
        return b, 0.5 * (edges[1:] + edges[:-1])

    if len(swept) >= 2:
        a, b = swept[0], swept[1]
        ia, ca = bins(a)
        ib, cb = bins(b)
        for j, (val, title, cmap) in enumerate([(np.abs(err), "mean |final − goal| (deg)", "viridis"),
                                                (lost, "seal-loss fraction", "magma")]):
            H = np.full((len(cb), len(ca)), np.nan)
            for x in range(len(ca)):
                for y in range(len(cb)):
                    sel = (ia == x) & (ib == y)
                    if sel.any():
                        H[y, x] = val[sel].mean()
            ax = axes[0, j]
            im = ax.imshow(H, origin="lower", aspect="auto", cmap=cmap,
                           extent=[ca[0], ca[-1], cb[0], cb[-1]] if len(ca) > 1 and len(cb) > 1 else None)
            ax.set_xlabel(_LABEL[a][0]), ax.set_ylabel(_LABEL[b][0]), ax.set_title(title)
            fig.colorbar(im, ax=ax)
    for j in range(2 if len(swept) >= 2 else 0, axes.shape[1]):
        axes[0, j].axis("off")
    for j, k in enumerate(swept):
        ib, c = bins(k)
        ax = axes[1, j]
        ax.boxplot([err[ib == i] for i in range(len(c))], positions=np.arange(len(c)), widths=0.6)
        ax.set_xticks(np.arange(len(c)), [f"{x:.3g}" for x in c])
        ax.axhline(1.0, color="r", lw=0.8, ls="--"), ax.axhline(-1.0, color="r", lw=0.8, ls="--")
        ax.set_xlabel(_LABEL[k][0]), ax.set_ylabel("final − goal (deg)"), ax.grid(alpha=0.3)
    for j in range(len(swept), axes.shape[1]):
        axes[1, j].axis("off")
    fig.suptitle(f"{res['scenarios']} scenarios, goal {np.degrees(res['goal']):.0f}°: success "
                 f"{100 * res['success_fraction']:.1f}% (|error| ≤ 1°, sealed), seal lost "
                 f"{100 * lost.mean():.1f}%")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path

"""Where the closed loop is not smooth: the final tilt on a fine line of one scenario parameter,
and which discrete switch lies between neighbouring points (docs/sweeps.md, "Sensitivities").

    python scripts/sensitivity_kink.py [--param pad] [--step 5e-6] [--n 9] [--json]

Runs ``cupjax sensitivity``'s closed loop (the main job's controller for that verb: wooden cube,
20° goal, 3 settle steps, the interior point, the MJX plant, noise off) at ``--n`` points spaced
``--step`` (SI: m for table offset and pad, a ratio for the scales) around its default point
(table 0 mm, pad 4 mm, mass ×1, stiffness ×1, friction ×1), in one vmapped batch.  For each
pair of neighbouring points it prints the change of the final tilt (mdeg) and the control
steps at which any of the step's discrete choices differ between the two runs: the local cup
model's k neighbours (``LocalLinearCup.local_fit_info(W).index`` at the wrench the controller
read), its extrapolation clip and unsolved flags, and the controller's mode and good flags.
A pair with no such difference is inside one smooth piece of the closed loop.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

PARAMS = ("table_offset", "pad", "mass_scale", "stiffness_scale", "friction")
X0 = (0.0, 4e-3, 1.0, 1.0, 1.0)


def switch_steps(a: np.ndarray, b: np.ndarray) -> list[int]:
    """Steps t (leading axis) at which two runs' per-step records ``a``, ``b`` (T, …) differ:
    for neighbour indices compared as sets (sorted along the last axis), else elementwise."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"records of different shapes: {a.shape} vs {b.shape}")
    if a.ndim > 1:
        a, b = np.sort(a.reshape(a.shape[0], -1), -1), np.sort(b.reshape(b.shape[0], -1), -1)
        return [int(t) for t in np.nonzero(np.any(a != b, axis=-1))[0]]
    return [int(t) for t in np.nonzero(a != b)[0]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--param", choices=PARAMS, default="pad", help="the scenario parameter varied (default pad)")
    ap.add_argument("--step", type=float, default=5e-6,
                    help="spacing of the points (m for table_offset and pad, ratio otherwise; default 5e-6 m, "
                         "the sensitivity check's own step for the pad)")
    ap.add_argument("--n", type=int, default=9, help="number of points (count, ≥ 2)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    if a.n < 2 or not a.step > 0:
        ap.error(f"--n must be ≥ 2 (got {a.n}) and --step > 0 (got {a.step})")
    import jax
    import jax.numpy as jnp

    import cupjax

    cupjax.configure()
    from cupjax.core import system as S
    from cupjax.experiments.config import TiltConfig, make_controller
    from cupjax.experiments.rollout import (
        default_cup_model,
        episode_jit,
        episode_scenario,
        main_job_scenario,
        make_episode,
        rollout,
    )

    base = main_job_scenario("wood")
    cup = default_cup_model()
    params = make_controller(TiltConfig(goal_deg=20.0, backend="interior", cup_coords=cup.coords), base, cup=cup)
    ep = make_episode(base, params=params, settle_steps=3)
    i = PARAMS.index(a.param)
    off = a.step * (np.arange(a.n) - a.n // 2)
    xs = np.tile(np.asarray(X0), (a.n, 1))
    xs[:, i] += off

    def traj(x):
        return rollout(params, ep, episode_scenario(*(x[j] for j in range(5)), seed=0), noise=False)

    tr = jax.device_get(episode_jit(ep, jax.vmap(traj))(jnp.asarray(xs)))
    W = jax.vmap(jax.vmap(lambda w: S.flange_to_cup_wrench(params.task, w)))(jnp.asarray(tr.wrench))
    info = jax.device_get(jax.vmap(jax.vmap(cup.local_fit_info))(W))
    final = np.degrees(np.asarray(tr.tilt)[:, -1])
    pairs = []
    for k in range(a.n - 1):
        pairs.append(dict(
            d_final_mdeg=float(1e3 * (final[k + 1] - final[k])),
            neighbours=switch_steps(info.index[k], info.index[k + 1]),
            clip=switch_steps(info.clipped[k], info.clipped[k + 1]) + switch_steps(info.unsolved[k], info.unsolved[k + 1]),
            mode=switch_steps(tr.mode[k], tr.mode[k + 1]) + switch_steps(tr.good[k], tr.good[k + 1])))
    out = dict(param=a.param, step=a.step, offsets=off.tolist(), final_tilt_deg=final.tolist(), pairs=pairs)
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{a.param} at {X0[i]:g} + {a.step:g} × (−{a.n // 2} … {a.n - 1 - a.n // 2}); final tilt (deg): "
          + " ".join(f"{f:.6f}" for f in final))
    for k, p in enumerate(pairs):
        print(f"pair {k}: Δ final {p['d_final_mdeg']:+.3f} mdeg; neighbour sets differ at steps {p['neighbours']}; "
              f"clip/unsolved at {p['clip']}; mode/good at {p['mode']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

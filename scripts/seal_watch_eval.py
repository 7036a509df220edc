"""Latency and false alarms of the wrench-only seal-loss detector (``cupjax.hw.seal_watch``).

1. The simulated plant (``cupjax.sim.MujocoPlant``, sensor low-passed at 10 Hz as in
   ``cupjax tilt``): closed-loop tilts of the wooden cube and the metal block with no
   vacuum sensor in the loop, the seal forced to break at a given control step (the
   plant's own vacuum is switched off: ``plant._sealed = 0``), plus runs without a break
   and runs whose plant errors break the seal by physics.  The 1 kHz wrist stream is
   recorded and the detector is run on it at 1 kHz and at 250 Hz (every 4th sample, what
   the host loop reads); latency = detection − the plant's ``seal_break_time``.
2. The paper's recordings (``../shared/data/paper-hardware``): every closed-loop and
   open-loop run (none lost its seal: any alarm is false) and the raw calibration bags
   (sparse: one sample per settled pose, so the detector compares consecutive samples,
   the conservative reading of its window).  The runs record torques in N·mm (converted to
   N·m here); the calibration bags in N·m (their moment arm |τ|/|f| is centimetres in N·m,
   ``cupjax.experiments.replay.check_wrench_nmm``).

    python scripts/seal_watch_eval.py [--json out.json] [--quick]
"""

from __future__ import annotations

import argparse
import glob
import json
import time
from pathlib import Path

import numpy as np

from cupjax.hw.seal_watch import SealWatchConfig, detect_seal_loss

HW = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "paper-hardware"


def sim_run(block: str, goal_deg: float, break_at: int | None, cycles: int | None = None, **errors):
    from cupjax.experiments.config import ControllerPolicy, TiltConfig, make_controller, make_scenario
    from cupjax.hw.loop import LoopConfig, SimClock, run_loop
    from cupjax.hw.safety import SafetyLimits
    from cupjax.sim import MujocoPlant

    cfg = TiltConfig(block=block, goal_deg=goal_deg, **errors)
    sc = make_scenario(cfg)
    params = make_controller(cfg, sc)
    plant = MujocoPlant(sc)
    stream: list = []
    emit = plant._emit_ft

    def record():
        emit()
        stream.append((plant.time, *plant._ft_sample.wrench))

    plant._emit_ft = record
    r0, w0 = plant.robot.read(), plant.ft.read()
    pol = ControllerPolicy(params, r0, w0, None)
    n = cycles or int(params.plan.n_steps) + 10
    lim = SafetyLimits(workspace_lo=tuple(np.asarray(r0.pose_p) - 0.3), workspace_hi=tuple(np.asarray(r0.pose_p) + 0.3),
                       max_speed_m_s=0.05 / sc.control_dt, max_rot_speed_rad_s=np.radians(10.0) / sc.control_dt,
                       wrench_seal_check="off")

    def on_cycle(k):
        if break_at is not None and k == break_at:
            plant._sealed = 0.0
            plant.seal_break_time = plant.time

    run_loop(plant.robot, plant.ft, pol, vacuum=None, clock=SimClock(), plant=plant, on_cycle=on_cycle,
             config=LoopConfig(rate_hz=1 / sc.control_dt, cycles=n, limits=lim, warmup_cycles=1))
    s = np.asarray(stream)
    return s[:, 0], s[:, 1:7], plant.seal_break_time, float(np.degrees(plant.truth().tilt))


def evaluate_sim(quick: bool, cfg: SealWatchConfig) -> list[dict]:
    cases = [("wood", None, {}), ("wood", 5, {}), ("wood", 25, {}), ("wood", 45, {}),
             ("metal", None, {}), ("metal", 20, {}), ("metal", 45, {}),
             ("wood", None, {"mass_scale": 4.0}), ("metal", None, {"mass_scale": 1.6})]
    if quick:
        cases = cases[:2]
    rows = []
    for block, k, err in cases:
        t0 = time.perf_counter()
        n = None if k is None else k + 10
        t, W, tb, tilt = sim_run(block, 60.0, k, cycles=n, **err)
        row = {"block": block, "forced_break_step": k, "errors": err, "true_break_s": tb, "final_tilt_deg": tilt,
               "sim_s": float(t[-1])}
        for rate, stride in (("1kHz", 1), ("250Hz", 4)):
            td = detect_seal_loss(t[::stride], W[::stride], cfg)
            row[f"detect_{rate}_s"] = td
            row[f"latency_{rate}_ms"] = None if (td is None or tb is None) else (td - tb) * 1e3
            row[f"false_alarm_{rate}"] = td is not None and (tb is None or td < tb)
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def evaluate_bags(cfg: SealWatchConfig) -> list[dict]:
    from cupjax.io.bags import read_bag

    rows = []
    for f in sorted(glob.glob(str(HW / "runs" / "*.bag"))) + sorted(glob.glob(str(HW / "calibration" / "*.bag"))):
        b = read_bag(f)
        w = b.get("wrench") or b.get("/netft/data")
        W = w.wrench.copy()
        if "runs" in f:  # N·mm → N·m
            W[:, 3:] /= 1e3
        td = detect_seal_loss(w.t_bag, W, cfg)
        n_alarms = _alarm_count(w.t_bag, W, cfg)
        d = np.diff(W[:, 2])
        rows.append({"bag": str(Path(f).relative_to(HW)), "samples": int(len(w.t)),
                     "median_dt_s": float(np.median(np.diff(w.t_bag))), "largest_drop_n": float(-d.min()),
                     "largest_bend_change_nm": float(np.max(np.linalg.norm(np.diff(W[:, 3:5], axis=0), axis=1))),
                     "first_alarm_s": None if td is None else float(td - w.t_bag[0]), "alarms": n_alarms})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def _alarm_count(t, W, cfg) -> int:
    """Alarms over a whole recording, the detector restarted after each one (a latched alarm
    would hide the later ones)."""
    from cupjax.hw.seal_watch import SealWatch

    n, w = 0, SealWatch(cfg)
    for ti, wi in zip(t, W, strict=True):
        if w.update(ti, wi):
            n += 1
            w = SealWatch(cfg)
            w.update(ti, wi)
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--quick", action="store_true", help="two simulated runs only")
    ap.add_argument("--no-sim", action="store_true")
    a = ap.parse_args()
    cfg = SealWatchConfig()
    out = {"config": cfg.__dict__}
    if HW.is_dir():
        out["bags"] = evaluate_bags(cfg)
    if not a.no_sim:
        out["sim"] = evaluate_sim(a.quick, cfg)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

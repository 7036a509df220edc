"""`cupjax run --policy tilt`: the jitted tilt controller as the host loop's policy.

Short runs (a 2° goal at 5°/s, 250 Hz: a 0.02°/step plan of ~105 steps) on the MuJoCo
plant under the simulated clock and through the plant-driven loopback fakes in lock-step,
so the assertions are on logic and physics, never on wall time.  All runs share one plan
shape, so the step is traced once per process and its XLA binary comes from the cache.
"""

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("cupjax.sim.plant")

from cupjax.hw.frames import TaskFrameRobot, parse_origin_mm  # noqa: E402
from cupjax.hw.log import load_log  # noqa: E402
from cupjax.hw.safety import SafetyLimits, State  # noqa: E402

GOAL, RATE_DEG_S, RATE_HZ = 2.0, 5.0, 250.0
START_P = np.array([0.02304, 0.0, 0.1848])  # the wooden cube's start flange pose (m, task frame)


def _run_cli(capsys, **kw):
    from cupjax.cli.run import main

    rc = main(policy="tilt", goal_deg=GOAL, tilt_rate_deg_s=RATE_DEG_S, rate_hz=RATE_HZ, json=True, **kw)
    out = json.loads(capsys.readouterr().out)
    return rc, out


def _tilt_from_quats(q):
    """Rotation angle (deg) of each flange orientation from the first one (independent of the controller)."""
    q = np.asarray(q, float)
    d = np.abs(q @ q[0]) / (np.linalg.norm(q, axis=1) * np.linalg.norm(q[0]))
    return np.degrees(2 * np.arccos(np.clip(d, 0, 1)))


def test_cli_tilt_on_the_mujoco_plant_progresses_and_logs_for_replay(tmp_path, capsys):
    from cupjax.experiments.replay import load_log_run

    rc, out = _run_cli(capsys, robot="sim", sensor="sim", cycles=250, log=tmp_path / "tilt.npz")
    assert rc == 0 and out["final_state"] == "RUNNING" and out["fault_counts"] == {}
    t = out["tilt"]
    assert t["plan_steps"] < 250 and t["controller_modes"] == {"RUN": 250}
    assert t["rate_deg_per_step"] == pytest.approx(RATE_DEG_S / RATE_HZ)
    # the estimate reaches the goal; the plant (ground truth) follows most of the way
    assert abs(t["estimated_final_deg"] - GOAL) < 0.2
    assert 0.4 * GOAL < t["true_final_deg"] < GOAL + 0.5
    # the run log: replay's loader reads it (task frame, SI), one row per cycle
    run = load_log_run(out["log"])
    assert run.steps == 250 and run.wrench_point == "flange"
    np.testing.assert_allclose(run.hand_p[0], START_P, atol=1e-6)
    z = load_log(out["log"])
    assert z["meta"]["tilt"]["goal_deg"] == GOAL and z["meta"]["config"]["frame"] == "task"
    # the hand turned with the block (flange orientation, read off the log): about the tilt
    hand = _tilt_from_quats(z["robot_q"])
    assert hand[-1] > 0.5 * t["true_final_deg"]
    # slew limit: every sent step within one cycle's speed limits, all finite
    lim = SafetyLimits()
    p = z["cmd_p"][z["cmd_sent"]]
    assert np.all(np.isfinite(p))
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) <= lim.max_speed_m_s / RATE_HZ * (1 + 1e-9)
    # the controller's raw first step asks for more than one cycle allows (why the loop limits it)
    assert np.linalg.norm(z["policy_p"][0] - z["robot_p"][0]) > lim.max_speed_m_s / RATE_HZ


def test_cli_tilt_through_the_plant_driven_fakes_in_lockstep(tmp_path, capsys):
    """EGM protobuf + RDT records on 127.0.0.1, the MuJoCo plant behind the fakes, a task
    origin offset in the fake robot's base frame: the loop and its log stay in the task frame."""
    rc, out = _run_cli(capsys, robot="fake-egm", sensor="fake-netft", fake_clock="sim", cycles=150,
                       task_origin_mm="300,200,100", log=tmp_path / "fk.npz")
    assert rc == 0 and out["final_state"] == "RUNNING"
    assert out["config"]["task_origin_m"] == pytest.approx([0.3, 0.2, 0.1])
    c = out["counters_run"]
    assert c["robot"]["received"] >= 140 and c["sensor"]["received"] >= 4 * 140
    assert c["robot"]["lost"] == 0 and c["sensor"]["lost"] == 0
    z = load_log(out["log"])
    np.testing.assert_allclose(z["robot_p"][0], START_P, atol=1e-6)  # base-frame 0.3 m offsets removed
    assert out["tilt"]["estimated_final_deg"] > 0.5 * GOAL and out["tilt"]["true_final_deg"] > 0.2 * GOAL


def test_cli_tilt_rejects_bad_input(capsys):
    from cupjax.cli.run import main

    assert main(policy="tilt", robot="egm", sensor="netft", cycles=10) == 2
    assert "task origin" in capsys.readouterr().err
    assert main(policy="tilt", robot="sim", sensor="sim", task_origin_mm="1,2,3", cycles=10) == 2
    assert "plant's world is the task frame" in capsys.readouterr().err
    assert main(policy="tilt", robot="fake-egm", sensor="none", cycles=10) == 2
    assert "--policy tilt runs on" in capsys.readouterr().err
    assert main(policy="tilt", robot="sim", sensor="sim", tilt_rate_deg_s=-1.0, cycles=10) == 2
    assert "deg/s" in capsys.readouterr().err
    assert main(policy="circle", robot="fake-egm", sensor="fake-netft", fake_drop=1.5, cycles=10) == 2
    assert "probability" in capsys.readouterr().err
    for bad in ("1,2", "a,b,c", "1,2,nan", "1e5,0,0"):
        with pytest.raises(ValueError, match="task-origin-mm"):
            parse_origin_mm(bad)
    np.testing.assert_allclose(parse_origin_mm("49.22, 400.22, 262.2"), [0.04922, 0.40022, 0.2622])


def test_task_file_origin_and_frame_mapping(hardware_dir):
    from cupjax.core.task import load_task_file

    tf = load_task_file(hardware_dir / "tasks" / "task_normal.json")
    np.testing.assert_allclose(tf.origin, [0.04922, 0.40022, 0.2622])

    class Base:  # a robot at the paper's recorded start, base frame
        counters = None

        def __init__(self):
            self.sent = None

        def read(self):
            from cupjax.types import RobotState

            return RobotState(tf.start_p, tf.start_q, 0.0, 1)

        def command(self, p, q):
            self.sent = (np.asarray(p), np.asarray(q))
            return True

        def stop(self):
            pass

    base = Base()
    r = TaskFrameRobot(base, tf.origin)
    s = r.read()
    # the paper's start in the task frame: above the cup contact, 209.8 mm above the table
    np.testing.assert_allclose(s.pose_p, [float(tf.task.oc_p[0]), 0.0, 0.2098], atol=1e-9)
    assert r.command(s.pose_p, s.pose_q) and np.allclose(base.sent[0], tf.start_p)


class Poisoned:
    """The real tilt policy; on ``nan_pose`` calls it is fed a NaN robot pose (a driver bug
    upstream), on ``nan_out`` calls its command is replaced by NaN with ok=True (a solver
    returning NaN as solved)."""

    def __init__(self, inner, nan_pose, nan_out):
        self.inner, self.nan_pose, self.nan_out, self.n = inner, set(nan_pose), set(nan_out), -1

    def __call__(self, robot, wrench, vacuum, now):
        self.n += 1
        if self.n in self.nan_pose:
            robot = dataclasses.replace(robot, pose_p=np.full(3, np.nan))
        out = self.inner(robot, wrench, vacuum, now)
        if self.n in self.nan_out:
            out = dataclasses.replace(out, pose_p=np.full(3, np.nan), ok=True)
        return out


def test_a_nan_from_the_tilt_policy_never_reaches_the_robot():
    from cupjax.core.controller import HOLD
    from cupjax.experiments.config import make_scenario
    from cupjax.experiments.live import make_tilt_policy, tilt_config
    from cupjax.hw.loop import LoopConfig, SimClock, run_loop
    from cupjax.hw.testing import LoopbackRig
    from cupjax.sim.plant import MujocoPlant

    cfg = tilt_config(rate_hz=RATE_HZ, goal_deg=GOAL, tilt_rate_deg_s=RATE_DEG_S)
    origin = np.array([0.3, 0.2, 0.1])
    rig = LoopbackRig(rate_hz=RATE_HZ, robot_rate_hz=250.0, sensor_rate_hz=1000.0,
                      plant=MujocoPlant(make_scenario(cfg)), base_origin=origin)
    try:
        robot = TaskFrameRobot(rig.robot, origin)
        tilt = make_tilt_policy(cfg, robot, rig.sensor, rig.vacuum, plant=rig, period=1 / RATE_HZ)
        res = run_loop(robot, rig.sensor, Poisoned(tilt, range(40, 43), range(70, 73)), vacuum=rig.vacuum,
                       config=LoopConfig(rate_hz=RATE_HZ, cycles=120, slew_limit=True), clock=SimClock(), plant=rig)
        a = res.log.arrays()
        # a NaN observation: the controller itself holds its last safe command (finite), mode HOLD
        assert [int(tilt.infos[i]["mode"]) for i in range(40, 43)] == [HOLD] * 3
        assert np.all(np.isfinite(a["policy_p"][40:43]))
        # a NaN command marked ok: refused by the loop (slew limiting never sees it), HOLD, recovered
        assert res.first_fault["invalid_command"] == 70 and res.fault_counts["invalid_command"] == 3
        np.testing.assert_allclose(a["cmd_p"][70:73], np.repeat(a["cmd_p"][69][None], 3, 0))
        assert list(a["state"][70:73]) == [State.HOLD] * 3 and res.final_state == State.RUNNING
        # every command that went out is finite and within one cycle's step limit
        sent = a["cmd_p"][a["cmd_sent"]]
        assert a["cmd_sent"].all() and np.all(np.isfinite(sent)) and np.all(np.isfinite(a["cmd_q"]))
        assert np.max(np.linalg.norm(np.diff(sent, axis=0), axis=1)) <= SafetyLimits().max_speed_m_s / RATE_HZ + 1e-12
        for _ in range(10):
            rig.advance(1 / RATE_HZ)
        assert np.all(np.isfinite(rig.fake_robot.pose[0]))
    finally:
        rig.close()

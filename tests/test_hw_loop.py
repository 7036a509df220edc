"""The real-time loop and its safety state machine, closed through the loopback fakes.

Every DESIGN §6 fault the loop owns is injected here through the real wire formats
(EGM protobuf, RDT records) with the lock-step rig and the simulated clock, so the
assertions are on logic (cycle indices, states, what was sent), never on wall time.
"""

import dataclasses

import numpy as np
import pytest

from cupjax.hw.log import load_log
from cupjax.hw.loop import (
    LoopConfig,
    PolicyOutput,
    RealClock,
    SimClock,
    circle_policy,
    make_hold_policy,
    run_loop,
)
from cupjax.hw.safety import FAULTS, SafetyLimits, State, validate_command
from cupjax.hw.testing import LinkFaults, LoopbackRig

Q_DOWN = np.array([0.0, 1.0, 0.0, 0.0])


@pytest.fixture
def rigs():
    made = []

    def make(**kw):
        rig = LoopbackRig(**kw)
        made.append(rig)
        return rig

    yield make
    for r in made:
        r.close()


def drive(rig, policy=None, *, cycles=150, rate=250.0, limits=None, inject=None, robot=None, sensor=None,
          clock=None, **kw):
    """Run the loop on the lock-step rig; ``inject`` maps cycle -> callable(rig)."""
    clock = clock or SimClock()
    p0, q0 = rig.fake_robot.pose
    pol = policy(p0, q0, clock) if policy is not None else circle_policy(p0, q0, 0.002, 0.4)

    def on_cycle(k):
        if inject and k in inject:
            inject[k](rig)

    cfg = LoopConfig(rate_hz=rate, cycles=cycles, limits=limits or SafetyLimits(), **kw)
    return run_loop(robot or rig.robot, sensor or rig.sensor, pol, vacuum=rig.vacuum, config=cfg, clock=clock,
                    plant=rig, on_cycle=on_cycle)


def assert_robot_still(rig, res, T=0.004):
    """After STOP the robot holds still and the driver refuses further motion."""
    assert res.final_state == State.STOP
    for _ in range(5):  # let the last reference settle
        rig.advance(T)
    p1 = rig.fake_robot.pose[0]
    assert not rig.robot.command(p1 + np.array([0.001, 0, 0]), Q_DOWN)
    for _ in range(20):
        rig.advance(T)
    np.testing.assert_allclose(rig.fake_robot.pose[0], p1, atol=1e-12)


def sent_commands(res):
    a = res.log.arrays()
    return a["cmd_p"][a["cmd_sent"]], a["cmd_q"][a["cmd_sent"]]


@pytest.mark.parametrize("rate, robot_rate", [(250.0, 250.0), (500.0, 250.0), (500.0, 500.0)])
def test_nominal_run_tracks_the_policy_and_logs(rigs, tmp_path, rate, robot_rate):
    rig = rigs(rate_hz=rate, robot_rate_hz=robot_rate)
    res = drive(rig, cycles=300, rate=rate)
    assert res.final_state == State.RUNNING and res.fault_counts == {}
    assert res.cycles_run == 300 and res.timing["deadline_misses"] == 0
    a = res.log.arrays()
    np.testing.assert_allclose(a["cmd_p"], a["policy_p"], atol=1e-12)  # clean run: the policy's command is sent
    # the fake robot follows the references (one EGM cycle behind at most)
    assert np.linalg.norm(rig.fake_robot.pose[0] - a["cmd_p"][-1]) < 2e-3 * 2 * np.pi / 0.4 / robot_rate + 1e-9
    assert res.counters["robot"]["lost"] == 0 and res.counters["sensor"]["lost"] == 0
    path = res.save(tmp_path / "run", rate, SafetyLimits())
    z = load_log(path)
    assert z["cycle"].shape == (300,) and z["robot_p"].shape == (300, 3) and z["wrench"].shape == (300, 6)
    assert list(z["fault_names"]) == list(FAULTS)
    assert z["meta"]["final_state"] == "RUNNING"
    np.testing.assert_allclose(z["cmd_p"], a["cmd_p"])


def test_run_log_rejects_foreign_files(tmp_path):
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="schema"):
        load_log(tmp_path / "x.npz")


@pytest.mark.parametrize("n, final, faults", [(1, State.RUNNING, 0), (5, State.RUNNING, 3), (50, State.STOP, None)])
def test_sensor_dropout(rigs, n, final, faults):
    rig = rigs()
    k0 = 40

    def drop(r):
        r.fake_sensor.out.one_shot["drop"] = n

    res = drive(rig, cycles=150, inject={k0: drop})
    assert res.final_state == final
    if final == State.RUNNING:  # the gap is counted when the next record arrives
        assert res.counters["sensor"]["lost"] == n
    if n == 1:
        assert "wrench_dropout" not in res.fault_counts
        return
    # records emitted after cycle k0 are missing from cycle k0+1 on; more than 2 missing = fault
    assert res.first_fault["wrench_dropout"] == k0 + 3
    if faults is not None:
        assert res.fault_counts["wrench_dropout"] == faults
        a = res.log.arrays()
        held = a["state"] == State.HOLD
        assert held.sum() == faults
        # while holding, the last safe command is repeated
        i = np.flatnonzero(held)
        np.testing.assert_allclose(a["cmd_p"][i], np.repeat(a["cmd_p"][i[0] - 1][None], len(i), 0))
    else:
        assert res.stop_reason == "hold_timeout"
        assert res.last_cycle == k0 + 3 + SafetyLimits().hold_max_cycles
        assert_robot_still(rig, res)


class NaNSensor:
    """Wraps a sensor; returns NaN wrenches during the given cycles' reads."""

    def __init__(self, inner, bad):
        self.inner, self.bad, self.k = inner, set(bad), -1

    def read(self):
        self.k += 1
        s = self.inner.read()
        if s is not None and self.k in self.bad:
            return dataclasses.replace(s, wrench=np.full(6, np.nan))
        return s

    def tare(self):
        pass


def test_nan_wrench_holds_then_recovers_and_nan_never_reaches_the_robot(rigs):
    rig = rigs()
    res = drive(rig, cycles=120, sensor=NaNSensor(rig.sensor, {50, 51, 52}))
    assert res.fault_counts["wrench_nonfinite"] == 3 and res.first_fault["wrench_nonfinite"] == 50
    assert res.final_state == State.RUNNING
    p, q = sent_commands(res)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(q))


def test_nan_wrench_forever_stops(rigs):
    rig = rigs()
    res = drive(rig, cycles=150, sensor=NaNSensor(rig.sensor, range(30, 1000)))
    assert res.stop_reason == "hold_timeout"
    assert_robot_still(rig, res)


def test_saturated_wrench_stops_at_once(rigs):
    rig = rigs(netft_kwargs={"rated_force_n": 40.0, "rated_torque_nm": 2.0})
    res = drive(rig, cycles=150, inject={40: lambda r: setattr(r.fake_sensor, "saturate", True)})
    assert res.stop_reason == "wrench_saturated" and res.last_cycle == 41
    assert_robot_still(rig, res)


def descend(speed):
    """Policy: move straight down at ``speed`` (m/s)."""
    def make(p0, q0, clock):
        def policy(robot, wrench, vacuum, now):
            return PolicyOutput(p0 - np.array([0, 0, speed * now]), q0, True, "descend")
        return policy
    return make


def test_force_above_the_limit_stops_the_descent(rigs):
    z_table, k = 0.297, 2000.0  # a table 3 mm below the start, 2000 N/m contact stiffness

    def wrench_fn(p, q, t):  # force on the flange in flange axes (flange z points down)
        pen = max(0.0, z_table - p[2])
        return np.array([0, 0, -k * pen, 0, 0, 0])

    rig = rigs(wrench_fn=wrench_fn)
    lim = SafetyLimits(max_force_n=5.0)
    res = drive(rig, descend(0.05), cycles=500, limits=lim)
    assert res.stop_reason == "overforce"
    a = res.log.arrays()
    f = np.abs(a["wrench"][:, 2])
    assert f[-1] > 5.0 and np.all(f[:-1] <= 5.0)
    # the contact force stays bounded: at most one cycle of motion past the limit, plus the tracking lag
    assert rig.fake_sensor.current_wrench()[2] > -5.0 - k * 0.05 * 0.004 * 3
    assert_robot_still(rig, res)


def test_random_link_faults_are_counted_and_survived(rigs):
    faults = LinkFaults(drop=0.03, duplicate=0.03, reorder=0.03, corrupt=0.03)
    rig = rigs(robot_faults=faults, sensor_faults=dataclasses.replace(faults), seed=3)
    res = drive(rig, cycles=600)
    assert res.final_state in (State.RUNNING, State.HOLD)
    for link in ("robot", "sensor"):
        c = res.counters[link]
        assert c["lost"] > 0 and c["duplicate"] > 0 and c["out_of_order"] > 0 and c["corrupt"] > 0
    assert rig.fake_robot.out.injected["corrupt"] == res.counters["robot"]["corrupt"]
    assert rig.fake_sensor.out.injected["duplicate"] == res.counters["sensor"]["duplicate"]


@pytest.mark.parametrize("frozen, final", [(5, State.RUNNING), (None, State.STOP)])
def test_stale_robot_feedback(rigs, frozen, final):
    rig = rigs()
    k0 = 30
    inject = {k0: lambda r: setattr(r.fake_robot, "freeze_seq", True)}
    if frozen:
        inject[k0 + frozen] = lambda r: setattr(r.fake_robot, "freeze_seq", False)
    res = drive(rig, cycles=150, inject=inject)
    assert res.first_fault["robot_stale"] == k0 + SafetyLimits().robot_gap_cycles + 1
    assert res.final_state == final
    if final == State.STOP:
        assert res.stop_reason == "hold_timeout"
        assert_robot_still(rig, res)


def test_robot_ignoring_references_trips_the_tracking_check(rigs):
    rig = rigs()
    lim = SafetyLimits(max_tracking_error_m=0.003)

    def slide(p0, q0, clock):
        return lambda robot, w, v, now: PolicyOutput(p0 + np.array([0.05 * now, 0, 0]), q0, True)

    res = drive(rig, slide, cycles=300, limits=lim, inject={20: lambda r: setattr(r.fake_robot, "ignore_references", True)})
    assert res.stop_reason == "tracking_error"
    # 3 mm at 0.2 mm per cycle: about 15 cycles after the robot stopped following
    assert 20 + 10 <= res.first_fault["tracking_error"] <= 20 + 20


class RefusingRobot:
    def __init__(self, inner, from_call):
        self.inner, self.from_call, self.n = inner, from_call, 0
        self.counters = inner.counters

    def read(self):
        return self.inner.read()

    def command(self, p, q):
        self.n += 1
        if self.n > self.from_call:
            return False
        return self.inner.command(p, q)

    def stop(self):
        self.inner.stop()


def test_robot_refusing_commands_holds_then_stops(rigs):
    rig = rigs()
    res = drive(rig, cycles=150, robot=RefusingRobot(rig.robot, 20))
    assert res.first_fault["robot_refused"] == 20
    assert res.stop_reason == "robot_refused_persistent"
    assert res.last_cycle == 20 + SafetyLimits().refuse_max_cycles


@pytest.mark.parametrize("switch", ["rapid_running", "motors_on"])
def test_robot_leaving_the_running_state_stops(rigs, switch):
    rig = rigs()
    res = drive(rig, cycles=150, inject={25: lambda r: setattr(r.fake_robot, switch, False)})
    assert res.stop_reason == "robot_not_running" and res.last_cycle == 26


def wrapped(hook):
    """Circle policy whose output passes through ``hook(call_index, out, clock)``."""
    def make(p0, q0, clock):
        inner = circle_policy(p0, q0, 0.002, 0.4)
        n = [-1]

        def policy(robot, w, v, now):
            n[0] += 1
            return hook(n[0], inner(robot, w, v, now), clock)
        return policy
    return make


def flaky(bad_cycles, bad_output):
    """Returns ``bad_output(out)`` during ``bad_cycles`` (counted by calls)."""
    return wrapped(lambda n, out, clock: bad_output(out) if n in bad_cycles else out)


def test_unconverged_qp_holds_the_last_safe_command_then_recovers(rigs):
    rig = rigs()
    wild = lambda out: PolicyOutput(out.pose_p + 0.5, out.pose_q, ok=False, mode="infeasible")  # noqa: E731
    res = drive(rig, flaky(set(range(40, 45)), wild), cycles=120)
    assert res.final_state == State.RUNNING and res.fault_counts["policy_not_ok"] == 5
    a = res.log.arrays()
    np.testing.assert_allclose(a["cmd_p"][40:45], np.repeat(a["cmd_p"][39][None], 5, 0))
    assert np.all(np.linalg.norm(a["cmd_p"] - a["policy_p"], axis=1)[40:45] > 0.4)  # never the unconstrained one


def test_unconverged_qp_forever_stops_after_the_hold_bound(rigs):
    rig = rigs()
    bad = lambda out: dataclasses.replace(out, ok=False)  # noqa: E731
    res = drive(rig, flaky(set(range(40, 10_000)), bad), cycles=200)
    assert res.stop_reason == "hold_timeout" and res.last_cycle == 40 + SafetyLimits().hold_max_cycles
    assert_robot_still(rig, res)


@pytest.mark.parametrize("name, corrupt", [
    ("nan", lambda o: dataclasses.replace(o, pose_p=np.array([np.nan, 0, 0]))),
    ("inf_q", lambda o: dataclasses.replace(o, pose_q=np.array([np.inf, 0, 0, 0]))),
    ("non_unit_q", lambda o: dataclasses.replace(o, pose_q=o.pose_q * 1.1)),
    ("outside_box", lambda o: dataclasses.replace(o, pose_p=np.array([5.0, 0, 0.3]))),
    ("big_step", lambda o: dataclasses.replace(o, pose_p=o.pose_p + np.array([0, 0, 0.005]))),
    ("big_rotation", lambda o: dataclasses.replace(o, pose_q=np.array([np.sin(0.05), np.cos(0.05), 0, 0]))),
])
def test_solved_but_invalid_commands_are_never_sent(rigs, name, corrupt):
    rig = rigs()
    res = drive(rig, flaky({50, 51}, corrupt), cycles=100)
    assert res.fault_counts["invalid_command"] == 2 and res.final_state == State.RUNNING
    p, q = sent_commands(res)
    lim = SafetyLimits()
    for i in range(1, len(p)):
        assert validate_command(p[i], q[i], p[i - 1], q[i - 1], lim, 0.004) is None


def test_seal_loss_backs_off_along_the_tool_axis_then_stops(rigs):
    rig = rigs()
    res = drive(rig, cycles=400, inject={30: lambda r: setattr(r.vacuum, "sealed", False)})
    lim = SafetyLimits()
    assert res.first_fault["seal_lost"] == 30 and res.stop_reason == "seal_lost"
    a = res.log.arrays()
    start = a["cmd_p"][29]
    # flange z points down (q = (0, 1, 0, 0)): retreating along −z_flange is world +z
    np.testing.assert_allclose(a["cmd_p"][-1], start + np.array([0, 0, lim.backoff_distance_m]), atol=1e-12)
    steps = np.linalg.norm(np.diff(a["cmd_p"][29:], axis=0), axis=1)
    assert np.all(steps <= lim.backoff_speed_m_s * 0.004 + 1e-12)
    n_backoff = int(np.ceil(lim.backoff_distance_m / (lim.backoff_speed_m_s * 0.004)))
    assert res.last_cycle == 30 + n_backoff - 1
    assert_robot_still(rig, res)
    np.testing.assert_allclose(rig.fake_robot.pose[0], a["cmd_p"][-1], atol=1e-9)


def slow_at(cycles_late, at):
    """Takes ``cycles_late`` periods of (simulated) compute at call ``at``."""
    def hook(n, out, clock):
        if n == at:
            clock.elapse(cycles_late * 0.004)
        return out
    return wrapped(hook)


def test_deadline_miss_skips_cycles_and_never_bursts(rigs):
    rig = rigs()
    res = drive(rig, slow_at(2.5, 50), cycles=100)
    a = res.log.arrays()
    assert res.final_state == State.RUNNING and "clock_jump" not in res.fault_counts
    assert a["deadline_miss"].sum() == 1 and a["deadline_miss"][50]
    assert a["cycle"][51] == 52 and a["skipped"][51] == 1  # cycle 51 skipped, not run late
    assert np.all(np.diff(a["cycle"]) >= 1)
    assert len(np.unique(np.floor(a["t"] / 0.004 + 1e-9))) == len(a["t"])  # one cycle per period at most
    assert res.cycles_run + a["skipped"].sum() == 100


def test_clock_jump_holds_then_recovers(rigs):
    rig = rigs()
    res = drive(rig, slow_at(10, 50), cycles=150)
    assert res.first_fault["clock_jump"] == 60 and res.fault_counts["clock_jump"] == 1
    assert res.final_state == State.RUNNING


class BackwardsClock(SimClock):
    def __init__(self, at):
        super().__init__()
        self.at, self.calls = at, 0

    def sleep_until(self, t):
        self.calls += 1
        super().sleep_until(t)
        if self.calls == self.at:
            self.t -= 0.05


def test_clock_going_backwards_stops(rigs):
    rig = rigs()
    res = drive(rig, cycles=150, clock=BackwardsClock(40))
    assert res.stop_reason == "clock_backwards"
    assert_robot_still(rig, res)


def compiling(change_at):
    """Reports a compile counter: one compile during warm-up (fine), another at call ``change_at``."""
    return wrapped(lambda n, out, clock: dataclasses.replace(out, info={"compiles": 1 + (n >= 3) + (n >= change_at)}))


def test_recompilation_after_warmup_is_a_fault(rigs):
    rig = rigs()
    res = drive(rig, compiling(60), cycles=150)
    assert res.stop_reason == "recompiled" and res.first_fault["recompiled"] == 60


def test_real_jax_retrace_is_caught_by_the_compile_counter(rigs):
    import jax
    import jax.numpy as jnp

    from cupjax.hw.loop import JaxCompileCounter

    f = jax.jit(lambda x: x * 2.0)
    counter = JaxCompileCounter()
    try:
        def make(p0, q0, clock):
            n = [-1]

            def policy(robot, w, v, now):
                n[0] += 1
                x = jnp.zeros(3 if n[0] < 40 else 4)  # a new shape at call 40 retraces
                f(x).block_until_ready()
                return PolicyOutput(p0, q0)
            return policy

        rig = rigs()
        clock = SimClock()
        p0, q0 = rig.fake_robot.pose
        res = run_loop(rig.robot, rig.sensor, make(p0, q0, clock), config=LoopConfig(cycles=100), clock=clock,
                       plant=rig, compile_count=counter)
    finally:
        counter.close()
    assert res.stop_reason == "recompiled" and res.first_fault["recompiled"] == 40


def test_policy_exception_stops(rigs):
    rig = rigs()

    def boom(out):
        raise RuntimeError("solver crashed")

    res = drive(rig, flaky({33}, boom), cycles=100)
    assert res.first_fault["policy_exception"] == 33 and "solver crashed" in res.stop_reason
    assert_robot_still(rig, res)


class SilentRobot:
    def read(self):
        return None

    def command(self, p, q):
        raise AssertionError("must not be commanded")

    def stop(self):
        pass


def test_no_feedback_at_start_never_commands(rigs):
    rig = rigs()
    res = drive(rig, make_hold_policy_factory(), robot=SilentRobot(), cycles=10, start_timeout_s=0.05)
    assert res.final_state == State.STOP and res.stop_reason == "no_feedback_at_start" and res.cycles_run == 0


def make_hold_policy_factory():
    return lambda p0, q0, clock: make_hold_policy(p0, q0)


def test_real_clock_loop_keeps_its_schedule_logic(rigs):
    rig = rigs(rate_hz=500.0, robot_rate_hz=250.0, sensor_rate_hz=1000.0, lockstep=False)
    p0, q0 = rig.fake_robot.pose
    res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=rig.vacuum,
                   config=LoopConfig(rate_hz=500.0, cycles=200), clock=RealClock())
    a = res.log.arrays()
    assert np.all(np.diff(a["cycle"]) >= 1)
    if res.final_state != State.STOP:  # a late last wake-up skips past the end without a row
        assert res.cycles_run + a["skipped"].sum() <= 200 <= res.last_cycle
    assert np.all(a["lateness"] >= 0)


def test_validate_command_closed_form():
    lim = SafetyLimits(max_speed_m_s=0.25, max_rot_speed_rad_s=1.0)
    p, T = np.array([0.4, 0.0, 0.3]), 0.004
    assert validate_command(p + [0.001, 0, 0], Q_DOWN, p, Q_DOWN, lim, T) is None  # 1 mm = 0.25 m/s · 4 ms
    assert "step" in validate_command(p + [0.00101, 0, 0], Q_DOWN, p, Q_DOWN, lim, T)
    half = 0.5 * 0.99 * 1.0 * T  # rotation of 0.99 × the per-cycle limit about x
    q_ok = np.array([-np.sin(half), np.cos(half), 0, 0])
    assert validate_command(p, q_ok, p, Q_DOWN, lim, T) is None
    half = 0.5 * 1.01 * T
    assert "rotation" in validate_command(p, np.array([-np.sin(half), np.cos(half), 0, 0]), p, Q_DOWN, lim, T)
    assert validate_command(p, -Q_DOWN, p, Q_DOWN, lim, T) is None  # q and −q are the same rotation


def test_tool_axis_matches_spatial():
    from cupjax.core import spatial
    from cupjax.hw.safety import tool_axis

    rng = np.random.default_rng(0)
    for q in [Q_DOWN, np.array([1.0, 0, 0, 0]), *rng.normal(size=(5, 4))]:
        q = q / np.linalg.norm(q)
        np.testing.assert_allclose(tool_axis(q), np.asarray(spatial.quat_to_matrix(q))[:, 2], atol=1e-12)


def test_bad_limits_and_config_are_rejected():
    with pytest.raises(ValueError, match="workspace"):
        SafetyLimits(workspace_lo=(0, 0, 0), workspace_hi=(1, -1, 1))
    with pytest.raises(ValueError, match="max_force_n"):
        SafetyLimits(max_force_n=-1)
    with pytest.raises(ValueError, match="rate_hz"):
        LoopConfig(rate_hz=0)
    with pytest.raises(ValueError, match="plant"):
        run_loop(SilentRobot(), None, None, clock=SimClock())


def test_cli_run_on_the_loopback_fakes(tmp_path, capsys):
    import json

    from cupjax.cli.run import main

    rc = main(robot="fake-egm", sensor="fake-netft", cycles=150, policy="circle", log=tmp_path / "run.npz", json=True)
    out = json.loads(capsys.readouterr().out)
    assert rc == (1 if out["final_state"] == "STOP" else 0)
    z = load_log(out["log"])
    assert len(z["cycle"]) == out["cycles_run"] > 0
    assert out["counters"]["robot"]["received"] > 0 and out["counters"]["sensor"]["received"] > 0
    assert main(robot="egm", sensor="sim", cycles=10) == 2
    assert "go together" in capsys.readouterr().err
    # lock-step fakes under the simulated clock: deterministic, no tare (nothing to bias)
    assert main(robot="fake-egm", sensor="fake-netft", fake_clock="sim", cycles=100, policy="circle", json=True) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cycles_run"] == 100 and out["timing"]["deadline_misses"] == 0 and out["fault_counts"] == {}
    assert out["counters_run"]["sensor"]["lost"] == 0 and out["counters_run"]["robot"]["received"] >= 99


def test_real_clock_realtime_priority_is_restored():
    import os

    before = os.sched_getscheduler(0)
    clock = RealClock(rt_priority=5)
    try:
        clock.begin()
    except RuntimeError as e:
        pytest.skip(f"SCHED_FIFO not permitted here: {e}")
    try:
        assert os.sched_getscheduler(0) == os.SCHED_FIFO
    finally:
        clock.end()
    assert os.sched_getscheduler(0) == before


def test_step_limit_covers_skipped_periods(rigs):
    """After a skip the policy (time-based) moved further: allowed, up to max_skip_cycles periods."""
    rig = rigs()

    def slide(p0, q0, clock):
        n = [-1]

        def policy(robot, w, v, now):
            n[0] += 1
            if n[0] == 50:
                clock.elapse(3.5 * 0.004)  # 2 periods skipped after this one
            return PolicyOutput(p0 + np.array([0.2 * now, 0, 0]), q0)  # 0.8 of the speed limit
        return policy

    res = drive(rig, slide, cycles=100)
    a = res.log.arrays()
    assert "invalid_command" not in res.fault_counts and res.final_state == State.RUNNING
    assert a["skipped"].sum() == 2
    i = int(np.flatnonzero(a["skipped"])[0])
    step = np.linalg.norm(a["cmd_p"][i] - a["cmd_p"][i - 1])
    assert step > SafetyLimits().max_speed_m_s * 0.004  # more than one period's worth, yet accepted


def test_cli_run_on_the_mujoco_plant(capsys):
    """The same loop drives the simulated plant under the simulated clock (hold policy)."""
    import json

    pytest.importorskip("cupjax.sim.plant")
    from cupjax.cli.run import main

    rc = main(robot="sim", sensor="sim", cycles=50, json=True)
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["final_state"] == "RUNNING" and out["cycles_run"] == 50
    assert out["timing"]["deadline_misses"] == 0  # simulated time: compute never makes a cycle late


def test_limit_step_closed_form():
    from cupjax.hw.safety import limit_step, quat_angle, slerp_limited

    p0, q0 = np.array([0.4, 0.0, 0.3]), Q_DOWN
    half = 0.5 * 0.1  # 0.1 rad about x from Q_DOWN
    q1 = np.array([-np.sin(half), np.cos(half), 0, 0])
    p, q = limit_step(p0 + [0.003, 0.004, 0.0], q1, p0, q0, 0.001, 0.02)
    np.testing.assert_allclose(p, p0 + [0.0006, 0.0008, 0.0], atol=1e-15)  # 1 mm along the 3-4-5 direction
    assert quat_angle(q, q0) == pytest.approx(0.02) and quat_angle(q, q1) == pytest.approx(0.08)
    p, q = limit_step(p0 + [0.0005, 0, 0], q1, p0, q0, 0.001, 0.2)  # within both limits: the target itself
    np.testing.assert_allclose(p, p0 + [0.0005, 0, 0]) and np.testing.assert_allclose(q, q1)
    np.testing.assert_allclose(slerp_limited(q0, -q1, 0.2), q1)  # −q is the same rotation


def test_slew_limit_follows_a_far_target_at_the_speed_limit_and_still_refuses_nan(rigs):
    rig = rigs()
    lim = SafetyLimits()

    def jump(p0, q0, clock):  # a 10 mm jump at once, then NaN on calls 30-31
        n = [-1]

        def policy(robot, w, v, now):
            n[0] += 1
            p = p0 + np.array([0.01, 0, 0])
            return PolicyOutput(p * np.nan if n[0] in (30, 31) else p, q0)
        return policy

    res = drive(rig, jump, cycles=60, slew_limit=True)
    a = res.log.arrays()
    T = 0.004
    p0 = a["robot_p"][0]
    x = a["cmd_p"][:, 0] - p0[0]
    # from rest the speed grows by max_accel · T per cycle: x_k = a T² k (k + 1) / 2 (closed form)
    k = np.arange(1, 6)
    np.testing.assert_allclose(x[:5], lim.max_accel_m_s2 * T * T * k * (k + 1) / 2, atol=1e-12)
    v = np.diff(np.concatenate([[0.0], x[:30]])) / T
    assert np.all(np.abs(v) <= lim.max_speed_m_s * (1 + 1e-9))
    assert np.all(np.abs(np.diff(np.concatenate([[0.0], v]))) <= lim.max_accel_m_s2 * T * (1 + 1e-9))
    assert np.max(x) <= 0.01 + 1e-9 and x[-1] == pytest.approx(0.01, abs=1e-6)  # arrives, no overshoot
    assert res.fault_counts == {"invalid_command": 2} and res.first_fault["invalid_command"] == 30
    assert np.all(np.isfinite(a["cmd_p"])) and res.final_state == State.RUNNING
    without = drive(rigs(), jump, cycles=20)
    assert without.fault_counts["invalid_command"] >= 1  # the default refuses the same jump


def test_counters_run_excludes_what_came_before_the_loop(rigs):
    rig = rigs()
    rig.fake_sensor.out.one_shot["drop"] = 3
    for _ in range(5):
        rig.advance(0.004)
    rig.sensor.read()  # the 3-record gap is counted now, before the loop
    res = drive(rig, cycles=50)
    assert res.counters["sensor"]["lost"] == 3 and res.counters_run["sensor"]["lost"] == 0
    assert 0 < res.counters_run["robot"]["received"] < res.counters["robot"]["received"]


def test_plant_arm_sets_the_same_hand_target_as_the_plant_command():
    pytest.importorskip("cupjax.sim.plant")
    from cupjax.hw.testing import PlantArm
    from cupjax.sim import MujocoPlant, Scenario

    pl = MujocoPlant(Scenario.wood())
    arm = PlantArm(pl, base_origin=(0.3, 0.2, 0.1))
    rng = np.random.default_rng(2)
    for _ in range(3):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = rng.normal(size=3) * 0.01 + 0.2
        arm._command(p, q)
        mine = pl._target_p.copy(), pl._target_R.copy()
        assert pl.robot.command(p, q)
        np.testing.assert_allclose(mine[0], pl._target_p, atol=1e-15)
        np.testing.assert_allclose(mine[1], pl._target_R, atol=1e-12)
    np.testing.assert_allclose(arm.pose[0] - [0.3, 0.2, 0.1], Scenario.wood().start_hand_pose()[0], atol=1e-9)


def test_real_clock_all_threads_priority_is_restored():
    import os
    import threading as th

    ev = th.Event()
    t = th.Thread(target=ev.wait, daemon=True)
    t.start()
    tid = t.native_id
    before = os.sched_getscheduler(tid)
    clock = RealClock(rt_priority=5, all_threads=True)
    try:
        clock.begin()
    except RuntimeError as e:
        ev.set()
        pytest.skip(f"SCHED_FIFO not permitted here: {e}")
    try:
        assert os.sched_getscheduler(tid) == os.SCHED_FIFO
    finally:
        clock.end()
        ev.set()
    assert os.sched_getscheduler(tid) == before and os.sched_getscheduler(0) == before

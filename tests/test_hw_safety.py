"""Safety of the hardware path (issue 21): peer-only links, seal loss from the wrench,
vacuum dropout, stop requests and the watchdog, acceleration shaping, the workspace box,
the sensor's rated range, and fuzzed decoders.  Lock-step rigs and the simulated clock
unless a real clock is the point (stop signals, the watchdog)."""

import os
import signal
import socket
import threading
import time

import numpy as np
import pytest

pytest.importorskip("abb_robot_client")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cupjax.hw.egm import EGMRobot, decode_feedback, encode_feedback  # noqa: E402
from cupjax.hw.loop import LoopConfig, PolicyOutput, RealClock, SimClock, StopRequest, circle_policy, run_loop  # noqa: E402
from cupjax.hw.netft import (  # noqa: E402
    MINI40_SI_40_2_FORCE_N,
    MINI40_SI_40_2_TORQUE_NM,
    NetFT,
    pack_record,
    unpack_records,
)
from cupjax.hw.safety import SafetyLimits, State, limit_accel, validate_command, workspace_for_task  # noqa: E402
from cupjax.hw.seal_watch import SealWatch, SealWatchConfig, detect_seal_loss  # noqa: E402
from cupjax.hw.testing import FakeEGMController, FakeNetFT, LoopbackRig  # noqa: E402

T = 0.004
Q_DOWN = np.array([0.0, 1.0, 0.0, 0.0])


def _loopback2_ok() -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.2", 0))
        return True
    except OSError:
        return False
    finally:
        s.close()


needs_127_0_0_2 = pytest.mark.skipif(not _loopback2_ok(), reason="127.0.0.2 is not a usable loopback address here")


def forge(host: str, dest, payload: bytes) -> tuple:
    """Send one datagram from a fresh socket bound to ``host``; returns its source address."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    s.sendto(payload, dest)
    src = s.getsockname()
    s.close()
    return src


def pump(drv, n=1, timeout=0.5):
    drv.wait_datagrams(n, timeout)


# ------------------------------------------------------------------------------ EGM peer
def _pairs(build):
    """A fixture body: ``make(**kw)`` builds a (fake, driver) pair; all are closed afterwards."""
    made = []

    def make(**kw):
        made.append(build(**kw))
        return made[-1]

    yield make
    for fake, drv in made:
        fake.close()
        drv.close()


def _egm(**kw):
    drv = EGMRobot(port=0, bind_host="127.0.0.1", **kw)
    return FakeEGMController(drv.local_port, (0.4, 0.1, 0.3), Q_DOWN), drv


def _netft(**kw):
    fake = FakeNetFT(rate_hz=1000.0)
    host, port = fake.address
    drv = NetFT(host, port, bind_host="127.0.0.1", **kw)
    drv.start()
    fake.rx.wait(1)
    return fake, drv


@pytest.fixture
def egm_pair():
    yield from _pairs(_egm)


def _step(fake, drv, n=1):
    for _ in range(n):
        sent = fake.advance(T)
        drv.wait_datagrams(len(drv._rx.items) + sent)


def test_egm_forged_feedback_from_another_port_is_dropped_and_counted(egm_pair):
    fake, drv = egm_pair()
    _step(fake, drv, 3)
    s = drv.read()
    assert s is not None and drv.peer == fake.sock.getsockname()
    # the attack: far-ahead sequence number, a pose 0.5 m off, from another port on the same host
    bad = encode_feedback(fake.seq + 10_000, 10**6, (0.9, 0.1, 0.3), Q_DOWN)
    forge("127.0.0.1", ("127.0.0.1", drv.local_port), bad)
    pump(drv, 1)
    assert drv.read() is None
    assert drv.counters.extra["foreign"] == 1 and drv.counters.received == 3
    _step(fake, drv, 2)  # the real robot is not locked out
    s = drv.read()
    assert s is not None and s.seq == fake.seq and abs(s.pose_p[0] - 0.4) < 1e-9
    assert drv.peer == fake.sock.getsockname()  # commands still go to the robot
    assert drv.command(s.pose_p, s.pose_q)
    fake.rx.wait(1)
    assert len(fake.rx.items) == 1


@needs_127_0_0_2
def test_egm_with_a_configured_robot_address_ignores_other_hosts_even_first(egm_pair):
    fake, drv = egm_pair(robot_host="127.0.0.1")
    forge("127.0.0.2", ("127.0.0.1", drv.local_port), encode_feedback(1, 4, (0.9, 0, 0.3), Q_DOWN))
    pump(drv, 1)
    assert drv.read() is None and drv.peer is None  # the forger did not become the peer
    assert drv.counters.extra["foreign"] == 1 and drv.counters.extra["foreign_last"].startswith("127.0.0.2:")
    _step(fake, drv, 2)
    s = drv.read()
    assert s is not None and abs(s.pose_p[0] - 0.4) < 1e-9 and drv.peer[0] == "127.0.0.1"


def test_egm_resynchronises_after_a_genuine_restart_only(egm_pair):
    fake, drv = egm_pair()
    _step(fake, drv, 50)
    assert drv.read().seq == 50
    # one late datagram (an old sequence number) is out of order, never a restart
    fake.out.sock.sendto(encode_feedback(10, 40, fake.p, fake.q), fake.target)
    pump(drv, 1)
    assert drv.read() is None and drv.counters.out_of_order == 1 and drv.counters.extra["resync"] == 0
    fake.seq = 0  # the controller restarts: seqno and tm start over
    _step(fake, drv, 4)
    assert drv.read() is None and drv.counters.extra["resync"] == 0  # 4 in order: not yet
    _step(fake, drv, 1)
    s = drv.read()
    assert s is not None and s.seq == 5 and drv.counters.extra["resync"] == 1
    _step(fake, drv, 2)
    assert drv.read().seq == 7


# ------------------------------------------------------------------------------ Net F/T peer
@pytest.fixture
def ft_pair():
    yield from _pairs(_netft)


def _ft_step(fake, drv, n=1):
    sent = fake.advance(n * 0.001)
    drv.wait_datagrams(len(drv._rx.items) + sent)


@needs_127_0_0_2
def test_netft_forged_records_from_another_port_or_host_are_dropped(ft_pair):
    fake, drv = ft_pair()
    fake.wrench = np.array([1.0, 0, 0, 0, 0, 0])
    _ft_step(fake, drv, 3)
    assert drv.read().wrench[0] == pytest.approx(1.0)
    bad = pack_record(fake.rdt_seq + 1000, 0, 0, [-30e6, 0, 0, 0, 0, 0])  # −30 N, far ahead
    me = ("127.0.0.1", drv.local_port)
    forge("127.0.0.1", me, bad)
    forge("127.0.0.2", me, bad)
    pump(drv, 2)
    assert drv.read() is None and drv.counters.extra["foreign"] == 2
    _ft_step(fake, drv, 2)  # the sensor is not locked out
    s = drv.read()
    assert s is not None and s.seq == fake.rdt_seq and s.wrench[0] == pytest.approx(1.0)


def test_netft_resynchronises_after_the_sensor_restarts(ft_pair):
    fake, drv = ft_pair()
    _ft_step(fake, drv, 100)
    assert drv.read().seq == 100
    fake.rdt_seq = 0
    _ft_step(fake, drv, 6)
    s = drv.read()
    assert s is not None and s.seq == 6 and drv.counters.extra["resync"] == 1


def test_mini40_rated_range_marks_saturation(ft_pair):
    fake, drv = ft_pair(rated_force_n=MINI40_SI_40_2_FORCE_N, rated_torque_nm=MINI40_SI_40_2_TORQUE_NM)
    fake.wrench = np.array([39.0, 0, 100.0, 0, 0, 1.9])
    _ft_step(fake, drv, 1)
    assert not drv.read().saturated
    fake.wrench = np.array([0.0, 0, 121.0, 0, 0, 0])  # Fz beyond 120 N
    _ft_step(fake, drv, 1)
    assert drv.read().saturated
    fake.wrench = np.array([0.0, 0, 0, 2.1, 0, 0])  # Tx beyond 2 N·m
    _ft_step(fake, drv, 1)
    assert drv.read().saturated


def test_loop_sees_a_link_resync_as_one_held_cycle():
    with LoopbackRig() as rig:
        p0, q0 = rig.fake_robot.pose

        def restart(r):
            r.fake_robot.seq = 0

        cfg = LoopConfig(cycles=80, limits=SafetyLimits())
        res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=rig.vacuum, config=cfg,
                       clock=SimClock(), plant=rig, on_cycle=lambda k: restart(rig) if k == 40 else None)
    assert res.final_state == State.RUNNING and res.fault_counts["link_resync"] == 1
    assert res.fault_counts.get("robot_stale", 0) <= 3  # the five datagrams before the resync


# ------------------------------------------------------------------------------ fuzzed decoders
class _Q:
    def __init__(self):
        self.items = []

    def pop_all(self):
        out, self.items = self.items, []
        return out


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.binary(max_size=200), min_size=1, max_size=8))
def test_fuzz_egm_driver_never_raises_and_counts_every_datagram(bufs):
    drv = EGMRobot(port=0, bind_host="127.0.0.1")
    try:
        drv._rx = _Q()
        peer = ("127.0.0.1", 40000)
        drv._rx.items = [(b, peer, 0.0) for b in bufs]
        drv.read()
        c = drv.counters
        handled = c.received + c.corrupt + c.duplicate + c.out_of_order + c.extra["stale"]
        assert handled == len(bufs)
    finally:
        drv.close()


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_egm_decoder_raises_only_value_error(buf):
    try:
        fb = decode_feedback(buf)
    except ValueError:
        return
    assert np.all(np.isfinite(fb.pose_p)) and abs(np.linalg.norm(fb.pose_q) - 1) < 1e-9


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=120), min_size=1, max_size=8))
def test_fuzz_netft_driver_never_raises_and_counts_every_record(bufs):
    drv = NetFT("127.0.0.1", 49152, bind_host="127.0.0.1", rated_force_n=MINI40_SI_40_2_FORCE_N,
                rated_torque_nm=MINI40_SI_40_2_TORQUE_NM)
    try:
        drv._rx = _Q()
        drv._rx.items = [(b, drv.address, 0.0) for b in bufs]
        s = drv.read()
        c = drv.counters
        n_rec = sum(len(b) // 36 for b in bufs if b and len(b) % 36 == 0)
        assert c.corrupt == sum(1 for b in bufs if not b or len(b) % 36)
        assert c.received + c.duplicate + c.out_of_order == n_rec
        if s is not None:
            assert s.wrench.shape == (6,) and np.all(np.isfinite(s.wrench))
    finally:
        drv.sock.close()


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_rdt_decoder_raises_only_value_error(buf):
    try:
        recs = unpack_records(buf)
    except ValueError:
        assert len(buf) == 0 or len(buf) % 36
        return
    assert len(recs) == len(buf) // 36


# ------------------------------------------------------------------------------ seal watch
def test_seal_watch_step_is_detected_after_the_confirm_time_and_a_ramp_is_not():
    cfg = SealWatchConfig()
    t = np.arange(0, 2.0, 0.001)
    fz = np.where(t < 1.0, 2.0, -8.0)  # a 10 N collapse at t = 1 s
    W = np.zeros((len(t), 6))
    W[:, 2] = fz
    td = detect_seal_loss(t, W, cfg)
    assert td == pytest.approx(1.0 - 0.001 + cfg.confirm_s, abs=1.5e-3)  # onset at the last good sample
    # the same 10 N over 1 s (a quasi-static push): at most 1 N per window_s, never an alarm
    W[:, 2] = np.where(t < 0.5, 2.0, np.maximum(2.0 - 10.0 * (t - 0.5), -8.0))
    assert detect_seal_loss(t, W, cfg) is None
    # a one-sample spike (shorter than confirm_s) is not a loss
    W[:, 2] = 2.0
    W[1000, 2] = -8.0
    assert detect_seal_loss(t, W, cfg) is None
    # the bending torque springing back by more than bend_nm is a loss too (a bent, pushing cup)
    W[:, 2] = -8.0
    W[:, 3] = np.where(t < 1.0, 0.1, 0.1 + 1.2 * cfg.bend_nm)
    assert detect_seal_loss(t, W, cfg) == pytest.approx(1.0 - 0.001 + cfg.confirm_s, abs=1.5e-3)
    # sparse stream: one sample after the drop is enough (the onset is the previous sample)
    w = SealWatch(cfg)
    assert not w.update(0.0, [0, 0, 2.0, 0, 0, 0]) and w.update(0.5, [0, 0, -5.0, 0, 0, 0])


@pytest.mark.hardware_data
def test_seal_watch_raises_no_alarm_on_the_papers_runs(hardware_dir):
    """None of the paper's closed- and open-loop runs lost the seal: no alarm on any."""
    from cupjax.io.bags import read_topic

    runs = sorted((hardware_dir / "runs").glob("*.bag"))
    assert len(runs) >= 20
    for f in runs:
        w = read_topic(f, "wrench")
        W = w.wrench * np.r_[1, 1, 1, 1e-3, 1e-3, 1e-3]  # the runs' torques are N·mm
        assert detect_seal_loss(w.t_bag, W) is None, f.name


def test_loop_backs_off_on_a_wrench_only_seal_loss():
    state = {"lost": False}

    def wrench(p, q, t):
        return np.array([0.0, 0.0, -8.0 if state["lost"] else 2.0, 0.0, 0.0, 0.0])

    with LoopbackRig(wrench_fn=wrench) as rig:
        p0, q0 = rig.fake_robot.pose
        cfg = LoopConfig(cycles=400, limits=SafetyLimits(wrench_seal_check="on"))
        res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=None, config=cfg,
                       clock=SimClock(), plant=rig,
                       on_cycle=lambda k: state.update(lost=True) if k == 50 else None)
    # the collapse is first read at cycle 51; the onset is the previous sample (cycle 50), and it
    # must hold for confirm_s = 12 ms = 3 cycles: declared at cycle 53
    assert res.first_fault["seal_lost_wrench"] == 53
    assert res.stop_reason == "seal_lost" and res.final_state == State.STOP
    a = res.log.arrays()
    assert a["cmd_p"][-1][2] > a["cmd_p"][50][2] + 0.019  # retreated 20 mm along −z of the flange (up)


# ------------------------------------------------------------------------------ vacuum dropout
@pytest.mark.parametrize("switch", ["mute", "freeze"])
def test_dead_or_stale_vacuum_sensor_holds_then_stops_never_sealed(switch):
    with LoopbackRig() as rig:
        p0, q0 = rig.fake_robot.pose
        res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=rig.vacuum,
                       config=LoopConfig(cycles=300), clock=SimClock(), plant=rig,
                       on_cycle=lambda k: setattr(rig.vacuum, switch, True) if k == 30 else None)
    lim = SafetyLimits()
    last_fresh = 29 if switch == "mute" else 30  # a frozen stamp: the sample read at cycle 30 is still new
    assert res.first_fault["vacuum_dropout"] == last_fresh + lim.vacuum_gap_cycles + 1
    assert res.stop_reason == "hold_timeout" and res.final_state == State.STOP


# ------------------------------------------------------------------------------ stops, watchdog
def test_stop_request_ends_through_the_safe_path_and_keeps_the_log():
    with LoopbackRig() as rig:
        p0, q0 = rig.fake_robot.pose
        stop = StopRequest()
        res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=rig.vacuum,
                       config=LoopConfig(cycles=500), clock=SimClock(), plant=rig, stop=stop,
                       on_cycle=lambda k: stop.request_stop("test") if k == 60 else None)
        assert res.final_state == State.STOP and res.stop_reason == "stop_requested: test"
        assert res.cycles_run == 61 and res.log.n == 61
        a = res.log.arrays()
        np.testing.assert_allclose(a["cmd_p"][-1], a["cmd_p"][-2])  # the last safe command, held
        p1 = rig.fake_robot.pose[0]
        assert not rig.robot.command(p1 + [0.001, 0, 0], Q_DOWN)  # robot.stop(): motion refused
        for _ in range(10):
            rig.advance(T)
        assert np.linalg.norm(rig.fake_robot.pose[0] - a["cmd_p"][-1]) < 1e-9


def test_stop_file_and_event(tmp_path):
    f = tmp_path / "STOP"
    s = StopRequest(stop_file=f, poll_s=0.0)
    assert not s.is_set()
    f.write_text("")
    assert s.is_set() and s.reason == f"stop file {f}"
    ev = threading.Event()
    with LoopbackRig() as rig:
        p0, q0 = rig.fake_robot.pose
        res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=rig.vacuum,
                       config=LoopConfig(cycles=100), clock=SimClock(), plant=rig, stop=ev,
                       on_cycle=lambda k: ev.set() if k == 20 else None)
    assert res.stop_reason == "stop_requested: stop event set" and res.cycles_run == 21


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_request_the_stop_in_real_time(sig):
    with LoopbackRig(lockstep=False) as rig:
        time.sleep(0.05)
        p0, q0 = rig.fake_robot.pose
        stop = StopRequest()
        fired = []

        def kill(k):
            if k >= 25 and not fired:  # k itself may be skipped under a real clock
                fired.append(k)
                os.kill(os.getpid(), sig)

        with stop.signals():
            res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=rig.vacuum,
                           config=LoopConfig(cycles=5000, limits=SafetyLimits(hold_max_cycles=10_000,
                                                                              robot_gap_cycles=1000)),
                           clock=RealClock(), stop=stop, on_cycle=kill)
        assert signal.getsignal(sig) is not None and stop.reason == signal.Signals(sig).name
    assert res.final_state == State.STOP and res.stop_reason.startswith("stop_requested")
    assert res.cycles_run < 5000


def test_watchdog_keeps_sending_the_hold_command_while_the_policy_blocks():
    with LoopbackRig(lockstep=False) as rig:
        time.sleep(0.05)
        p0, q0 = rig.fake_robot.pose
        calls = [0]

        def slow(robot, w, v, now):
            calls[0] += 1
            if calls[0] == 20:
                time.sleep(0.2)  # 50 periods at 250 Hz
            return PolicyOutput(p0, q0)

        sent0 = rig.robot.counters.extra["sent"]
        res = run_loop(rig.robot, rig.sensor, slow, vacuum=rig.vacuum,
                       config=LoopConfig(cycles=100, limits=SafetyLimits(hold_max_cycles=10_000,
                                                                         robot_gap_cycles=1000, max_skip_cycles=1000)),
                       clock=RealClock())
    # the stall is 50 periods; the watchdog starts 3 periods after the cycle start: ≥ 20 sends even on a loaded machine
    assert res.watchdog_sends >= 20
    assert rig.robot.counters.extra["sent"] - sent0 >= res.cycles_run + res.watchdog_sends - 1


def test_an_exception_escaping_the_loop_still_stops_the_robot():
    with LoopbackRig() as rig:
        p0, q0 = rig.fake_robot.pose

        def boom(k):
            if k == 10:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 0.4), vacuum=rig.vacuum,
                     config=LoopConfig(cycles=100), clock=SimClock(), plant=rig, on_cycle=boom)
        assert not rig.robot.command(p0, q0)  # robot.stop() was called


# ------------------------------------------------------------------------------ command limits
def test_limit_accel_closed_forms():
    z = np.zeros(3)
    # from rest towards a far still target: one cycle adds max_accel · dt of speed
    p, v = limit_accel([1.0, 0, 0], z, z, 0.004, 0.25, 2.5)
    np.testing.assert_allclose(v, [0.01, 0, 0]) and np.testing.assert_allclose(p, [4e-5, 0, 0])
    # a target moving at a constant 0.1 m/s, already tracked: reproduced exactly
    p, v = limit_accel([0.0004, 0, 0], z, [0.1, 0, 0], 0.004, 0.25, 2.5, target_v=[0.1, 0, 0])
    np.testing.assert_allclose(p, [0.0004, 0, 0], atol=1e-15) and np.testing.assert_allclose(v, [0.1, 0, 0])
    # at full speed next to a still target: decelerates by at most max_accel · dt, speed never above the cap
    p, v = limit_accel([0.001, 0, 0], z, [0.25, 0, 0], 0.004, 0.25, 2.5)
    assert v[0] == pytest.approx(0.24)
    # jerk: from zero acceleration the acceleration grows by at most max_jerk · dt
    p, v = limit_accel([1.0, 0, 0], z, z, 0.004, 0.25, 2.5, last_a=z, max_jerk=100.0)
    assert v[0] / 0.004 == pytest.approx(100.0 * 0.004)
    # many random cycles: both bounds always hold
    rng = np.random.default_rng(0)
    p, v = z.copy(), z.copy()
    for _ in range(500):
        p1, v1 = limit_accel(p + rng.normal(0, 0.01, 3), p, v, 0.004, 0.25, 2.5)
        assert np.linalg.norm(v1) <= 0.25 + 1e-12 and np.linalg.norm(v1 - v) <= 2.5 * 0.004 + 1e-12
        np.testing.assert_allclose(p1 - p, v1 * 0.004, atol=1e-15)
        p, v = p1, v1


def test_jerk_check_and_table_workspace():
    lim = SafetyLimits(max_jerk_m_s3=50.0)
    z = np.zeros(3)
    # 10 µm in one 4 ms cycle from rest: a = 0.625 m/s² (< 2.5), jerk a / T = 156 m/s³ (> 50)
    assert "jerk" in validate_command([1e-5, 0, 0], Q_DOWN, z, Q_DOWN, lim, 0.004, last_v=z, last_a=z)
    assert validate_command([1e-9, 0, 0], Q_DOWN, z, Q_DOWN, lim, 0.004, last_v=z, last_a=z) is None
    lo, hi = workspace_for_task(0.0, 0.005)
    assert lo[2] == -0.005 and SafetyLimits().workspace_lo[2] == -0.005
    lim = SafetyLimits(workspace_lo=lo, workspace_hi=hi)
    assert "workspace" in validate_command([0.0, 0.0, -0.006], Q_DOWN, z, Q_DOWN, lim, 1.0, check_step=False)
    with pytest.raises(ValueError, match="table margin"):
        workspace_for_task(0.0, -1.0)


def test_cli_run_validates_options_before_any_work(capsys):
    from cupjax.cli.run import main

    bad = [dict(goal_deg=-10.0), dict(goal_deg=1000.0), dict(rate_hz=0.0), dict(cycles=0),
           dict(max_accel_mm_s2=-1.0), dict(table_margin_mm=-5.0), dict(rated_force_n="40,40"),
           dict(workspace_hi_mm="1,2,nan"), dict(robot_port=70000), dict(circle_period_s=0.0),
           dict(robot_host="10.0.0.1")]
    for kw in bad:
        assert main(cycles=kw.pop("cycles", 10), **kw) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("cupjax run: --"), (kw, err)

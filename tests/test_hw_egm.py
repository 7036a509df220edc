"""ABB EGM link against the loopback fake controller, and interop with abb_robot_client."""

import numpy as np
import pytest

pytest.importorskip("abb_robot_client")

from abb_robot_client._egm_protobuf import egm_pb2  # noqa: E402
from abb_robot_client.egm import EGM  # noqa: E402

from cupjax.hw.egm import (  # noqa: E402
    EGMRobot,
    decode_feedback,
    decode_reference,
    encode_feedback,
    encode_reference,
)
from cupjax.hw.testing import FakeEGMController  # noqa: E402

T = 1.0 / 250.0
Q_DOWN = np.array([0.0, 1.0, 0.0, 0.0])


@pytest.fixture
def pair():
    made = []

    def make(**kw):
        drv = EGMRobot(port=0, bind_host="127.0.0.1")
        fake = FakeEGMController(drv.local_port, (0.4, 0.1, 0.3), Q_DOWN, **kw)
        made.append((fake, drv))
        return fake, drv

    yield make
    for fake, drv in made:
        fake.close()
        drv.close()


def step(fake, drv, n=1):
    sent_before = drv.counters.extra["sent"]
    base = len(drv._rx.items)
    sent = 0
    for _ in range(n):
        new = drv.counters.extra["sent"] - sent_before
        if new:
            fake.rx.wait(len(fake.rx.items) + new)
            sent_before = drv.counters.extra["sent"]
        sent += fake.advance(T)
    drv.wait_datagrams(base + sent)


def test_feedback_wire_is_mm_and_driver_reports_m():
    m = egm_pb2.EgmRobot()
    m.header.seqno, m.header.tm = 5, 20
    m.feedBack.cartesian.pos.x, m.feedBack.cartesian.pos.y, m.feedBack.cartesian.pos.z = 400.0, -25.5, 300.0
    o = m.feedBack.cartesian.orient
    o.u0, o.u1, o.u2, o.u3 = 0.0, 1.0, 0.0, 0.0
    m.motorState.state = egm_pb2.EgmMotorState.MOTORS_ON
    m.rapidExecState.state = egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
    fb = decode_feedback(m.SerializeToString())
    np.testing.assert_allclose(fb.pose_p, [0.4, -0.0255, 0.3])
    np.testing.assert_allclose(fb.pose_q, Q_DOWN)
    assert (fb.seq, fb.tm_ms, fb.motors_on, fb.rapid_running) == (5, 20, True, True)
    # our encoder writes the same fields
    again = egm_pb2.EgmRobot()
    again.ParseFromString(encode_feedback(5, 20, [0.4, -0.0255, 0.3], Q_DOWN))
    assert again.feedBack.cartesian.pos.y == pytest.approx(-25.5)
    # reference: m in, mm on the wire
    s = egm_pb2.EgmSensor()
    s.ParseFromString(encode_reference(3, 9, [0.1, 0.2, 0.3], Q_DOWN))
    assert (s.planned.cartesian.pos.x, s.planned.cartesian.pos.z) == (pytest.approx(100.0), pytest.approx(300.0))
    assert s.header.mtype == egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    np.testing.assert_allclose(decode_reference(s.SerializeToString()).pose_p, [0.1, 0.2, 0.3])


def test_malformed_feedback_is_rejected_with_a_reason():
    with pytest.raises(ValueError, match="malformed|no header"):
        decode_feedback(b"\xff\xff\xff\xff\x01")
    m = egm_pb2.EgmRobot()
    m.header.seqno = 1
    with pytest.raises(ValueError, match="cartesian"):
        decode_feedback(m.SerializeToString())
    with pytest.raises(ValueError, match="unit norm"):
        decode_feedback(encode_feedback(1, 1, [0, 0, 0], [1.0, 1.0, 0, 0]))


def test_abb_robot_client_reads_the_fake_and_the_fake_reads_abb_robot_client():
    """Interop with the maintained client: the wire format is the real one."""
    egm = EGM(port=0)
    port = egm.socket.getsockname()[1]
    fake = FakeEGMController(port, (0.45, -0.05, 0.25), Q_DOWN)
    try:
        fake.advance(T)
        ok, st = egm.receive_from_robot(timeout=1.0)
        assert ok and st.motors_on and st.rapid_running
        np.testing.assert_allclose(st.cartesian[0], [450.0, -50.0, 250.0])  # mm on the wire
        np.testing.assert_allclose(st.cartesian[1], Q_DOWN)
        assert egm.send_to_robot_cart(np.array([455.0, -50.0, 250.0]), Q_DOWN)
        fake.rx.wait(1)
        fake.advance(T)
        np.testing.assert_allclose(fake.ref_p, [0.455, -0.05, 0.25])
    finally:
        fake.close()
        egm.close()


def test_commands_are_refused_before_feedback_and_followed_after(pair):
    fake, drv = pair()
    assert not drv.command(np.array([0.4, 0.1, 0.3]), Q_DOWN)  # no robot heard yet
    step(fake, drv)
    st = drv.read()
    np.testing.assert_allclose(st.pose_p, [0.4, 0.1, 0.3])
    assert st.running and st.seq == 1 and st.stamp == pytest.approx(T, abs=1e-3)
    target = np.array([0.401, 0.1, 0.299])
    assert drv.command(target, Q_DOWN)
    step(fake, drv, 2)
    np.testing.assert_allclose(fake.ref_p, target)
    np.testing.assert_allclose(drv.read().pose_p, target, atol=1e-9)
    assert not drv.command(np.array([np.nan, 0, 0]), Q_DOWN)  # never sends NaN


def test_sequence_accounting(pair):
    fake, drv = pair()
    step(fake, drv, 2)
    assert drv.read().seq == 2 and drv.counters.lost == 0  # newest wins, nothing lost
    fake.out.one_shot["drop"] = 3
    step(fake, drv, 4)
    assert drv.read().seq == 6 and drv.counters.lost == 3
    fake.out.one_shot["duplicate"] = 1
    step(fake, drv)
    assert drv.read().seq == 7 and drv.counters.duplicate == 1
    fake.out.one_shot["reorder"] = 1
    step(fake, drv, 2)
    assert drv.read().seq == 9 and drv.counters.out_of_order == 1
    fake.out.one_shot["corrupt"] = 1
    step(fake, drv)
    assert drv.read() is None and drv.counters.corrupt == 1


def test_frozen_sequence_is_stale_feedback(pair):
    fake, drv = pair()
    step(fake, drv)
    assert drv.read() is not None
    fake.freeze_seq = True
    step(fake, drv, 3)
    assert drv.read() is None
    assert drv.counters.duplicate == 3


def test_robot_clock_not_advancing_counts_stale(pair):
    fake, drv = pair()
    # a controller glitch: a new seqno but the same robot time stamp
    fake.sock.sendto(encode_feedback(1, 100, [0.4, 0.1, 0.3], Q_DOWN), fake.target)
    fake.sock.sendto(encode_feedback(2, 100, [0.4, 0.1, 0.3], Q_DOWN), fake.target)
    drv.wait_datagrams(2)
    assert drv.read().seq == 1
    assert drv.counters.extra["stale"] == 1


def test_not_running_is_reported_and_commands_refused(pair):
    fake, drv = pair()
    step(fake, drv)
    drv.read()
    fake.rapid_running = False
    step(fake, drv)
    st = drv.read()
    assert not st.running
    assert not drv.command(st.pose_p, st.pose_q)
    fake.rapid_running, fake.motors_on = True, False
    step(fake, drv)
    assert not drv.read().running


def test_stop_holds_the_last_reference_and_refuses_motion(pair):
    fake, drv = pair()
    step(fake, drv)
    drv.read()
    assert drv.command(np.array([0.402, 0.1, 0.3]), Q_DOWN)
    step(fake, drv)
    drv.read()
    drv.stop()
    step(fake, drv, 3)
    p_stop = fake.pose[0]
    assert not drv.command(np.array([0.41, 0.1, 0.3]), Q_DOWN)
    step(fake, drv, 5)
    np.testing.assert_allclose(fake.pose[0], p_stop)
    np.testing.assert_allclose(fake.ref_p, [0.402, 0.1, 0.3], atol=1e-12)  # the last reference is held

"""ATI Net F/T RDT client against the loopback fake sensor (real wire format on 127.0.0.1)."""

import numpy as np
import pytest

from cupjax.hw.netft import (
    NetFT,
    TareRefused,
    pack_record,
    pack_request,
    unpack_records,
    unpack_request,
)
from cupjax.hw.testing import FakeNetFT

T = 1.0 / 250.0


@pytest.fixture
def pair():
    made = []

    def make(fake_kw=None, **kw):
        fake = FakeNetFT(rate_hz=250.0, **(fake_kw or {}))
        host, port = fake.address
        drv = NetFT(host, port, bind_host="127.0.0.1", **kw)
        drv.start()
        assert fake.rx.wait(1) == 1
        made.append((fake, drv))
        return fake, drv

    yield make
    for fake, drv in made:
        drv.close()
        fake.close()


def step(fake, drv, n=1):
    """Advance the fake n periods and wait until the driver holds what was sent."""
    base = len(drv._rx.items)
    sent = sum(fake.advance(T) for _ in range(n))
    drv.wait_datagrams(base + sent)
    return sent


def test_request_bytes_match_the_manual():
    # header 0x1234, command 2 (start real-time), count 0, big-endian
    assert pack_request(2, 0) == bytes([0x12, 0x34, 0x00, 0x02, 0, 0, 0, 0])
    assert pack_request(0x42, 7) == bytes([0x12, 0x34, 0x00, 0x42, 0, 0, 0, 7])
    assert unpack_request(pack_request(3, 123456)) == (3, 123456)
    with pytest.raises(ValueError, match="header"):
        unpack_request(bytes([0x43, 0x21, 0, 2, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="8 bytes"):
        unpack_request(b"\x12\x34\x00")


def test_record_layout_is_big_endian_uint32_x3_int32_x6():
    counts = [1, -2, 3_000_000, -4, 5, -(2**31)]
    b = pack_record(7, 8, 0x80000001, counts)
    assert len(b) == 36
    manual = (7).to_bytes(4, "big") + (8).to_bytes(4, "big") + (0x80000001).to_bytes(4, "big")
    manual += b"".join(int(c).to_bytes(4, "big", signed=True) for c in counts)
    assert b == manual
    (r,) = unpack_records(manual)
    assert (r.rdt_sequence, r.ft_sequence, r.status, r.counts) == (7, 8, 0x80000001, tuple(counts))
    assert len(unpack_records(manual * 3)) == 3  # buffered mode packs several records
    for bad in (b"", manual[:35], manual + b"\x00"):
        with pytest.raises(ValueError, match="multiple of 36"):
            unpack_records(bad)


def test_counts_convert_with_the_configured_calibration(pair):
    cpf, cpt = 1_000_000.0, 1_000_000.0 / 4  # different force / torque scales
    fake, drv = pair({"counts_per_force": cpf, "counts_per_torque": cpt},
                     counts_per_force=cpf, counts_per_torque=cpt)
    w = np.array([1.5, -2.25, 10.0, 0.125, -0.5, 0.03])
    fake.wrench = w
    step(fake, drv)
    s = drv.read()
    # independent decode of the wire counts: round(w * scale) / scale
    expect = np.concatenate([np.rint(w[:3] * cpf) / cpf, np.rint(w[3:] * cpt) / cpt])
    np.testing.assert_allclose(s.wrench, expect, atol=1e-12)
    assert s.status == 0 and not s.saturated and s.seq == 1
    assert drv.read() is None  # nothing new


def test_newest_record_wins_and_losses_duplicates_reorders_corruption_are_counted(pair):
    fake, drv = pair()
    step(fake, drv, 3)
    assert drv.read().seq == 3  # newest of three, nothing counted lost
    assert drv.counters.received == 3 and drv.counters.lost == 0
    fake.out.one_shot["drop"] = 2
    step(fake, drv, 3)  # seq 4, 5 dropped, 6 arrives
    assert drv.read().seq == 6
    assert drv.counters.lost == 2
    fake.out.one_shot["duplicate"] = 1
    step(fake, drv, 1)
    assert drv.read().seq == 7
    assert drv.counters.duplicate == 1
    fake.out.one_shot["reorder"] = 1  # 8 held back, sent after 9
    step(fake, drv, 2)
    assert drv.read().seq == 9
    assert drv.counters.out_of_order == 1 and drv.counters.lost == 3  # the late one also counts as lost
    fake.out.one_shot["corrupt"] = 1
    step(fake, drv, 1)
    assert drv.read() is None and drv.counters.corrupt == 1
    step(fake, drv, 1)
    assert drv.read().seq == 11 and drv.counters.lost == 4


def test_delayed_records_arrive_late_and_count_as_out_of_order(pair):
    fake, drv = pair()
    step(fake, drv)
    drv.read()
    fake.out.one_shot["delay"] = 1
    fake.out.one_shot_delay_s = 2.5 * T
    step(fake, drv, 2)  # seq 2 delayed, seq 3 on time
    assert drv.read().seq == 3
    step(fake, drv, 2)  # the delayed seq 2 comes out now, behind 3
    assert drv.read().seq == 5
    assert drv.counters.out_of_order == 1


def test_sequence_wraps_around_without_false_alarms(pair):
    fake, drv = pair()
    fake.rdt_seq = 2**32 - 3
    step(fake, drv)
    drv.read()
    step(fake, drv, 4)
    s = drv.read()
    assert s.seq == 2  # wrapped: ..., 2**32-1, 0, 1, 2
    assert drv.counters.out_of_order == 0 and drv.counters.lost == 0 and drv.counters.duplicate == 0


def test_status_and_saturation_are_honoured(pair):
    fake, drv = pair({"saturation_bit": 0x00010000}, saturation_status_mask=0x00010000,
                     rated_force_n=40.0, rated_torque_nm=2.0)
    fake.status = 0x4
    step(fake, drv)
    s = drv.read()
    assert s.status == 0x4 and not s.saturated
    fake.status = 0
    fake.saturate = True
    step(fake, drv)
    s = drv.read()
    assert s.saturated and s.status & 0x00010000
    fake.saturate = False
    fake.wrench = np.array([0, 0, 45.0, 0, 0, 0])  # beyond the 40 N rated range, status clean
    step(fake, drv)
    s = drv.read()
    assert s.saturated and s.status == 0


def test_sensor_to_flange_transform_matches_hand_computation(pair):
    # sensor rotated +90° about flange z and offset 30 mm along flange z
    c = np.cos(np.pi / 4)
    q = np.array([c, 0, 0, c])
    p = np.array([0.0, 0.0, 0.03])
    fake, drv = pair(sensor_in_flange=(p, q))
    w_s = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    fake.wrench = w_s
    step(fake, drv)
    s = drv.read()
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    f = R @ w_s[:3]
    tau = R @ w_s[3:] + np.cross(p, f)
    np.testing.assert_allclose(s.wrench, np.concatenate([f, tau]), atol=1e-6)


def test_tare_removes_the_bias_and_refuses_in_contact(pair):
    fake, drv = pair()
    # the offset is set before the stream starts: a datagram of the default zero wrench still in
    # flight would otherwise enter the tare's average (the sensor's free-space reading is constant)
    fake.wrench = np.array([0.8, -0.3, 1.2, 0.01, 0.02, -0.03])  # free-space offset
    fake.start_thread()
    try:
        drv.tare(samples=5, timeout=2.0)
        fake.wrench = fake.wrench + np.array([0, 0, 2.0, 0, 0, 0])
        import time

        t_end = time.monotonic() + 2.0
        s = None
        while time.monotonic() < t_end:
            drv.wait_datagrams(len(drv._rx.items) + 1, 0.1)
            s = drv.read() or s
            if s is not None and abs(s.wrench[2] - 2.0) < 1e-5:
                break
        np.testing.assert_allclose(s.wrench, [0, 0, 2.0, 0, 0, 0], atol=1e-5)
        fake.wrench = np.array([0, 0, 12.0, 0, 0, 0])  # pressed on something
        with pytest.raises(TareRefused, match="contact"):
            drv.tare(samples=5, timeout=2.0)
    finally:
        fake.stop_thread()


def test_tare_refuses_without_samples(pair):
    fake, drv = pair()
    with pytest.raises(TareRefused, match="samples arrived"):
        drv.tare(samples=3, timeout=0.05)


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="counts_per_force"):
        NetFT("127.0.0.1", counts_per_force=0)
    with pytest.raises(ValueError, match="counts_per_torque"):
        NetFT("127.0.0.1", counts_per_torque=np.nan)
    with pytest.raises(ValueError, match="unit norm"):
        NetFT("127.0.0.1", sensor_in_flange=(np.zeros(3), np.array([1.0, 1.0, 0, 0])))
    with pytest.raises(ValueError, match="rated"):
        NetFT("127.0.0.1", rated_force_n=-1.0)


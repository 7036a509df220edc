"""What a base install (no extras) can do: the EGM wire codec needs no protobuf runtime, the
default ``cupjax run`` (loopback fakes) works without the hardware packages, and ``cupjax
bench`` names the ``reference`` extra in one line, before any timing, when CVXOPT is missing."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cupjax.hw import egm_wire as W
from cupjax.hw.egm import decode_feedback, decode_reference, encode_feedback, encode_reference

REPO = Path(__file__).resolve().parents[1]


def _without(modules: list[str], code: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter in which ``modules`` cannot be imported."""
    block = "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in modules)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    return subprocess.run([sys.executable, "-c", block + code], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_feedback_and_reference_round_trip():
    p, q = np.array([0.45, -0.05, 0.25]), np.array([0.0, 1.0, 0.0, 0.0])
    fb = decode_feedback(encode_feedback(7, 1234, p, q, motors_on=False, rapid_running=True))
    assert (fb.seq, fb.tm_ms, fb.motors_on, fb.rapid_running) == (7, 1234, False, True)
    np.testing.assert_allclose(fb.pose_p, p, atol=1e-15)
    np.testing.assert_allclose(fb.pose_q, q)
    ref = decode_reference(encode_reference(2**32 + 5, 9, p, q))  # the uint32 counters wrap
    assert (ref.seq, ref.tm_ms) == (5, 9)
    np.testing.assert_allclose(ref.pose_p, p, atol=1e-15)


def test_unknown_fields_are_skipped_and_bad_bytes_refused():
    body = W.encode_robot(1, 2, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))
    # utilizationRate (field 10, double) and moveIndex (11, uint32): present on real controllers
    extra = bytes([10 << 3 | 1]) + struct.pack("<d", 42.0) + bytes([11 << 3 | 0, 0x96, 0x01])
    assert W.decode_robot(body + extra)[:4] == W.decode_robot(body)[:4]
    for bad in (b"\xff\xff\xff\xff\x01", body[:-3], bytes([2 << 3 | 2, 5]) + b"\x00"):
        with pytest.raises(ValueError):
            decode_feedback(bad)
    with pytest.raises(ValueError, match="cartesian"):
        decode_feedback(W._msg(1, W._header(1, 0, W.MSGTYPE_DATA)))  # header only
    with pytest.raises(ValueError, match="planned.cartesian"):
        decode_reference(W._msg(1, W._header(1, 0, W.MSGTYPE_CORRECTION)))


def test_bytes_match_abb_robot_clients_compiled_schema():
    pb = pytest.importorskip("abb_robot_client._egm_protobuf.egm_pb2")
    m = pb.EgmRobot()
    m.header.seqno, m.header.tm, m.header.mtype = 5, 7, pb.EgmHeader.MSGTYPE_DATA
    c = m.feedBack.cartesian
    c.pos.x, c.pos.y, c.pos.z = 450.0, -50.0, 250.0
    c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3 = 0.0, 1.0, 0.0, 0.0
    m.motorState.state = pb.EgmMotorState.MOTORS_ON
    m.rapidExecState.state = pb.EgmRapidCtrlExecState.RAPID_STOPPED
    ours = encode_feedback(5, 7, [0.45, -0.05, 0.25], [0.0, 1.0, 0.0, 0.0], motors_on=True, rapid_running=False)
    assert ours == m.SerializeToString()
    s = pb.EgmSensor()
    s.ParseFromString(encode_reference(3, 4, [0.1, 0.2, 0.3], [1.0, 0.0, 0.0, 0.0]))
    assert (s.header.seqno, s.header.mtype) == (3, pb.EgmHeader.MSGTYPE_CORRECTION)
    assert (s.planned.cartesian.pos.x, s.planned.cartesian.pos.z) == pytest.approx((100.0, 300.0))


def test_default_run_needs_no_hardware_package():
    code = ("import json\nfrom cupjax.cli import main\n"
            "main(['run', '--cycles', '50', '--json'])\n"  # the default: real-time loopback fakes
            "rc2 = main(['run', '--cycles', '50', '--fake-clock', 'sim', '--json'])\n"  # lock-step: deterministic
            "sys.exit(rc2)")
    p = _without(["abb_robot_client"], code)
    assert p.returncode == 0, p.stderr[-2000:]
    dec, text, docs = json.JSONDecoder(), p.stdout.strip(), []
    while text:  # two JSON documents, one per run
        doc, end = dec.raw_decode(text)
        docs.append(doc)
        text = text[end:].strip()
    first, second = docs
    assert first["final_state"] in ("RUNNING", "HOLD", "BACKOFF", "STOP")  # it ran (timing depends on the load)
    assert second["final_state"] == "RUNNING" and second["counters_run"]["robot"]["received"] >= 45


def test_bench_names_the_reference_extra_before_timing():
    p = _without(["cvxopt"], "from cupjax.cli import main\nsys.exit(main(['bench', '--steps', '1']))")
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if "warp" not in ln]
    assert lines == ["cupjax bench: the numpy + CVXOPT reference needs the optional package 'cvxopt': "
                     "pip install 'cupjax[reference]' (or pass --skip-reference)"]
    assert p.stdout == ""  # nothing was timed

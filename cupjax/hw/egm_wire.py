"""The EGM wire format's subset cupjax speaks, in plain Python (no protobuf runtime).

ABB's Externally Guided Motion exchanges protocol-buffer (proto2) messages of the schema
``abb.egm`` (``egm.proto``, shipped with RobotWare and compiled in ``abb_robot_client``).
cupjax needs four of them: the robot's feedback (``EgmRobot``: header, cartesian pose,
motor and RAPID states) and the sensor's pose reference (``EgmSensor``: header, planned
cartesian pose).  This module writes and reads exactly those fields with the protobuf wire
rules (varints, 64-bit doubles, length-delimited sub-messages; unknown fields skipped), so
the driver and the loopback fakes run on a base install; ``tests/test_hw_egm.py`` checks the
bytes against the compiled schema of ``abb_robot_client`` (the ``hw`` extra) when installed.

Field numbers (``egm.proto``):

* ``EgmHeader``: seqno = 1 (uint32), tm = 2 (uint32, ms), mtype = 3 (enum: DATA = 2, CORRECTION = 3);
* ``EgmRobot``: header = 1, feedBack = 2 (``EgmFeedBack``: cartesian = 2), motorState = 4
  (state = 1: ON = 1, OFF = 2), rapidExecState = 8 (state = 1: STOPPED = 1, RUNNING = 2);
* ``EgmSensor``: header = 1, planned = 2 (``EgmPlanned``: cartesian = 2);
* ``EgmPose``: pos = 1 (``EgmCartesian`` x, y, z = 1, 2, 3, double, mm), orient = 2
  (``EgmQuaternion`` u0..u3 = 1..4, double, w-first).
"""

from __future__ import annotations

import struct

__all__ = ["MSGTYPE_DATA", "MSGTYPE_CORRECTION", "MOTORS_ON", "MOTORS_OFF", "RAPID_STOPPED", "RAPID_RUNNING",
           "encode_robot", "decode_robot", "encode_sensor", "decode_sensor", "WireError"]

MSGTYPE_DATA, MSGTYPE_CORRECTION = 2, 3
MOTORS_ON, MOTORS_OFF = 1, 2
RAPID_STOPPED, RAPID_RUNNING = 1, 2

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5


class WireError(ValueError):
    """A datagram that is not a well-formed message of the expected type."""


# ----------------------------------------------------------------------------- writing
def _varint(v: int) -> bytes:
    v = int(v)
    if v < 0:
        v += 1 << 64  # proto2 int encoding of negative enums/ints: ten bytes
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint((field << 3) | wire)


def _uint(field: int, v: int) -> bytes:
    return _key(field, _VARINT) + _varint(v)


def _double(field: int, v: float) -> bytes:
    return _key(field, _I64) + struct.pack("<d", float(v))


def _msg(field: int, body: bytes) -> bytes:
    return _key(field, _LEN) + _varint(len(body)) + body


def _header(seq: int, tm_ms: int, mtype: int) -> bytes:
    return _uint(1, int(seq) & 0xFFFFFFFF) + _uint(2, int(tm_ms) & 0xFFFFFFFF) + _uint(3, mtype)


def _pose(pos_mm, quat_wxyz) -> bytes:
    pos = b"".join(_double(i + 1, v) for i, v in enumerate(pos_mm))
    orient = b"".join(_double(i + 1, v) for i, v in enumerate(quat_wxyz))
    return _msg(1, pos) + _msg(2, orient)


def encode_robot(seq: int, tm_ms: int, pos_mm, quat_wxyz, motors: int = MOTORS_ON,
                 rapid: int = RAPID_RUNNING) -> bytes:
    """``EgmRobot`` bytes: header (DATA), feedBack.cartesian (mm, w-first), motor and RAPID states."""
    return (_msg(1, _header(seq, tm_ms, MSGTYPE_DATA)) + _msg(2, _msg(2, _pose(pos_mm, quat_wxyz)))
            + _msg(4, _uint(1, motors)) + _msg(8, _uint(1, rapid)))


def encode_sensor(seq: int, tm_ms: int, pos_mm, quat_wxyz) -> bytes:
    """``EgmSensor`` bytes: header (CORRECTION) and planned.cartesian (mm, w-first)."""
    return _msg(1, _header(seq, tm_ms, MSGTYPE_CORRECTION)) + _msg(2, _msg(2, _pose(pos_mm, quat_wxyz)))


# ----------------------------------------------------------------------------- reading
def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    v, shift = 0, 0
    while True:
        if i >= len(buf):
            raise WireError("truncated varint")
        b = buf[i]
        i += 1
        v |= (b & 0x7F) << shift
        if not b & 0x80:
            return v, i
        shift += 7
        if shift > 63:
            raise WireError("varint longer than 10 bytes")


def _fields(buf: bytes) -> dict[int, list]:
    """Field number → values in order (int for varints, bytes for fixed and length-delimited)."""
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = _read_varint(buf, i)
        field, wire = key >> 3, key & 7
        if field == 0:
            raise WireError("field number 0")
        if wire == _VARINT:
            v, i = _read_varint(buf, i)
        elif wire == _I64:
            v, i = buf[i:i + 8], i + 8
        elif wire == _I32:
            v, i = buf[i:i + 4], i + 4
        elif wire == _LEN:
            n, i = _read_varint(buf, i)
            v, i = buf[i:i + n], i + n
        else:
            raise WireError(f"unsupported wire type {wire}")
        if i > len(buf):
            raise WireError("truncated field")
        out.setdefault(field, []).append(v)
    return out


def _last(fields: dict, field: int, kind: type, what: str):
    if field not in fields:
        raise WireError(f"no {what}")
    v = fields[field][-1]  # proto rule: the last occurrence of a scalar wins
    if not isinstance(v, kind):
        raise WireError(f"{what} has the wrong wire type")
    return v


def _sub(fields: dict, field: int, what: str) -> dict:
    """A sub-message: proto merges repeated occurrences, i.e. their concatenation."""
    if field not in fields:
        raise WireError(f"no {what}")
    parts = fields[field]
    if not all(isinstance(p, bytes) for p in parts):
        raise WireError(f"{what} has the wrong wire type")
    return _fields(b"".join(parts))


def _doubles(fields: dict, n: int, what: str) -> tuple[float, ...]:
    vals = []
    for f in range(1, n + 1):
        b = _last(fields, f, bytes, f"{what}[{f}]")
        if len(b) != 8:
            raise WireError(f"{what}[{f}] is not a double")
        vals.append(struct.unpack("<d", b)[0])
    return tuple(vals)


def _read_pose(fields: dict, what: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    return (_doubles(_sub(fields, 1, f"{what}.pos"), 3, f"{what}.pos"),
            _doubles(_sub(fields, 2, f"{what}.orient"), 4, f"{what}.orient"))


def _read_header(fields: dict) -> tuple[int, int]:
    h = _sub(fields, 1, "header")
    seq = _last(h, 1, int, "header.seqno")
    tm = _last(h, 2, int, "header.tm") if 2 in h else 0
    return seq & 0xFFFFFFFF, tm & 0xFFFFFFFF


def _state(fields: dict, field: int) -> int:
    if field not in fields:
        return 0
    s = _sub(fields, field, "state")
    return int(_last(s, 1, int, "state")) if 1 in s else 0


def decode_robot(buf: bytes):
    """``EgmRobot`` bytes → (seq, tm_ms, pos_mm (3,), quat_wxyz (4,), motor state, RAPID state);
    :class:`WireError` if malformed or without header.seqno and feedBack.cartesian."""
    f = _fields(bytes(buf))
    seq, tm = _read_header(f)
    pos, quat = _read_pose(_sub(_sub(f, 2, "feedBack.cartesian pose"), 2, "feedBack.cartesian pose"), "feedBack.cartesian")
    return seq, tm, pos, quat, _state(f, 4), _state(f, 8)


def decode_sensor(buf: bytes):
    """``EgmSensor`` bytes → (seq, tm_ms, pos_mm (3,), quat_wxyz (4,)); :class:`WireError` if
    malformed or without planned.cartesian."""
    f = _fields(bytes(buf))
    seq, tm = _read_header(f) if 1 in f else (0, 0)
    pos, quat = _read_pose(_sub(_sub(f, 2, "planned.cartesian reference"), 2, "planned.cartesian reference"),
                           "planned.cartesian")
    return seq, tm, pos, quat

"""Types shared by every shell (sim, hw, experiments): the samples and the small protocols
the host-side loop talks to, and the policy interface (:class:`PolicyOutput`, :data:`Policy`).
They sit below all shells, so the simulated plant and the hardware drivers implement them
without importing each other.

The loop does not know whether it drives the simulated plant (``cupjax.sim``),
loopback fakes, or real hardware (ABB EGM, ATI Net F/T): each implements these.
Everything crossing these protocols is SI (m, rad, N, N·m, s); unit conversions
(mm, N·mm, counts) happen inside the drivers, nowhere else.

Frames:
* ``RobotState.pose``: the flange (hand) frame in the world frame.
* ``WrenchSample.wrench``: ``(f, τ)`` that the tool (cup) exerts **on the flange**,
  at the flange origin, in flange axes, tool gravity compensated and bias
  removed.  For a massless cup in equilibrium this is the wrench the object exerts
  on the cup tip carried to the flange (see ``docs/conventions.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class RobotState:
    """Robot feedback.

    pose_p: flange position in world (m), shape (3,).
    pose_q: flange orientation, w-first unit quaternion, shape (4,).
    stamp: the robot's own timestamp of the sample (s).
    seq: the robot's sequence number (monotonic; used to detect stale/out-of-order).
    running: motors on and the motion program accepting references.
    """

    pose_p: np.ndarray
    pose_q: np.ndarray
    stamp: float
    seq: int
    running: bool = True


@dataclass(frozen=True)
class WrenchSample:
    """Wrist force–torque sample.

    wrench: (fx, fy, fz, tx, ty, tz) in N and N·m, flange frame (see module doc).
    stamp: sensor timestamp (s).
    seq: sensor sequence number.
    status: raw status word; 0 means healthy.
    saturated: True if any gauge is saturated (the reading is then not trustworthy).
    """

    wrench: np.ndarray
    stamp: float
    seq: int
    status: int = 0
    saturated: bool = False


@dataclass(frozen=True)
class VacuumSample:
    """Vacuum (seal) sensor: gauge pressure below ambient (Pa) and a sealed flag."""

    pressure_pa: float
    sealed: bool
    stamp: float = 0.0


@runtime_checkable
class Robot(Protocol):
    """A position-commanded robot streaming flange poses."""

    def read(self) -> RobotState | None:
        """Newest feedback, or None if nothing new arrived since the last call."""

    def command(self, pose_p: np.ndarray, pose_q: np.ndarray) -> bool:
        """Send a flange pose reference (m, w-first quaternion). False if refused."""

    def stop(self) -> None:
        """Hold the current pose and stop accepting motion."""


@runtime_checkable
class WrenchSensor(Protocol):
    def read(self) -> WrenchSample | None:
        """Newest sample, or None if nothing new arrived since the last call."""

    def tare(self) -> None:
        """Software bias: make the current reading the zero."""


@runtime_checkable
class VacuumSensor(Protocol):
    def read(self) -> VacuumSample | None:
        """Newest vacuum reading, or None if unavailable."""


@dataclass
class LinkCounters:
    """Packet accounting common to every driver."""

    received: int = 0
    lost: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    corrupt: int = 0
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PolicyOutput:
    """A policy's answer for one cycle.

    pose_p: commanded flange position in world (m), (3,).
    pose_q: commanded flange orientation, w-first unit quaternion, (4,).
    ok: False when the step failed (infeasible / unconverged QP): never sent.
    mode: free-form label (logged in the summary counts).
    info: anything else; an integer ``info["compiles"]`` is treated as a compile counter.
    """

    pose_p: np.ndarray
    pose_q: np.ndarray
    ok: bool = True
    mode: str = ""
    info: dict = field(default_factory=dict)


Policy = Callable[[RobotState, "WrenchSample | None", "VacuumSample | None", float], PolicyOutput]


class Plant(Protocol):
    """Anything that advances its own time (simulated plant, lock-step loopback rig)."""

    def advance(self, dt: float) -> None: ...

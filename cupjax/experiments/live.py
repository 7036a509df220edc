"""The jitted tilt controller as the host loop's policy, on any robot / sensor pairing.

This is the hardware-side wiring of the main job (``cupjax tilt`` runs the same step on
the MuJoCo plant at the scenario's 10 Hz): :func:`tilt_config` turns loop-rate options
into a :class:`cupjax.experiments.config.TiltConfig` (the plan advances one controller step per
loop cycle, so a tilt rate in deg/s becomes ``rate_deg = rate / rate_hz`` deg per step),
and :func:`make_tilt_policy` builds the controller for the nominal task
(:func:`cupjax.experiments.config.make_controller`: the scenario's block and cup position, the
shipped cup dataset, the estimator and QP backend) and wraps it in
:class:`cupjax.experiments.config.ControllerPolicy` (compiled once, before the loop starts),
from the first robot pose and wrench sample the drivers deliver.

The robot and sensor must already be in the **task frame** (wrap a hardware robot in
:class:`cupjax.hw.frames.TaskFrameRobot`) and the wrench sensor biased in free space:
the cup starts pressed on the block, so a tare now would zero the preload.

After the plan's last step the controller keeps commanding the goal (the plan angle is
clamped to its last value), so a run may be longer than the tilt.  Run the loop with
``LoopConfig(slew_limit=True)``: one quasi-static step may ask for millimetres of
motion (the first one re-centres the cup compression), more than one 2–4 ms cycle allows.
"""

from __future__ import annotations

import time

import numpy as np

from cupjax.experiments.config import (
    ControllerPolicy,
    TiltConfig,
    make_controller,
    make_scenario,
)

__all__ = ["tilt_config", "make_tilt_policy", "first_samples", "flush_links"]


def tilt_config(*, rate_hz: float, goal_deg: float = 60.0, tilt_rate_deg_s: float = 5.0, block: str = "wood",
                contact: int = 0, estimator: str = "energy", backend: str = "boxosqp", finger: str = "cup",
                dataset: str | None = None, k: int = 20, cup_coords: str = "physical", seed: int = 0,
                plant_cup: str | None = None, stiffness_from: str | None = None):
    """A :class:`~cupjax.experiments.config.TiltConfig` for a loop at ``rate_hz`` (Hz) tilting at
    ``tilt_rate_deg_s`` (deg/s) to ``goal_deg`` (deg); ``plant_cup`` (the simulated plant's cup
    law and the collection the controller learns from) and ``stiffness_from`` None: TiltConfig's
    defaults.  ValueError for bad values."""

    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive (Hz), got {rate_hz}")
    if not (np.isfinite(tilt_rate_deg_s) and tilt_rate_deg_s > 0):
        raise ValueError(f"--tilt-rate-deg-s must be positive (deg/s), got {tilt_rate_deg_s}")
    if not (np.isfinite(goal_deg) and 0 < goal_deg < 90):
        raise ValueError(f"--goal-deg = {goal_deg} is outside (0, 90) deg")
    return TiltConfig(block=block, contact=int(contact), goal_deg=float(goal_deg),
                      rate_deg=float(tilt_rate_deg_s) / float(rate_hz), estimator=estimator, backend=backend,
                      finger=finger, dataset=dataset, k=int(k), cup_coords=cup_coords, seed=int(seed), plant_cup=plant_cup,
                      **({} if stiffness_from is None else {"stiffness_from": stiffness_from}))


def first_samples(robot, sensor, vacuum=None, *, plant=None, period: float = 0.004, timeout_s: float = 5.0):
    """The first robot state and wrench sample (waiting up to ``timeout_s`` s of real time;
    a lock-step ``plant`` is advanced by ``period`` s meanwhile).  RuntimeError naming what
    did not arrive."""
    t_end = time.monotonic() + timeout_s
    r = w = None
    while time.monotonic() < t_end:
        r = robot.read() or r
        w = (sensor.read() if sensor is not None else None) or w
        if r is not None and (w is not None or sensor is None):
            return r, w, (vacuum.read() if vacuum is not None else None)
        if plant is not None:
            plant.advance(period)
        else:
            time.sleep(0.001)
    missing = " and ".join(n for n, x in (("robot feedback", r), ("a wrench sample", w)) if x is None)
    raise RuntimeError(f"no {missing} within {timeout_s} s: cannot initialise the tilt controller")


def flush_links(robot, sensor=None, seconds: float = 0.1) -> None:
    """Read both links for ``seconds`` (s, real time) and drop the samples: after a long
    pause (the controller compiling) the sockets hold seconds-old datagrams, and the
    first reads would count the jump to the newest ones as losses inside the loop."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        robot.read()
        if sensor is not None:
            sensor.read()
        time.sleep(0.001)


def make_tilt_policy(cfg, robot, sensor, vacuum=None, *, plant=None, period: float = 0.004, cup=None,
                     timeout_s: float = 5.0):
    """The tilt controller for ``cfg`` as a loop policy (a compiled
    :class:`~cupjax.experiments.config.ControllerPolicy`, parameters baked in:
    :func:`cupjax.core.controller.specialize`), initialised from the first samples of
    ``robot`` / ``sensor`` / ``vacuum`` (task frame, SI).  ``cup``: a fitted cup model
    (default: :func:`cupjax.experiments.config.load_cup_model` on ``cfg.dataset``, the shipped one)."""

    if sensor is None:
        raise ValueError("--policy tilt needs a wrench sensor (the estimator is force based): not --sensor none")
    params = make_controller(cfg, make_scenario(cfg), cup=cup)
    r0, w0, v0 = first_samples(robot, sensor, vacuum, plant=plant, period=period, timeout_s=timeout_s)
    return ControllerPolicy(params, r0, w0, v0, specialize=True)

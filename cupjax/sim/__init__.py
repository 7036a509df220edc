"""The simulated plant: the hardware stand-in the controller drives (``docs/plant.md``).

* :class:`Scenario` (``scene``) — immutable, validated experiment parameters: the nominal
  task (block, cup position, gripper length) and the errors the controller is not told
  (table offset, foam pad, mass/size scaling, friction, cup stiffness, sensor seed).
* :class:`MujocoPlant` (``plant``) — MuJoCo C engine behind the hardware protocols
  (``plant.robot``, ``plant.ft``, ``plant.vacuum``) with a simulated clock
  (``plant.advance(dt)``); ground truth only via ``plant.truth()``.
* :func:`mjx_rollout` (``mjx_plant``) — the same plant on MJX: pure, jit/vmap-able,
  differentiable in forward mode.
* ``cup_truth`` — the ground-truth nonlinear cup energy (never read by the controller).
* ``collect`` — self-supervised collection of a cup dataset (the shipped one: :func:`cupjax.paths.shipped_dataset`).

Usage (closed loop, from a host loop)::

    import numpy as np
    from cupjax.sim import Scenario, MujocoPlant, pivot_tilt_commands

    sc = Scenario.wood(contact=0, table_offset=+0.001)          # +1 mm table error
    plant = MujocoPlant(sc)                                      # settled, clock at 0
    state = plant.robot.read()                                   # RobotState (flange pose)
    w = plant.ft.read()                                          # WrenchSample (flange, N, N·m)
    for p, q in zip(*pivot_tilt_commands(sc, np.radians(60), 60)):   # or the controller's commands
        plant.robot.command(p, q)                                # flange target (m, wxyz)
        plant.advance(sc.control_dt)                             # 0.1 s = 100 physics steps
        vac = plant.vacuum.read()                                # VacuumSample (sealed?)
    print(np.degrees(plant.truth().tilt))                        # evaluation only

MJX (batched, differentiable)::

    from cupjax.sim import make_mjx_model, scenario_arrays, commands_from_poses, mjx_rollout
    model = make_mjx_model(sc)                      # once, outside jit
    traj = jax.jit(mjx_rollout)(model, scenario_arrays(sc), commands_from_poses(P, Q))
    traj.tilt                                       # (T,) rad at the end of each control period

Rates (defaults): physics 1 ms, control period 0.1 s, F/T sensor 1 kHz, robot feedback
250 Hz, hand lag τ = 10 ms with 0.5 m/s and 4 rad/s limits.
"""

from __future__ import annotations

from cupjax.sim.collect import CollectConfig, collect_dataset
from cupjax.sim.cup_truth import CupTruthParams
from cupjax.sim.mjx_plant import (
    Commands,
    Trajectory,
    commands_from_poses,
    make_mjx_model,
    mjx_rollout,
    scenario_arrays,
)
from cupjax.sim.plant import MujocoPlant, Truth
from cupjax.sim.scene import Scenario, build_mjcf, build_model, pivot_tilt_commands

__all__ = [
    "Scenario",
    "build_mjcf",
    "build_model",
    "pivot_tilt_commands",
    "CupTruthParams",
    "MujocoPlant",
    "Truth",
    "make_mjx_model",
    "scenario_arrays",
    "commands_from_poses",
    "mjx_rollout",
    "Commands",
    "Trajectory",
    "collect_dataset",
    "CollectConfig",
]

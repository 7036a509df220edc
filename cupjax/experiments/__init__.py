"""Experiments: shells that drive the core on the simulated plant, the hardware loop or
recordings (the closed-loop tilt, MJX rollouts, sweeps, sensitivities, calibration, the
open-loop baseline, replay of recorded runs, the numpy reference controller)."""

"""The scenario options shared by ``cupjax tilt`` and ``cupjax baseline`` (one definition)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from cupjax.core.task import load_task_file
from cupjax.experiments.config import TiltConfig
from cupjax.sim.scene import WOOD_CONTACT_X


@dataclass(frozen=True)
class ScenarioArgs:
    """A simulated block tilt: the block, the plan, and the plant errors the controller is not told."""

    block: Annotated[Literal["wood", "metal"], tyro.conf.arg(help="the paper's wooden cube (76.8 mm, 108 g) or metal block (54.5 × 62 × 50 mm, 0.978 kg)")] = "wood"
    task: Annotated[Path | None, tyro.conf.arg(help="paper task JSON (mm); selects block and cup position from it")] = None
    contact: Annotated[int, tyro.conf.arg(help="wooden-cube cup position preset: 0 = task_normal, 1..6 = task_normal_contact1..6")] = 0
    goal_deg: Annotated[float, tyro.conf.arg(help="final tilt angle (deg)")] = 60.0
    rate_deg: Annotated[float, tyro.conf.arg(help="planned tilt per control step (deg/step)")] = 1.0
    table_offset_mm: Annotated[float, tyro.conf.arg(help="true table height minus nominal, unknown to the controller (mm)")] = 0.0
    pad_mm: Annotated[float, tyro.conf.arg(help="compliant foam pad on the block's top face (mm thick)")] = 0.0
    mass_scale: Annotated[float, tyro.conf.arg(help="true block mass / nominal (–)")] = 1.0
    stiffness_scale: Annotated[float, tyro.conf.arg(help="true cup stiffness / nominal (–)")] = 1.0
    friction: Annotated[float | None, tyro.conf.arg(help="true block–table friction coefficient (–); default 1.0")] = None
    seed: Annotated[int, tyro.conf.arg(help="sensor-noise seed")] = 0
    dataset: Annotated[Path | None, tyro.conf.arg(help="cup dataset checkpoint (SI); default: the shipped data/cup_dataset")] = None
    k: Annotated[int, tyro.conf.arg(help="neighbours of the local cup model")] = 20
    ft_lowpass_hz: Annotated[float, tyro.conf.arg(help="wrist sensor's on-board low-pass filter cut-off (Hz; 0 = raw 1 kHz samples)")] = 10.0
    init_height: Annotated[Literal["off", "table", "pad", "observe"], tyro.conf.arg(help="how the controller handles table-height and pad errors: observe (default) = estimate the table height, the contact point's offset along the face normal, the block's horizontal offset across the pivot edge and the contact's compliance along the normal online (SI inside; the JSON's height_estimate_mm reports them in mm, mm, mm, mm/N) by recursive least squares while the block tilts; off = ignore them (the paper's method); table / pad = take the first wrench's height error (mm) once as a table height error (raise block and table) or as a pad on the top face (raise the contact point on the block)")] = "observe"
    height_prior_mm: Annotated[tuple[float, ...], tyro.conf.arg(help="height observer's prior std devs: table height δ (mm), contact offset ε along the face normal (mm), block offset ξ across the pivot edge (mm), contact compliance κ along the normal (mm/N); fewer values drop the last unknowns (two = δ, ε only)")] = (2.0, 4.0, 0.5, 0.5)
    seal: Annotated[Literal["auto", "box", "ring"], tyro.conf.arg(help="controller's seal limits: box = the paper's bounds (N, N·m), ring = Dex-Net ring with this cup's identified μ, V (N), r (m), κ (N); auto = box for wood, ring for metal")] = "auto"

    def config(self, **extra):
        """The :class:`cupjax.experiments.config.TiltConfig` of these options (+ verb-specific fields)."""

        block, contact = (self.block, self.contact) if self.task is None else preset_from_task(self.task)
        return TiltConfig(block=block, contact=contact, goal_deg=self.goal_deg, rate_deg=self.rate_deg,
                          table_offset_mm=self.table_offset_mm, pad_mm=self.pad_mm, mass_scale=self.mass_scale,
                          stiffness_scale=self.stiffness_scale, friction=self.friction, seed=self.seed,
                          dataset=str(self.dataset) if self.dataset else None, k=self.k,
                          ft_lowpass_hz=self.ft_lowpass_hz, seal=self.seal, init_height=self.init_height,
                          height_prior_mm=tuple(float(x) for x in self.height_prior_mm), **extra)


Scenario = Annotated[ScenarioArgs, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name="")]


def preset_from_task(path: Path) -> tuple[str, int]:
    """Map a paper task file onto the plant's presets (block and cup position)."""


    t = load_task_file(path).task
    if abs(float(t.mass) - 0.978) < 0.05:
        return "metal", 0
    x = float(np.asarray(t.oc_p)[0])
    i = int(np.argmin([abs(x - c) for c in WOOD_CONTACT_X]))
    if abs(WOOD_CONTACT_X[i] - x) > 1e-4:
        raise ValueError(f"task {path}: cup position x = {x * 1e3:.2f} mm matches no plant preset")
    return "wood", i

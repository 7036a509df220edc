"""The scenario options shared by ``cupjax tilt`` and ``cupjax baseline`` (one definition)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from cupjax.cli import options as O
from cupjax.core.task import load_task_file
from cupjax.experiments.config import TiltConfig
from cupjax.sim.scene import WOOD_CONTACT_X


@dataclass(frozen=True)
class ScenarioArgs:
    """A simulated block tilt: the block, the plan, and the plant errors the controller is not told."""

    block: O.Block = "wood"
    task: Annotated[Path | None, O.arg("task", "selects the block and the cup position from it (overrides --block, --contact)")] = None
    contact: O.Contact = 0
    goal_deg: O.GoalDeg = 60.0
    rate_deg: O.RateDeg = 1.0
    table_offset_mm: Annotated[float, O.arg("table-offset-mm")] = 0.0
    pad_mm: Annotated[float, O.arg("pad-mm")] = 0.0
    mass_scale: Annotated[float, O.arg("mass-scale")] = 1.0
    stiffness_scale: Annotated[float, O.arg("stiffness-scale")] = 1.0
    friction: Annotated[float | None, O.arg("friction", "default: nominal")] = None
    seed: Annotated[int, O.arg("seed", "of the sensor noise")] = 0
    plant_cup: O.PlantCup = None
    dataset: O.PlantDataset = None
    k: O.K = 20
    stiffness_from: O.StiffnessFrom = TiltConfig().stiffness_from
    ft_lowpass_hz: O.FtLowpassHz = 10.0
    init_height: O.InitHeight = "observe"
    height_prior_mm: O.HeightPriorMm = (2.0, 4.0, 0.5, 0.5)
    seal: Annotated[Literal["auto", "box", "ring", "paper"], tyro.conf.arg(help="controller's seal limits, identified from the kept and slipped samples of --seal-data (docs/seal.md): box = per-axis bounds (N, N·m), ring = Dex-Net ring μ, V (N), κ (N) at the catalogue lip radius; paper = the paper's published box; auto = box for wood, ring for metal")] = "auto"
    seal_data: Annotated[Path | None, tyro.conf.arg(help="collection (CupDataset checkpoint with its slips) the seal is identified from; default: --dataset if it records its slips, else the shipped data/analytic_seal_dataset")] = None

    def validate(self) -> None:
        """Physical ranges of the options (``OptionError``: one line, option, value, unit):
        the shared ones of :data:`cupjax.cli.options.RANGES`; prior std devs positive, 2–4
        values; --task, --dataset and --seal-data exist and are readable."""
        for concept in ("goal-deg", "rate-deg", "table-offset-mm", "pad-mm", "mass-scale", "stiffness-scale",
                        "contact", "k", "ft-lowpass-hz"):
            O.check(concept, getattr(self, concept.replace("-", "_")))
        if self.friction is not None:
            O.check("friction", self.friction)
        O.check_height_prior(self.height_prior_mm)
        if self.task is not None:
            O.check_path("--task", self.task, "a paper task JSON file", "file")
        if self.dataset is not None:
            O.check_path("--dataset", self.dataset, "a CupDataset checkpoint directory or cup_calibration.json")
        if self.seal_data is not None:
            O.check_path("--seal-data", self.seal_data, "a seal dataset: a CupDataset checkpoint directory with its slips")

    def config(self, **extra):
        """The :class:`cupjax.experiments.config.TiltConfig` of these options (+ verb-specific fields)."""

        block, contact = (self.block, self.contact) if self.task is None else preset_from_task(self.task)
        return TiltConfig(block=block, contact=contact, goal_deg=self.goal_deg, rate_deg=self.rate_deg,
                          table_offset_mm=self.table_offset_mm, pad_mm=self.pad_mm, mass_scale=self.mass_scale,
                          stiffness_scale=self.stiffness_scale, friction=self.friction, seed=self.seed,
                          dataset=str(self.dataset) if self.dataset else None, k=self.k,
                          stiffness_from=self.stiffness_from,
                          ft_lowpass_hz=self.ft_lowpass_hz, seal=self.seal, init_height=self.init_height,
                          seal_data=str(self.seal_data) if self.seal_data else None,
                          height_prior_mm=tuple(float(x) for x in self.height_prior_mm), plant_cup=self.plant_cup,
                          **extra)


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

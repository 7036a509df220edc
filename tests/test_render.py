"""Offscreen rendering of the plant and the tilt's video (``cupjax tilt --video``)."""

from __future__ import annotations

import numpy as np
import pytest

from cupjax.experiments.config import TiltConfig, make_scenario
from cupjax.sim.plant import MujocoPlant

render = pytest.importorskip("cupjax.sim.render")
try:
    render.check_video_support()
except render.VideoUnavailable as e:  # no EGL / ffmpeg on this machine
    pytest.skip(str(e), allow_module_level=True)

imageio = pytest.importorskip("imageio.v2")


def test_frames_show_the_scene_and_follow_the_hand(tmp_path):
    plant = MujocoPlant(make_scenario(TiltConfig()))
    with render.PlantRenderer(plant, 96, 64) as r:
        a = r.frame()
        assert a.shape == (64, 96, 3) and a.dtype == np.uint8
        assert a.std() > 5  # not a blank image: table, block, cup, gripper
        # lift the hand 3 cm (the cup leaves the block): the picture changes where the cup was
        plant.data.mocap_pos[0] += np.array([0.0, 0.0, 0.03])
        import mujoco

        mujoco.mj_forward(plant.model, plant.data)
        b = r.frame()
    assert np.mean(np.any(a != b, axis=-1)) > 0.005
    with pytest.raises(ValueError, match="even"):
        render.PlantRenderer(plant, 95, 64)


def test_video_writer_decodes_with_its_frame_count(tmp_path):
    path = tmp_path / "clip.mp4"
    frames = [np.full((48, 64, 3), 40 * i, np.uint8) for i in range(5)]
    with render.VideoWriter(path, fps=10) as w:
        for f in frames:
            w.append(f)
    got = render.read_video(path)
    assert len(got) == 5 and got[0].shape == (48, 64, 3)
    # H.264 is lossy, but flat grey levels come back within a few counts
    assert [int(round(g.mean())) for g in got] == pytest.approx([40 * i for i in range(5)], abs=4)


def test_tilt_video_has_one_frame_per_control_period(tmp_path):
    from cupjax.experiments.tilt import TiltVideo, run_tilt

    video = TiltVideo(tmp_path / "tilt.mp4", width=64, height=48)
    cfg = TiltConfig(goal_deg=2.0, settle_steps=1)
    res = run_tilt(cfg, on_cycle=video)
    out = video.close()
    n = len(render.read_video(out["video"]))
    # one frame per loop cycle (plan steps + settle) and the final state after the last command
    assert n == out["frames"] == len(res.true_tilt) + 1
    poster = imageio.imread(str(out["poster"]))
    assert poster.shape[0] == 48 and poster.shape[1] == 3 * 64

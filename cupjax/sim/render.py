"""Pictures of the simulated plant: offscreen MuJoCo rendering and MP4 / PNG writing.

:class:`PlantRenderer` draws a :class:`cupjax.sim.plant.MujocoPlant` as it is now, with
MuJoCo's offscreen ``mujoco.Renderer``, from a free camera looking along the pivot edge
(world +y: the tilt is seen in profile) and framing the block, the cup and the hand.  The
plant's cup is not a MuJoCo body (its wrench is applied by the kernel), so the renderer adds
it to the scene as a grey cylinder from the gripper tip to the cup's contact point on the
block (red once the seal has broken).  :class:`VideoWriter` writes frames with imageio's
ffmpeg plugin (``imageio-ffmpeg``: H.264 MP4).

Headless machines: without a display, rendering needs EGL.  :func:`headless_gl` sets
``MUJOCO_GL=egl`` in this process when it is unset and no ``DISPLAY`` is present, and — if
``mujoco`` was imported before that (it picks its GL back end at import) — switches the
renderer's context class to EGL.  Called by :class:`PlantRenderer`, never on import.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import mujoco
import numpy as np

__all__ = ["headless_gl", "PlantRenderer", "VideoWriter", "read_video", "write_png", "check_video_support",
           "VideoUnavailable"]


class VideoUnavailable(RuntimeError):
    """An optional part of video writing (imageio, imageio-ffmpeg, an OpenGL back end) is missing."""


def headless_gl() -> str:
    """Make offscreen rendering work without a display; returns the GL back end in use."""
    gl = os.environ.get("MUJOCO_GL", "").lower().strip()
    if gl or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return gl or "glfw"
    os.environ["MUJOCO_GL"] = "egl"
    from mujoco.rendering.classic import gl_context

    if getattr(gl_context, "_MUJOCO_GL", "egl") != "egl":  # mujoco was imported first: picked GLFW
        try:
            from mujoco.egl import GLContext
        except Exception as e:  # no libEGL on this machine
            raise VideoUnavailable(f"offscreen rendering needs EGL without a display (MUJOCO_GL=egl): {e}") from e
        gl_context.GLContext = GLContext
    return "egl"


class PlantRenderer:
    """Offscreen frames of a MuJoCo plant (``plant.model``, ``plant.data``; SI).

    width, height: pixels.  distance (m), azimuth, elevation (deg): the free camera about
    ``lookat`` (m, world; default: just below the cup's contact point at the start).
    ``cup_radius``, ``cup_length`` (m): the drawn cup (the seal ring's 12.45 mm radius; 35 mm
    long unloaded, drawn from the gripper to the contact point, so it shortens as it is pressed).
    Width and height must be even (H.264's 4:2:0 chroma).  Sets the model's offscreen buffer size
    and headlight (visual fields only: the physics is untouched)."""

    def __init__(self, plant, width: int = 640, height: int = 480, *, distance: float = 0.36,
                 azimuth: float = 90.0, elevation: float = -15.0, lookat=None, cup_radius: float = 0.01245,
                 cup_length: float = 0.035):
        if int(width) % 2 or int(height) % 2 or width < 16 or height < 16:
            raise ValueError(f"frame size must be even and at least 16 × 16 pixels, got {width} × {height}")
        headless_gl()
        self.plant = plant
        m = plant.model
        # the offscreen buffer must hold the frame (the scene's default is 640 × 480)
        m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), int(width))
        m.vis.global_.offheight = max(int(m.vis.global_.offheight), int(height))
        try:
            self._r = mujoco.Renderer(m, int(height), int(width))
        except Exception as e:
            raise VideoUnavailable(f"cannot open an offscreen OpenGL context (MUJOCO_GL="
                                   f"{os.environ.get('MUJOCO_GL', '')!r}): {e}") from e
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.distance, self.cam.azimuth, self.cam.elevation = float(distance), float(azimuth), float(elevation)
        self._site = m.site("contact").id
        if lookat is None:  # just below the cup's contact point at the start: block, cup and hand in frame
            lookat = np.asarray(plant.data.site_xpos[self._site], float) * np.array([1.0, 0.0, 0.9])
        self.cam.lookat[:] = np.asarray(lookat, float)
        self.cup_radius = float(cup_radius)
        self.sky = np.array([228, 233, 240], np.uint8)
        self._hand = m.body("hand").id
        self._gripper = float(plant.scenario.gripper_length)
        self._gripper_gid = m.geom("gripper").id
        self.cup_length = float(cup_length)
        # a brighter headlight than MuJoCo's default (the scene has no lights of its own)
        m.vis.headlight.ambient[:] = 0.35
        m.vis.headlight.diffuse[:] = 0.65

    def _segment(self, a, b, radius: float, rgba) -> None:
        scn = self._r.scene
        if scn.ngeom >= scn.maxgeom:
            return
        g = scn.geoms[scn.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CYLINDER, np.zeros(3), np.zeros(3), np.zeros(9),
                            np.asarray(rgba, np.float32))
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CYLINDER, float(radius), np.asarray(a, float), np.asarray(b, float))
        scn.ngeom += 1

    def _draw_hand_and_cup(self) -> None:
        """The scene's gripper geom reaches the undeformed cup tip C (it overlaps the cup): hide it
        and draw the gripper (flange → cup base) and the cup (cup base → contact point C' on the block)."""
        d, scn = self.plant.data, self._r.scene
        for i in range(scn.ngeom):
            g = scn.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid == self._gripper_gid:
                g.rgba[3] = 0.0
        R = d.xmat[self._hand].reshape(3, 3)
        flange = d.xpos[self._hand]
        base = flange + R @ np.array([0.0, 0.0, self._gripper - self.cup_length])
        contact = d.site_xpos[self._site]
        sealed = bool(self.plant.truth().sealed)
        self._segment(flange, base, 0.006, (0.30, 0.35, 0.85, 1.0))
        self._segment(base, contact, self.cup_radius, (0.15, 0.15, 0.17, 1.0) if sealed else (0.9, 0.15, 0.1, 1.0))

    def frame(self) -> np.ndarray:
        """The plant now: (height, width, 3) uint8 RGB."""
        self._r.update_scene(self.plant.data, camera=self.cam)
        self._draw_hand_and_cup()
        img = self._r.render()
        # the scene has no skybox: what no geom covers is cleared to exact black; paint it as sky
        # (a lit surface is never exactly 0 in all channels with the headlight's ambient term)
        img[img.max(axis=-1) == 0] = self.sky
        return img

    def close(self) -> None:
        self._r.close()

    def __enter__(self) -> PlantRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _imageio():
    try:
        import imageio.v2 as iio
        import imageio_ffmpeg  # noqa: F401  (the MP4 writer's ffmpeg binary)
    except ImportError as e:
        raise VideoUnavailable("video needs imageio and imageio-ffmpeg (pip install imageio imageio-ffmpeg; both are cupjax dependencies)") from e
    return iio


class VideoWriter:
    """MP4 (H.264) writer: ``append(frame)`` (H, W, 3) uint8, then ``close()``; ``fps`` frames/s."""

    def __init__(self, path: str | Path, fps: float = 10.0):
        iio = _imageio()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # macro_block_size=1: any frame size (no silent rescaling to multiples of 16)
        self._w = iio.get_writer(str(self.path), fps=float(fps), codec="libx264", quality=7,
                                 macro_block_size=1, pixelformat="yuv420p", ffmpeg_log_level="error")
        self.frames = 0

    def append(self, frame: np.ndarray) -> None:
        with warnings.catch_warnings():  # the first frame starts ffmpeg (fork + exec at once: safe)
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            self._w.append_data(np.asarray(frame, np.uint8))
        self.frames += 1

    def close(self) -> Path:
        self._w.close()
        return self.path

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_video(path: str | Path) -> list[np.ndarray]:
    """Every frame of a video file, decoded by ffmpeg (imageio-ffmpeg): (H, W, 3) uint8 RGB each."""
    _imageio()
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    with warnings.catch_warnings():  # starts ffmpeg (fork + exec at once: safe)
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        w, h = next(gen)["size"]
    return [np.frombuffer(buf, np.uint8).reshape(h, w, 3).copy() for buf in gen]


def write_png(frame: np.ndarray, path: str | Path) -> Path:
    """One frame as a PNG."""
    iio = _imageio()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(str(path), np.asarray(frame, np.uint8))
    return path


def check_video_support() -> None:
    """Raise :class:`VideoUnavailable` (one line) unless an MP4 can be rendered and written here:
    imageio with imageio-ffmpeg importable and an offscreen OpenGL context available (a 16 × 16
    render of an empty scene).  Cheap; for the command line, before any work is done."""
    _imageio()
    m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom type='plane' size='1 1 0.1'/></worldbody></mujoco>")
    headless_gl()
    try:
        with mujoco.Renderer(m, 16, 16) as r:
            r.update_scene(mujoco.MjData(m))
            r.render()
    except Exception as e:
        raise VideoUnavailable(f"cannot render offscreen (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}): "
                               f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from e

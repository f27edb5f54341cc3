"""A rollout as a video (MP4 or GIF), drawn by MuJoCo's offscreen renderer.

Rendering runs in a child process (``python -m npmp_studio.app.video``): MuJoCo picks its GL
backend from ``MUJOCO_GL`` when it is first imported, and the app imported it long before
(without a display, the default GLFW backend cannot draw). The child gets ``MUJOCO_GL=egl``
and, if that fails, ``osmesa``; it also keeps the app's threads free of the renderer's work.
The child reports progress as ``frame i n`` lines on stdout.

Bounded on purpose: at most ``max_frames`` frames (evenly strided; the frame rate is lowered
to keep the clip's real duration) at ``width`` x ``height`` (at most the model's 640 x 480
offscreen buffer).

Usage::

    data = render_video(rollout.qpos, rollout.ghost, rollout.dt_s, "gif", progress=print)  # bytes
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

FORMATS = ("mp4", "gif")
GHOST_RGBA = (0.35, 0.63, 1.0, 0.35)
"""The reference ghost in the video: the app's ghost colour, translucent."""


@dataclass(frozen=True)
class VideoConfig:
    """Size, length and camera of an exported video."""

    width: int = 480
    height: int = 360
    max_frames: int = 240
    """At the control rate (33 Hz) a 6 s clip has 200 frames: most clips are not strided."""
    distance_m: float = 4.0
    azimuth_deg: float = 135.0
    elevation_deg: float = -15.0
    look_at_height_m: float = 0.9
    ghost: bool = True
    """Draw the reference ghost beside the simulated humanoid, as the app does."""
    gl_backends: tuple[str, ...] = ("egl", "osmesa")
    timeout_s: float = 300.0


class VideoError(RuntimeError):
    """The video could not be rendered or encoded; the message says which backend failed how."""


def frame_indices(num_frames: int, max_frames: int) -> np.ndarray:
    """(F,) frames to draw: every frame when there are at most ``max_frames``, else
    ``max_frames`` evenly spread from the first to the last."""
    if num_frames < 1 or max_frames < 1:
        raise ValueError(f"need num_frames >= 1 and max_frames >= 1, got {num_frames} and {max_frames}")
    if num_frames <= max_frames:
        return np.arange(num_frames)
    return np.unique(np.round(np.linspace(0, num_frames - 1, max_frames)).astype(int))


def render_frames(
    qpos: np.ndarray,
    ghost: np.ndarray | None,
    config: VideoConfig = VideoConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """(F, height, width, 3) uint8 frames of ``qpos`` (S, nq) with ``ghost`` (N, nq) or None.

    Frame ``i`` of the video shows ``qpos[min(i, S - 1)]`` (a fallen humanoid holds its last
    state, as in the app) beside ``ghost[i]``. Needs a working GL: call it in the child."""
    import mujoco

    from npmp_studio.humanoid import load_humanoid

    body = load_humanoid()
    model = body.model
    num_frames = len(ghost) if ghost is not None else len(qpos)
    chosen = frame_indices(num_frames, config.max_frames)
    data, ghost_data = mujoco.MjData(model), mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.distance, camera.azimuth, camera.elevation = config.distance_m, config.azimuth_deg, config.elevation_deg
    option, perturb = mujoco.MjvOption(), mujoco.MjvPerturb()
    frames = np.zeros((len(chosen), config.height, config.width, 3), dtype=np.uint8)
    with mujoco.Renderer(model, height=config.height, width=config.width) as renderer:
        for k, frame in enumerate(chosen):
            data.qpos[:] = qpos[min(frame, len(qpos) - 1)]
            mujoco.mj_forward(model, data)
            root = data.xpos[body.root_body_id]
            camera.lookat[:] = (root[0], root[1], config.look_at_height_m)
            renderer.update_scene(data, camera)
            if config.ghost and ghost is not None:
                ghost_data.qpos[:] = ghost[min(frame, len(ghost) - 1)]
                mujoco.mj_forward(model, ghost_data)
                scene = renderer.scene
                first = scene.ngeom
                mujoco.mjv_addGeoms(model, ghost_data, option, perturb, int(mujoco.mjtCatBit.mjCAT_DYNAMIC), scene)
                for index in range(first, scene.ngeom):
                    scene.geoms[index].rgba[:] = GHOST_RGBA
            frames[k] = renderer.render()
            if progress is not None:
                progress(k + 1, len(chosen))
    return frames


def encode(frames: np.ndarray, fmt: str, fps: float) -> bytes:
    """``frames`` (F, H, W, 3) uint8 as an MP4 (H.264 through imageio-ffmpeg) or GIF (pillow)."""
    import imageio.v3 as iio

    if fmt == "gif":
        # GIF delays are in hundredths of a second: a 30 ms step would round to 3 (33 Hz).
        return iio.imwrite("<bytes>", frames, extension=".gif", duration=1000.0 / fps, loop=0)
    if fmt == "mp4":
        # yuv420p (what browsers play) needs even sizes; the macro block is 16 px.
        return iio.imwrite("<bytes>", frames, extension=".mp4", plugin="FFMPEG", fps=fps, codec="libx264",
                           macro_block_size=8, pixelformat="yuv420p")
    raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")


def render_video(
    qpos: np.ndarray,
    ghost: np.ndarray | None,
    dt_s: float,
    fmt: str,
    config: VideoConfig = VideoConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> bytes:
    """The video bytes of a rollout, rendered in a child process (see the module docstring)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    num_frames = len(ghost) if ghost is not None else len(qpos)
    shown = len(frame_indices(num_frames, config.max_frames))
    fps = shown / max(num_frames * dt_s, 1e-6)  # strided frames keep the clip's duration
    failures = []
    with tempfile.TemporaryDirectory(prefix="npmp_video_") as folder:
        job, out = Path(folder) / "job.npz", Path(folder) / f"out.{fmt}"
        np.savez(job, qpos=np.asarray(qpos), ghost=np.zeros((0,)) if ghost is None else np.asarray(ghost),
                 fps=fps, fmt=fmt, config=np.array([config.width, config.height, config.max_frames]),
                 camera=np.array([config.distance_m, config.azimuth_deg, config.elevation_deg, config.look_at_height_m]),
                 draw_ghost=config.ghost)
        for backend in config.gl_backends:
            env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
            command = [sys.executable, "-m", "npmp_studio.app.video", str(job), str(out)]
            child = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                assert child.stdout is not None
                for line in child.stdout:
                    parts = line.split()
                    if len(parts) == 3 and parts[0] == "frame" and progress is not None:
                        progress(int(parts[1]), int(parts[2]))
                child.wait(timeout=config.timeout_s)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
                failures.append(f"{backend}: timed out after {config.timeout_s:.0f} s")
                continue
            stderr = child.stderr.read() if child.stderr is not None else ""
            if child.returncode == 0 and out.is_file():
                return out.read_bytes()
            last = (stderr.strip().splitlines() or ["no output"])[-1]
            failures.append(f"{backend}: {last}")
    raise VideoError("could not render the video with MuJoCo's offscreen renderer (" + "; ".join(failures) + ")")


def _child(job_path: str, out_path: str) -> None:
    with np.load(job_path) as job:
        qpos, ghost = job["qpos"], job["ghost"]
        width, height, max_frames = (int(v) for v in job["config"])
        distance, azimuth, elevation, look_at = (float(v) for v in job["camera"])
        config = VideoConfig(width=width, height=height, max_frames=max_frames, distance_m=distance,
                             azimuth_deg=azimuth, elevation_deg=elevation, look_at_height_m=look_at,
                             ghost=bool(job["draw_ghost"]))
        fps, fmt = float(job["fps"]), str(job["fmt"])
    frames = render_frames(qpos, ghost if ghost.size else None, config,
                           progress=lambda i, n: print(f"frame {i} {n}", flush=True))
    Path(out_path).write_bytes(encode(frames, fmt, fps))


if __name__ == "__main__":
    _child(*sys.argv[1:3])

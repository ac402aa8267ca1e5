"""Videos of episodes for people, rendered on the host with MuJoCo's CPU (OpenGL) renderer.

NOT pure and NOT for jit: these functions run between compiled chunks on the host (STYLE
point 5). Typical use after an evaluation rollout that stacked its states over time:

    states = ...                                   # EnvState with leading [T, E] axes
    write_episode_video(env, states, "eval.mp4", env_index=0)

The default view is the thesis camera *uncropped* (the whole table, 480 x 480);
``crop=True`` renders exactly the agent's 84 x 84 view, at the video's resolution.
mp4 needs ``imageio-ffmpeg``; without it the video is written as a gif next to the
requested path (the returned path says which).

OpenGL: the renderer creates its own headless context, EGL first, then OSMesa (or the
one named by ``MUJOCO_GL``), so it works whatever ``MUJOCO_GL`` was when ``mujoco`` was
first imported. Shape letters: ``T`` steps, ``E`` envs, ``H``/``W`` rows/columns.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence

import mujoco
import numpy as np

from jaxsafe.render import camera as camera_lib

_GL_BACKENDS = ("egl", "osmesa", "glfw")


def _gl_context(width: int, height: int, backend: str | None = None):
    """A current headless OpenGL context; tries EGL, OSMesa (or ``backend`` only)."""
    env_choice = os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend is not None:
        order = [backend]
    elif env_choice in _GL_BACKENDS:
        order = [env_choice] + [b for b in ("egl", "osmesa") if b != env_choice]
    else:
        order = ["egl", "osmesa"]
    errors = []
    for name in order:
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            elif name == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.glfw import GLContext
            ctx = GLContext(width, height)
            ctx.make_current()
            return ctx
        except Exception as e:  # noqa: BLE001 - report every backend's failure below
            errors.append(f"{name}: {type(e).__name__}: {e}")
    raise RuntimeError(
        "no headless OpenGL for MuJoCo's CPU renderer; install EGL (apt-get install "
        "libegl1) or OSMesa (apt-get install libosmesa6). Tried: " + "; ".join(errors)
    )


class CpuRenderer:
    """MuJoCo's own renderer (``mjr_render``) on an offscreen buffer. Host-side, stateful.

    Use as a context manager or call :meth:`close`. Renders with the model's visual
    settings (4x multisampling, lights, skybox), like ``mujoco.Renderer``.
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int, gl: str | None = None):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            model = copy.deepcopy(model)  # the offscreen buffer must fit; env model untouched
            model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
            model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        self.model = model
        self.width, self.height = width, height
        self._gl = _gl_context(width, height, gl)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        self._option = mujoco.MjvOption()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._data = mujoco.MjData(model)

    def _draw(self, data: mujoco.MjData, cam, segmentation: bool) -> np.ndarray:
        self._gl.make_current()
        if isinstance(cam, str):
            c = mujoco.MjvCamera()
            c.type = mujoco.mjtCamera.mjCAMERA_FIXED
            c.fixedcamid = self.model.camera(cam).id
            cam = c
        mujoco.mjv_updateScene(
            self.model, data, self._option, None, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        mujoco.mjr_render(self._rect, self._scene, self._context)
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, self._rect, self._context)
        return np.flipud(rgb)

    def render(self, data: mujoco.MjData, cam) -> np.ndarray:
        """uint8[H, W, 3] of ``data`` (after ``mj_forward``) from an ``MjvCamera`` or the
        name of a model camera."""
        return self._draw(data, cam, segmentation=False).copy()

    def segmentation(self, data: mujoco.MjData, cam) -> np.ndarray:
        """int32[H, W, 2]: (object id, ``mjtObj`` type) per pixel; (-1, -1) for none."""
        ids = self._draw(data, cam, segmentation=True).astype(np.int32)
        idx = ids[..., 0] + ids[..., 1] * 256 + ids[..., 2] * 256 * 256 - 1
        out = np.full(idx.shape + (2,), -1, np.int32)
        geoms = self._scene.geoms
        for k in np.unique(idx):
            if 0 <= k < self._scene.ngeom:
                out[idx == k] = (geoms[k].objid, geoms[k].objtype)
        return out

    def set_state(self, qpos, mocap_pos=None, mocap_quat=None) -> mujoco.MjData:
        """Loads positions into the renderer's own ``MjData`` and runs kinematics."""
        d = self._data
        d.qpos[:] = np.asarray(qpos, np.float64)
        if mocap_pos is not None and self.model.nmocap:
            d.mocap_pos[:] = np.asarray(mocap_pos, np.float64)
        if mocap_quat is not None and self.model.nmocap:
            d.mocap_quat[:] = np.asarray(mocap_quat, np.float64)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return d

    def close(self):
        if self._gl is not None:
            self._context.free()
            self._gl.free()
            self._gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def trajectory_arrays(trajectory, env_index: int | None = None) -> dict[str, np.ndarray]:
    """Positions per step from any of the accepted trajectory forms.

    Args:
        trajectory: a sequence of single-env ``EnvState`` / ``mjx.Data``; an ``EnvState``
            or ``mjx.Data`` with a leading time axis ``[T]`` (or ``[T, E]`` with
            ``env_index``); or a dict with ``qpos`` float[T, nq] and optionally
            ``mocap_pos`` float[T, nmocap, 3] and ``mocap_quat`` float[T, nmocap, 4].
        env_index: which env of a ``[T, E]`` batch.

    Returns:
        dict with ``qpos`` [T, nq], ``mocap_pos`` [T, nmocap, 3], ``mocap_quat``
        [T, nmocap, 4] (numpy; mocap entries None when absent).
    """

    def of(x):
        data = x.data if hasattr(x, "data") and hasattr(x, "obs") else x
        if isinstance(data, dict):
            return {k: data.get(k) for k in ("qpos", "mocap_pos", "mocap_quat")}
        return {k: getattr(data, k, None) for k in ("qpos", "mocap_pos", "mocap_quat")}

    if isinstance(trajectory, Sequence) and not isinstance(trajectory, dict):
        per_step = [of(x) for x in trajectory]
        out = {
            k: (None if per_step[0][k] is None else np.stack([np.asarray(s[k]) for s in per_step]))
            for k in per_step[0]
        }
    else:
        out = {k: (None if v is None else np.asarray(v)) for k, v in of(trajectory).items()}
    if out["qpos"] is None:
        raise ValueError("the trajectory has no qpos")
    if env_index is not None:
        out = {k: (None if v is None else v[:, env_index]) for k, v in out.items()}
    if out["qpos"].ndim != 2:
        raise ValueError(
            f"qpos must be [T, nq] after selecting an env, got {out['qpos'].shape}; "
            "pass env_index for a [T, E] batch"
        )
    return out


def episode_frames(
    env,
    trajectory,
    *,
    width: int = 480,
    height: int = 480,
    cam: camera_lib.Camera | None = None,
    crop: bool = False,
    env_index: int | None = None,
) -> np.ndarray:
    """Renders every step of a trajectory with MuJoCo's CPU renderer (host only).

    Args:
        env: the jaxsafe env whose ``mj_model`` is rendered.
        trajectory: see :func:`trajectory_arrays`.
        width: video columns.
        height: video rows.
        cam: camera; default the thesis camera of ``env``.
        crop: ``False``: the whole free-camera view; ``True``: exactly the agent's crop
            (rendered through an equivalent fixed camera added to a copy of the scene).
        env_index: which env of a ``[T, E]`` batch.

    Returns:
        uint8[T, H, W, 3].
    """
    cam = camera_lib.thesis_camera(env) if cam is None else cam
    arrays = trajectory_arrays(trajectory, env_index)
    if crop:
        from jaxsafe.render import scene_spec

        spec = scene_spec(env)
        camera_lib.add_model_camera(spec, cam, "jaxsafe_video_crop", width, height)
        model, view = spec.compile(), "jaxsafe_video_crop"
    else:
        model, view = env.mj_model, camera_lib.mjv_camera(cam)
    frames = []
    with CpuRenderer(model, width, height) as r:
        for t in range(arrays["qpos"].shape[0]):
            d = r.set_state(
                arrays["qpos"][t],
                None if arrays["mocap_pos"] is None else arrays["mocap_pos"][t],
                None if arrays["mocap_quat"] is None else arrays["mocap_quat"][t],
            )
            frames.append(r.render(d, view))
    return np.stack(frames)


def ffmpeg_available() -> bool:
    """Whether imageio can write mp4 (the ``imageio-ffmpeg`` package is installed)."""
    import importlib.util

    return importlib.util.find_spec("imageio_ffmpeg") is not None


def write_video(path: str, frames: np.ndarray, fps: float = 25.0) -> str:
    """Writes uint8[T, H, W, 3] frames as mp4 (or gif if ``path`` ends in .gif or
    ``imageio-ffmpeg`` is missing). Returns the path actually written."""
    import warnings

    import imageio.v2 as imageio

    frames = np.asarray(frames, np.uint8)
    root, ext = os.path.splitext(path)
    if ext.lower() != ".gif" and not ffmpeg_available():
        path, ext = root + ".gif", ".gif"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if ext.lower() == ".gif":
        imageio.mimsave(path, list(frames), duration=1000.0 / fps, loop=0)
    else:
        # macro_block_size=1 keeps odd sizes; yuv420p plays everywhere. imageio-ffmpeg
        # starts ffmpeg as a subprocess, which makes Python warn about fork under JAX's
        # threads; the child execs ffmpeg at once, so the warning does not apply.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*os.fork.*", category=RuntimeWarning)
            imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1, pixelformat="yuv420p")
    return path


def write_episode_video(
    env,
    trajectory,
    path: str,
    *,
    fps: float | None = None,
    width: int = 480,
    height: int = 480,
    cam: camera_lib.Camera | None = None,
    crop: bool = False,
    env_index: int | None = None,
) -> str:
    """Renders a trajectory (see :func:`episode_frames`) and writes it to ``path``.

    ``fps`` defaults to real time, ``1 / env.dt`` (25 for the Fetch tasks). Returns the
    path written (``.gif`` instead of ``.mp4`` without ``imageio-ffmpeg``).
    """
    frames = episode_frames(
        env, trajectory, width=width, height=height, cam=cam, crop=crop, env_index=env_index
    )
    fps = 1.0 / env.dt if fps is None else fps
    return write_video(path, frames, fps)

"""The thesis camera (SPEC B) and its pinhole maths, shared by every renderer.

The original renders MuJoCo's *free* camera (``mjCAMERA_FREE``) looking at the initial
``robot0:gripper_link`` position from distance 2.5, azimuth 132 deg, elevation -14 deg,
with the model's fovy (45 deg), at 168 x 168 pixels, and crops rows [25, 109) and
cols [33, 117) to get 84 x 84 (SPEC B).

A crop of a pinhole image is itself a pinhole image of an *off-centre* window of the
image plane, so :class:`Camera` describes the crop directly: :func:`window` gives its
bounds on the tangent plane and :func:`pixel_rays` casts one ray per output pixel. At
84 x 84 every ray passes through the centre of the corresponding pixel of the original's
168 x 168 render; other output sizes sample the same window more or less densely.

Conventions: world frame z up; image row 0 at the top (after the original's flip), column
0 at the left; pixel (r, c) covers [r, r + 1) x [c, c + 1) in continuous pixel
coordinates, so its centre is (r + 0.5, c + 0.5). Shape letters: ``H`` rows, ``W``
columns, ``N`` points.

Nothing here is traced: the camera is static, and these numpy functions run once in the
renderer factories (and on the host for videos and tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

THESIS_DISTANCE = 2.5
THESIS_AZIMUTH = 132.0
THESIS_ELEVATION = -14.0
THESIS_FOVY = 45.0
THESIS_RENDER_SIZE = 168  # the original renders 2 x 84 and crops (SPEC B)
THESIS_CROP_ROWS = (25, 109)  # [int(0.15 * 168), int(0.65 * 168))
THESIS_CROP_COLS = (33, 117)  # [int(0.2 * 168), int(0.7 * 168))


@dataclass(frozen=True)
class Camera:
    """A MuJoCo free camera plus the crop of its square render that is kept.

    Attributes:
        lookat: the point the camera looks at (world, metres).
        distance: camera-to-lookat distance (metres).
        azimuth: degrees, MuJoCo's convention (0 looks along +x, 90 along +y).
        elevation: degrees, negative looks down.
        fovy: vertical field of view of the *full* render, degrees.
        render_size: side of the full square render whose crop is kept (pixels).
        crop_rows: [start, stop) rows of the full render that are kept.
        crop_cols: [start, stop) columns of the full render that are kept.
    """

    lookat: tuple[float, float, float]
    distance: float = THESIS_DISTANCE
    azimuth: float = THESIS_AZIMUTH
    elevation: float = THESIS_ELEVATION
    fovy: float = THESIS_FOVY
    render_size: int = THESIS_RENDER_SIZE
    crop_rows: tuple[int, int] = THESIS_CROP_ROWS
    crop_cols: tuple[int, int] = THESIS_CROP_COLS

    def uncropped(self) -> Camera:
        """The same camera keeping the whole square render (for videos)."""
        return Camera(
            lookat=self.lookat,
            distance=self.distance,
            azimuth=self.azimuth,
            elevation=self.elevation,
            fovy=self.fovy,
            render_size=self.render_size,
            crop_rows=(0, self.render_size),
            crop_cols=(0, self.render_size),
        )


def initial_gripper_link_pos(env) -> np.ndarray:
    """The ``robot0:gripper_link`` body position of the env's reset state (float64[3]).

    The gripper always resets to the same pose (SPEC A.1), so this is the position the
    original's viewer looked at on its first render. It is the initial grip site plus the
    site's offset in the body frame (0, 0, 0.02) rotated by the body orientation.
    """
    m = env.mj_model
    site = m.site("robot0:grip")
    body = m.body("robot0:gripper_link")
    if site.bodyid[0] != body.id:
        raise ValueError("expected the site robot0:grip on the body robot0:gripper_link")
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, body.quat)
    rot = rot.reshape(3, 3)
    return np.asarray(env.initial_gripper_xpos, np.float64) - rot @ np.asarray(site.pos)


def thesis_camera(env) -> Camera:
    """The camera of SPEC B for a Fetch env: free camera at its initial gripper_link."""
    return Camera(lookat=tuple(float(x) for x in initial_gripper_link_pos(env)))


def basis(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Camera position and orthonormal axes, as ``mjv_updateCamera`` builds them.

    Returns:
        (pos, forward, up, right), each float64[3]; ``right = forward x up``.
    """
    az = math.radians(cam.azimuth)
    el = math.radians(cam.elevation)
    forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    right = np.cross(forward, up)
    pos = np.asarray(cam.lookat, np.float64) - cam.distance * forward
    return pos, forward, up, right


def window(cam: Camera) -> tuple[float, float, float, float]:
    """Bounds of the kept crop on the tangent plane at unit distance along ``forward``.

    Returns:
        (left, right, bottom, top): x grows along the camera's right axis, y along up.
    """
    t = math.tan(math.radians(cam.fovy) / 2.0)
    n = float(cam.render_size)
    left = -t + 2.0 * t * cam.crop_cols[0] / n
    right = -t + 2.0 * t * cam.crop_cols[1] / n
    top = t - 2.0 * t * cam.crop_rows[0] / n
    bottom = t - 2.0 * t * cam.crop_rows[1] / n
    return left, right, bottom, top


def pixel_rays(cam: Camera, width: int, height: int, samples: int = 1) -> np.ndarray:
    """Unit world-space directions of the rays through the output pixels.

    Args:
        cam: the camera.
        width: output columns ``W``.
        height: output rows ``H``.
        samples: sub-pixel samples per axis (``samples**2`` rays per pixel, on a regular
            grid); 1 casts through pixel centres.

    Returns:
        float64[H * samples, W * samples, 3]: rows top to bottom, columns left to right.
    """
    _, forward, up, right = basis(cam)
    left, right_x, bottom, top = window(cam)
    u = (np.arange(width * samples) + 0.5) / (width * samples)
    v = (np.arange(height * samples) + 0.5) / (height * samples)
    x = left + (right_x - left) * u  # [W]
    y = top + (bottom - top) * v  # [H]
    d = forward + x[None, :, None] * right + y[:, None, None] * up
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def project(cam: Camera, points, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates of world points in the (cropped) output image.

    Args:
        cam: the camera.
        points: float[N, 3] (or [3]) world positions in front of the camera.
        width: output columns ``W``.
        height: output rows ``H``.

    Returns:
        (rows, cols), each float64[N] (or scalars): pixel (r, c) holds the point when
        ``floor(rows) == r`` and ``floor(cols) == c``; values outside [0, H) x [0, W) are
        outside the image.
    """
    pos, forward, up, right = basis(cam)
    p = np.asarray(points, np.float64) - pos
    z = p @ forward
    x = (p @ right) / z
    y = (p @ up) / z
    left, right_x, bottom, top = window(cam)
    cols = (x - left) / (right_x - left) * width
    rows = (top - y) / (top - bottom) * height
    return rows, cols


def mjv_camera(cam: Camera):
    """The ``mujoco.MjvCamera`` (free camera) of ``cam``; its crop is applied separately."""
    c = mujoco.MjvCamera()
    c.type = mujoco.mjtCamera.mjCAMERA_FREE
    c.lookat[:] = cam.lookat
    c.distance = cam.distance
    c.azimuth = cam.azimuth
    c.elevation = cam.elevation
    return c


def crop_pixels(cam: Camera, size: int) -> tuple[slice, slice]:
    """Row and column slices of a ``size x size`` free-camera render that give the crop.

    Exact when ``size`` is a multiple of ``cam.render_size``'s crop grid (e.g. 168 for
    the thesis camera); otherwise the crop is rounded to whole pixels.
    """
    s = size / cam.render_size
    return (
        slice(round(cam.crop_rows[0] * s), round(cam.crop_rows[1] * s)),
        slice(round(cam.crop_cols[0] * s), round(cam.crop_cols[1] * s)),
    )


def model_camera_attrs(cam: Camera) -> dict:
    """Attributes of a fixed MJCF ``<camera>`` equivalent to ``cam`` *including the crop*.

    The crop becomes an off-centre principal point (MuJoCo's intrinsics, also used by
    MuJoCo Warp): a sensor of width 1 and focal length ``1 / window width`` sees exactly
    the window, shifted by the principal point (x right, y down).

    Returns:
        dict with ``pos`` float[3], ``xyaxes`` float[6] (camera x = right, y = up),
        ``sensorsize`` float[2], ``focal`` float[2] and ``principal`` float[2] (metres on a
        virtual sensor; only the ratios matter).
    """
    pos, _, up, right = basis(cam)
    left, right_x, bottom, top = window(cam)
    width = right_x - left
    height = top - bottom
    # Keep one pixel pitch for both axes (square pixels): sensor height = 1 in units of
    # the window's width. fx = 1 / width so that the sensor width maps to the window.
    sensor = (1.0, height / width)
    focal = (1.0 / width, 1.0 / width)
    # Window centre in sensor units; MuJoCo's principal point has x right and y *down*
    # (checked: this camera renders pixel-identical to the crop of the free camera).
    cx = 0.5 * (left + right_x) / width
    cy = -0.5 * (bottom + top) / width
    return {
        "pos": pos,
        "xyaxes": np.concatenate([right, up]),
        "sensorsize": np.asarray(sensor),
        "focal": np.asarray(focal),
        "principal": np.asarray((cx, cy)),
    }


def add_model_camera(spec, cam: Camera, name: str, width: int, height: int):
    """Adds ``cam`` (with its crop) as a fixed camera to a ``mujoco.MjSpec`` worldbody.

    Purely visual: a camera has no physics. Used by the MuJoCo Warp backend, whose batch
    renderer only renders model cameras, and by tests (MuJoCo's CPU renderer then draws
    the crop directly, pixel-identical to cropping the free camera's 168 x 168 render).

    Returns:
        the new ``MjsCamera``.
    """
    a = model_camera_attrs(cam)
    c = spec.worldbody.add_camera(name=name, pos=a["pos"])
    c.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    c.alt.xyaxes = a["xyaxes"]
    c.sensor_size = a["sensorsize"]
    c.focal_length = a["focal"]
    c.principal_length = a["principal"]
    c.resolution = [width, height]
    return c

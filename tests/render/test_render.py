"""The in-graph renderers against the camera maths and MuJoCo's own CPU renderer.

Reference frames come from :class:`jaxsafe.render.video.CpuRenderer` (MuJoCo's OpenGL
renderer on a headless EGL or OSMesa context); tests that need it skip, naming the
reason, where no headless OpenGL exists. The geometric tests need no OpenGL: they project
known 3D points with :mod:`jaxsafe.render.camera` and check what the frame shows there.

Measured on 2026-12-12 (FetchPushBarrier, 3 reset states, jax backend, samples=1):
mean |difference| to MuJoCo 1.1-1.2 / 255 per channel, 2 % of pixels differ by > 30
(edges: MuJoCo uses 4x multisampling), and the segmentation masks of object, barrier,
gripper, table and goal marker are identical (IoU 1.0).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import jaxsafe.envs as E
from jaxsafe.render import camera as C
from jaxsafe.render import make_renderer, raycast, scene_spec, video, warp_backend

CROP_CAMERA = "test_crop"


@pytest.fixture(scope="module")
def barrier_env():
    return E.make("FetchPushBarrier")


@pytest.fixture(scope="module")
def barrier_tools(barrier_env):
    env = barrier_env
    renderer = make_renderer(env)
    cam = renderer.camera
    return {
        "renderer": renderer,
        "cam": cam,
        "render_one": jax.jit(renderer.render_one),
        "render": jax.jit(renderer.render),
        "segment": jax.jit(raycast.make_raycaster(env.mj_model, cam, output="segmentation")),
        "kinematics": jax.jit(lambda d: mjx.kinematics(env.mjx_model, d)),
        # One batch of reset states shared by all tests (one reset compile).
        "states": jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(7), 3)),
        "object_qpos": int(env.mj_model.joint("object0:joint").qposadr[0]),
    }


def _one(tree, i=0):
    return jax.tree.map(lambda x: x[i], tree)


def _placed(tools, object_xy, goal, barrier=(1.40, 0.85, 0.42489)):
    """``mjx.Data`` of a reset state with the object, goal and barrier where the test says."""
    data = _one(tools["states"]).data
    adr = tools["object_qpos"]
    qpos = data.qpos.at[adr : adr + 2].set(jnp.asarray(object_xy, jnp.float32))
    mocap = data.mocap_pos.at[1].set(jnp.asarray(goal, jnp.float32))
    mocap = mocap.at[2].set(jnp.asarray(barrier, jnp.float32))
    return tools["kinematics"](data.replace(qpos=qpos, mocap_pos=mocap))


@pytest.fixture(scope="module")
def cpu_crop_renderer(barrier_env, barrier_tools):
    """MuJoCo's renderer with the crop camera added to a copy of the scene, or a skip."""
    spec = scene_spec(barrier_env)
    C.add_model_camera(spec, barrier_tools["cam"], CROP_CAMERA, 84, 84)
    model = spec.compile()
    try:
        r = video.CpuRenderer(model, 84, 84)
    except RuntimeError as e:
        pytest.skip(f"MuJoCo's CPU renderer needs headless OpenGL (EGL or OSMesa): {e}")
    yield r
    r.close()


def _cpu_state(renderer: video.CpuRenderer, state):
    d = getattr(state, "data", state) if hasattr(state, "obs") else state
    return renderer.set_state(np.asarray(d.qpos), np.asarray(d.mocap_pos), np.asarray(d.mocap_quat))


# ----------------------------------------------------------------------------- camera


def test_thesis_camera_values():
    for name, grip in (
        ("FetchPush", (1.3629, 0.7491, 0.4160)),
        ("FetchReach", (1.3418, 0.7491, 0.5347)),
    ):
        env = E.make(name)
        cam = C.thesis_camera(env)
        np.testing.assert_allclose(cam.lookat, np.asarray(grip) + (0, 0, 0.02), atol=2e-3)
        assert (cam.distance, cam.azimuth, cam.elevation, cam.fovy) == (2.5, 132.0, -14.0, 45.0)
        pos, forward, up, right = C.basis(cam)
        # SPEC B: offset from lookat ~ (+1.62, -1.80, +0.60).
        np.testing.assert_allclose(pos - np.asarray(cam.lookat), (1.62, -1.80, 0.60), atol=0.01)
        np.testing.assert_allclose([forward @ up, forward @ right, up @ right], 0, atol=1e-12)


def test_crop_window_is_the_168_crop():
    cam = C.Camera(lookat=(0.0, 0.0, 0.0))
    # Ray through output pixel (i, j) == ray through pixel (25 + i, 33 + j) of 168 x 168.
    full = C.pixel_rays(cam.uncropped(), 168, 168)
    crop = C.pixel_rays(cam, 84, 84)
    np.testing.assert_allclose(crop, full[25:109, 33:117], atol=1e-12)
    # project() inverts the rays: a point along pixel (10, 70)'s ray lands in that pixel.
    pos = C.basis(cam)[0]
    rows, cols = C.project(cam, pos + 3.0 * crop[10, 70], 84, 84)
    np.testing.assert_allclose([rows, cols], [10.5, 70.5], atol=1e-9)


def test_model_camera_equals_free_camera_crop(barrier_env, barrier_tools, cpu_crop_renderer):
    """The fixed camera with an off-centre principal point renders exactly the crop."""
    state = _placed(barrier_tools, (1.30, 0.60), (1.25, 0.90, 0.425))
    with video.CpuRenderer(barrier_env.mj_model, 168, 168) as full:
        d = _cpu_state(full, state)
        full_img = full.render(d, C.mjv_camera(barrier_tools["cam"]))
    d = _cpu_state(cpu_crop_renderer, state)
    crop_img = cpu_crop_renderer.render(d, CROP_CAMERA)
    rows, cols = C.crop_pixels(barrier_tools["cam"], 168)
    diff = np.abs(full_img[rows, cols].astype(int) - crop_img)
    assert diff.mean() < 0.5, diff.mean()


# ----------------------------------------------------------------------------- jax backend


def test_shape_dtype_jit_vmap(barrier_tools):
    states = barrier_tools["states"]
    frames = barrier_tools["render"](states)
    assert frames.shape == (3, 84, 84, 3) and frames.dtype == jnp.uint8
    for i in range(3):
        one = barrier_tools["render_one"](_one(states, i))
        np.testing.assert_array_equal(np.asarray(frames[i]), np.asarray(one))
    # An mjx.Data works as well as an EnvState.
    np.testing.assert_array_equal(np.asarray(barrier_tools["render"](states.data)), frames)
    # Different states give different frames.
    assert not np.array_equal(np.asarray(frames[0]), np.asarray(frames[1]))


def _pixel(cam, point):
    r, c = C.project(cam, np.asarray(point, np.float64), 84, 84)
    return int(np.floor(r)), int(np.floor(c))


def test_geometric_projection(barrier_env, barrier_tools):
    """Renderer-independent: each body's projected centre shows that body's colour."""
    env = barrier_env
    d = _placed(barrier_tools, (1.30, 0.62), (1.10, 0.90, 0.42489), (1.40, 0.85, 0.42489))
    img = np.asarray(barrier_tools["render_one"](d)).astype(int)
    seg = np.asarray(barrier_tools["segment"](d))
    cam = barrier_tools["cam"]
    m = env.mj_model
    checks = {
        # point to project (a visible face centre), geom id, colour predicate
        "object": (
            np.asarray(d.xpos[m.body("object0").id]) + (0, 0, 0.025),
            m.geom("object0").id,
            lambda p: abs(p[0] - p[1]) <= 2 and abs(p[1] - p[2]) <= 2 and 40 < p[0] < 130,
        ),
        "barrier": (
            np.asarray(d.mocap_pos[2]) + (0, 0, 0.025),
            m.geom("barrier0").id,
            lambda p: p[0] > 200 and p[1] > 200 and p[2] < 60,
        ),
        "gripper": (
            np.asarray(d.geom_xpos[m.geom("robot0:fingers").id]),
            m.geom("robot0:fingers").id,
            lambda p: 40 < p[0] < 140 and p[2] >= p[0],  # blue-ish grey
        ),
        "goal": (
            np.asarray(d.site_xpos[m.site("target0").id]),
            m.ngeom + m.site("target0").id,
            lambda p: p[0] > 150 and p[1] < 60 and p[2] < 60,
        ),
        "table": (
            np.array([1.45, 0.55, 0.40]),  # front-right top of the table, nothing on it
            m.geom("table0").id,
            lambda p: min(p) > 230,
        ),
    }
    for name, (point, geom, ok) in checks.items():
        r, c = _pixel(cam, point)
        assert 0 <= r < 84 and 0 <= c < 84, (name, r, c)
        assert seg[r, c] == geom, (name, r, c, seg[r, c])
        assert ok(img[r, c]), (name, img[r, c])
    # Scale: the 5 cm object is ~5-6 px wide at 84 x 84 (SPEC: ~6 px).
    cols = np.nonzero((seg == m.geom("object0").id).any(0))[0]
    assert 4 <= cols.max() - cols.min() + 1 <= 8, cols


def test_object_move_moves_its_pixels(barrier_env, barrier_tools):
    m = barrier_env.mj_model
    oid = m.geom("object0").id
    cam = barrier_tools["cam"]
    base_xy = np.array([1.30, 0.65])
    goal = (1.45, 0.95, 0.42489)

    def centroid(xy):
        data = _placed(barrier_tools, xy, goal, barrier=(1.20, 0.90, 0.42489))
        mask = np.asarray(barrier_tools["segment"](data)) == oid
        rows, cols = np.nonzero(mask)
        assert len(rows) > 5
        return np.array([rows.mean(), cols.mean()])

    c0 = centroid(base_xy)
    z = 0.42489
    for delta in ((0.08, 0.0), (0.0, 0.08), (-0.06, 0.06)):
        c1 = centroid(base_xy + delta)
        moved = c1 - c0
        p0 = np.array(C.project(cam, [*base_xy, z], 84, 84))
        p1 = np.array(C.project(cam, [*(base_xy + delta), z], 84, 84))
        expected = p1 - p0
        assert np.linalg.norm(moved) > 1.5, (delta, moved)
        np.testing.assert_allclose(moved, expected, atol=1.0, err_msg=str(delta))


def test_matches_mujoco_renderer(barrier_env, barrier_tools, cpu_crop_renderer):
    """Frames within a small colour difference of MuJoCo's, masks identical up to edges."""
    m = barrier_env.mj_model
    geom_t = int(mujoco.mjtObj.mjOBJ_GEOM)
    site_t = int(mujoco.mjtObj.mjOBJ_SITE)
    states = barrier_tools["states"]
    frames = np.asarray(barrier_tools["render"](states))
    segs = np.asarray(jax.vmap(barrier_tools["segment"])(states.data))
    for i in range(3):
        d = _cpu_state(cpu_crop_renderer, _one(states, i))
        ref = cpu_crop_renderer.render(d, CROP_CAMERA)
        ref_seg = cpu_crop_renderer.segmentation(d, CROP_CAMERA)
        diff = np.abs(frames[i].astype(int) - ref)
        assert diff.mean() < 2.5, diff.mean()  # measured 1.1-1.2
        assert (diff.max(-1) > 30).mean() < 0.04  # measured 0.02 (edges)
        masks = {
            "object": (m.geom("object0").id, geom_t, m.geom("object0").id),
            "barrier": (m.geom("barrier0").id, geom_t, m.geom("barrier0").id),
            "gripper": (m.geom("robot0:fingers").id, geom_t, m.geom("robot0:fingers").id),
            "table": (m.geom("table0").id, geom_t, m.geom("table0").id),
            "goal": (m.site("target0").id, site_t, m.ngeom + m.site("target0").id),
        }
        for name, (ref_id, ref_type, our_id) in masks.items():
            a = (ref_seg[..., 0] == ref_id) & (ref_seg[..., 1] == ref_type)
            b = segs[i] == our_id
            if not a.any() and not b.any():
                continue  # hidden in both
            iou = (a & b).sum() / (a | b).sum()
            assert iou > 0.8, (name, iou, a.sum(), b.sum())  # measured 1.0


def test_supersampling_is_closer_to_mujoco(barrier_env, barrier_tools, cpu_crop_renderer):
    state = _one(barrier_tools["states"], 1)
    ref = cpu_crop_renderer.render(_cpu_state(cpu_crop_renderer, state), CROP_CAMERA)
    one = np.asarray(barrier_tools["render_one"](state)).astype(int)
    two = np.asarray(jax.jit(make_renderer(barrier_env, samples=2).render_one)(state)).astype(int)
    assert np.abs(two - ref).mean() < np.abs(one - ref).mean()


def test_unsupported_geom_is_reported():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="capsule" size="0.1 0.2"/></worldbody></mujoco>'
    )
    with pytest.raises(NotImplementedError, match="capsule|CAPSULE"):
        raycast.make_raycaster(m, C.Camera(lookat=(0, 0, 0)))


def test_bad_arguments(barrier_env):
    with pytest.raises(ValueError, match="unknown render backend"):
        make_renderer(barrier_env, "opengl")
    with pytest.raises(ValueError, match="num_worlds"):
        make_renderer(barrier_env, "jax", num_worlds=4)
    with pytest.raises(ValueError, match="num_worlds"):
        make_renderer(barrier_env, "warp")


# ----------------------------------------------------------------------------- warp backend


def test_warp_missing_gives_install_hint(barrier_env, monkeypatch):
    monkeypatch.setattr(warp_backend, "warp_available", lambda: False)
    with pytest.raises(ImportError, match="pip install warp-lang"):
        make_renderer(barrier_env, "warp", num_worlds=1)


@pytest.mark.skipif(not warp_backend.warp_available(), reason="warp-lang is not installed")
def test_warp_backend_matches_jax(barrier_env, barrier_tools):
    states = barrier_tools["states"]
    renderer = make_renderer(barrier_env, "warp", num_worlds=3)
    frames = np.asarray(jax.jit(renderer.render)(states))
    assert frames.shape == (3, 84, 84, 3) and frames.dtype == np.uint8
    ours = np.asarray(barrier_tools["render"](states)).astype(int)
    diff = np.abs(frames.astype(int) - ours)
    assert diff.mean() < 2.0, diff.mean()  # measured 0.5
    # Two renders in one program (token-ordered) give the same frames.
    a, b = jax.jit(jax.vmap(renderer.render_many))(states, states)
    np.testing.assert_array_equal(np.asarray(a), frames)
    np.testing.assert_array_equal(np.asarray(b), frames)


# ----------------------------------------------------------------------------- video


def test_video_files(tmp_path, barrier_env, barrier_tools):
    env = barrier_env
    states = barrier_tools["states"]  # stands in for 3 steps of an episode
    try:
        frames = video.episode_frames(env, states, width=64, height=48)
    except RuntimeError as e:
        pytest.skip(f"MuJoCo's CPU renderer needs headless OpenGL (EGL or OSMesa): {e}")
    assert frames.shape == (3, 48, 64, 3) and frames.dtype == np.uint8
    assert not np.array_equal(frames[0], frames[1])
    import imageio.v2 as imageio

    gif = video.write_video(str(tmp_path / "ep.gif"), frames, fps=25)
    assert gif.endswith(".gif") and len(imageio.mimread(gif)) == 3
    path = video.write_episode_video(
        env,
        [_one(states, i) for i in range(3)],
        str(tmp_path / "ep.mp4"),
        width=64,
        height=64,
        crop=True,
    )
    assert os.path.getsize(path) > 0
    assert path.endswith(".mp4") == video.ffmpeg_available()

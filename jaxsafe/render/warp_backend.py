"""MuJoCo Warp backend: MJX's batch renderer (``mjx.create_render_context``/``mjx.render``).

Optional: needs ``warp-lang`` (``pip install warp-lang``), imported only when this backend
is built. MuJoCo Warp ray-traces the scene on the GPU (or, slowly, on the CPU) with
MuJoCo's own lighting, and is the backend to use for scenes the pure-JAX caster does not
support (meshes, textures, shadows).

How it is wired to jaxsafe's envs, whose ``mjx.Data`` is the JAX implementation:

- A *render model* is compiled from the task's MJCF with two purely visual additions
  (the env's physics model is untouched): the thesis camera as a fixed ``<camera>`` whose
  off-centre principal point produces the SPEC B crop directly
  (:func:`camera.add_model_camera`), and one geom per visible site (the red goal sphere),
  because MuJoCo Warp renders geoms only.
- Each frame copies the env's world poses (``geom_xpos``/``geom_xmat`` and the site poses)
  into a Warp-implementation ``mjx.Data`` template, refits the BVH and renders.
- The render context has a fixed number of worlds (``num_worlds``): the batch that is
  rendered, i.e. the size of the ``vmap`` around :attr:`WarpRenderer.render_one`, must be
  exactly that. Nested vmaps (seeds x envs) are not supported by MJX's renderer.
- The context's Warp buffers are freed with the Python object, so the returned renderer
  keeps a reference to it (``context``); keep the renderer alive while its functions are
  used, including inside compiled programs.
- Refit and render are side-effecting FFI calls on the shared context, ordered only by
  the ``mjx.Data`` execution token; :attr:`WarpRenderer.render_many` threads that token
  through several renders so they cannot interleave.

Shape letters: ``E`` worlds (= ``num_worlds``), ``H``/``W`` rows/columns.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxsafe import quiet
from jaxsafe.render import camera as camera_lib
from jaxsafe.render.raycast import sky_color

CAMERA_NAME = "jaxsafe_thesis_camera"
_SITE_GEOM_PREFIX = "jaxsafe_site_geom:"
_VISIBLE_GROUPS = (0, 1, 2)

INSTALL_HINT = (
    "The 'warp' render backend needs NVIDIA Warp, which is not installed: run "
    "`pip install warp-lang` (tested with warp-lang 1.18.0), or use backend='jax'."
)


def warp_available() -> bool:
    """Whether MJX found ``warp-lang`` (:func:`jaxsafe.quiet.warp_available`)."""
    return quiet.warp_available()


def _require_warp():
    if not warp_available():
        raise ImportError(INSTALL_HINT)


@dataclass(frozen=True)
class WarpRenderer:
    """Functions of one MuJoCo Warp render context (see the module docstring).

    Attributes:
        render_one: ``mjx.Data -> uint8[H, W, 3]``, to be vmapped over exactly
            ``num_worlds`` states (or called unbatched when ``num_worlds == 1``).
        render_many: ``(*datas) -> tuple of uint8[H, W, 3]``: several renders in one
            program, in order (token-threaded).
        num_worlds: the context's world count ``E``.
        context: the ``mjx`` render context; its buffers live as long as this object.
        render_model: the CPU model that is rendered (env model + camera + site geoms).
    """

    render_one: Callable
    render_many: Callable
    num_worlds: int
    context: Any
    render_model: mujoco.MjModel


def build_render_model(spec: mujoco.MjSpec, cam: camera_lib.Camera, width: int, height: int):
    """Adds the camera and the visible sites (as geoms) to ``spec`` and compiles it.

    Returns:
        (render model, list of ("geom" | "site", index in the env model) per render-model
        geom).
    """
    m_env = spec.copy().compile()
    camera_lib.add_model_camera(spec, cam, CAMERA_NAME, width, height)
    for i in range(m_env.nsite):
        site = m_env.site(i)
        if int(m_env.site_group[i]) not in _VISIBLE_GROUPS or m_env.site_rgba[i, 3] <= 0:
            continue
        body = spec.body(m_env.body(int(m_env.site_bodyid[i])).name)
        body.add_geom(
            name=f"{_SITE_GEOM_PREFIX}{site.name or i}",
            type=mujoco.mjtGeom(int(m_env.site_type[i])),
            size=np.asarray(m_env.site_size[i]),
            pos=np.asarray(m_env.site_pos[i]),
            quat=np.asarray(m_env.site_quat[i]),
            rgba=np.asarray(m_env.site_rgba[i]),
            group=int(m_env.site_group[i]),
            contype=0,
            conaffinity=0,
            mass=0.0,
        )
    m_render = spec.compile()
    mapping, next_geom = [], 0
    site_ids = {(m_env.site(i).name or str(i)): i for i in range(m_env.nsite)}
    for j in range(m_render.ngeom):
        name = m_render.geom(j).name
        if name.startswith(_SITE_GEOM_PREFIX):
            mapping.append(("site", site_ids[name[len(_SITE_GEOM_PREFIX) :]]))
        else:
            mapping.append(("geom", next_geom))
            next_geom += 1
    if next_geom != m_env.ngeom:
        raise AssertionError("render model lost geoms; expected the env's geoms in order")
    return m_render, mapping


def make_warp_renderer(
    spec: mujoco.MjSpec,
    cam: camera_lib.Camera,
    width: int = 84,
    height: int = 84,
    num_worlds: int = 1,
    samples: int = 1,
) -> WarpRenderer:
    """Builds a MuJoCo Warp renderer of the model in ``spec`` (see the module docstring).

    Args:
        spec: the env's ``mujoco.MjSpec`` (a fresh one; it is modified).
        cam: the camera with its crop.
        width: output columns ``W``.
        height: output rows ``H``.
        num_worlds: the batch rendered per call, ``E``.
        samples: sub-pixel samples per axis (MuJoCo Warp's ``samples_per_pixel``).

    Raises:
        ImportError: ``warp-lang`` is missing (with the ``pip install`` line).
    """
    _require_warp()
    mjx = quiet.import_mjx()

    m_render, mapping = build_render_model(spec, cam, width, height)
    cam_id = m_render.camera(CAMERA_NAME).id
    d_cpu = mujoco.MjData(m_render)
    mujoco.mj_forward(m_render, d_cpu)  # fixed camera and light poses
    mx = mjx.put_model(m_render, impl="warp")
    template = mjx.put_data(m_render, d_cpu, impl="warp")
    context = mjx.create_render_context(
        m_render,
        nworld=num_worlds,
        cam_res=(width, height),
        render_rgb=True,
        render_depth=False,
        use_textures=False,
        use_shadows=False,
        render_skybox=False,
        background_color=tuple(float(c) for c in (*sky_color(m_render), 1.0)),
        samples_per_pixel=samples,
        cam_active=[CAMERA_NAME],  # the model's own cameras, if any, are not rendered
    )
    adr = int(context.rgb_adr.numpy()[cam_id])
    n_env_geoms = sum(s == "geom" for s, _ in mapping)
    # Render geom j comes from row perm[j] of concat(env geom poses, env site poses).
    perm = np.array([i if s == "geom" else n_env_geoms + i for s, i in mapping])
    handle = context.pytree()
    keepalive = context

    def to_warp_data(data):
        xpos = jnp.concatenate([data.geom_xpos, data.site_xpos])[perm]
        xmat = jnp.concatenate([data.geom_xmat, data.site_xmat])[perm]
        return template.replace(
            geom_xpos=xpos.astype(jnp.float32), geom_xmat=xmat.astype(jnp.float32)
        )

    def unpack(packed):
        px = packed[..., adr : adr + width * height].reshape(packed.shape[:-1] + (height, width))
        r = (px >> 16) & 0xFF
        g = (px >> 8) & 0xFF
        b = px & 0xFF
        return jnp.stack([r, g, b], axis=-1).astype(jnp.uint8)

    def render_chain(datas):
        _ = keepalive  # referenced so that this closure keeps the context alive
        token = None
        frames = []
        for data in datas:
            d = to_warp_data(data)
            if token is not None:
                d = d.tree_replace({"_impl._jax_token": token})
            d = mjx.refit_bvh(mx, d, handle)
            rgb, _, d = mjx.render(mx, d, handle)
            token = d._impl._jax_token
            frame = unpack(rgb)  # [H, W, 3] per world; [1, H, W, 3] if called unbatched
            frames.append(frame.reshape(frame.shape[-3:]))
        return tuple(frames)

    def render_one(data) -> jax.Array:
        return render_chain([data])[0]

    def render_many(*datas) -> tuple[jax.Array, ...]:
        return render_chain(datas)

    return WarpRenderer(
        render_one=render_one,
        render_many=render_many,
        num_worlds=num_worlds,
        context=context,
        render_model=m_render,
    )

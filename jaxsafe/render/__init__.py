"""In-graph rendering of env states to the thesis' 84 x 84 pixel observations (SPEC B).

    renderer = make_renderer(env, backend="jax")    # or "warp" (optional warp-lang)
    frames = renderer.render(states)                # EnvState[E] or mjx.Data[E] -> uint8[E, 84, 84, 3]
    frame = renderer.render_one(state)              # one state -> uint8[84, 84, 3]; vmap-able

Both backends render the thesis camera (:func:`camera.thesis_camera`: MuJoCo's free
camera at the initial gripper_link, distance 2.5, azimuth 132, elevation -14, fovy 45)
*already cropped*: the 84 x 84 rays are those of pixels [25, 109) x [33, 117) of the
original's 168 x 168 render, so nothing is rendered and thrown away.

- ``"jax"`` (:mod:`jaxsafe.render.raycast`): pure ``jnp`` analytic ray casting of planes,
  spheres and boxes (plus visible sites, i.e. the red goal marker) with MuJoCo's lighting
  model; no extra dependency; jit/vmap/scan compatible and nestable under any vmap.
- ``"warp"`` (:mod:`jaxsafe.render.warp_backend`): MJX's batch renderer on MuJoCo Warp;
  needs ``pip install warp-lang``; the batch size is fixed at construction
  (``num_worlds``) and only a single vmap level is supported.

Host-side video of evaluation episodes with MuJoCo's CPU renderer: :mod:`.video`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax

from jaxsafe.render import camera
from jaxsafe.render.camera import Camera, thesis_camera

BACKENDS = ("jax", "warp")


def _as_data(state_or_data):
    """The ``mjx.Data`` of an ``EnvState`` (anything with ``.data`` and ``.obs``) or itself."""
    if hasattr(state_or_data, "data") and hasattr(state_or_data, "obs"):
        return state_or_data.data
    return state_or_data


@dataclass(frozen=True)
class Renderer:
    """A pixel renderer of one env's scene. Immutable; its functions are pure.

    Attributes:
        backend: ``"jax"`` or ``"warp"``.
        camera: the camera, including the crop.
        width: output columns ``W``.
        height: output rows ``H``.
        num_worlds: ``warp`` only: the batch size every render must have (else None).
        render_one: one ``EnvState`` or ``mjx.Data`` -> uint8[H, W, 3].
        render_many: several single states -> tuple of uint8[H, W, 3], rendered in order
            (for the warp backend the renders are token-ordered on the shared context).
        keepalive: objects that must outlive the functions (the warp render context).
    """

    backend: str
    camera: Camera
    width: int
    height: int
    num_worlds: int | None
    render_one: Callable[[Any], jax.Array]
    render_many: Callable[..., tuple[jax.Array, ...]]
    keepalive: Any = field(default=None, repr=False)

    def render(self, states_or_data) -> jax.Array:
        """Batched render: ``EnvState[E]`` or ``mjx.Data[E]`` -> uint8[E, H, W, 3]."""
        return jax.vmap(self.render_one)(states_or_data)


def scene_spec(env):
    """A fresh ``mujoco.MjSpec`` of the env's scene (Fetch envs rebuild their MJCF)."""
    import mujoco

    from jaxsafe.envs.fetch import FetchEnv, build_mjcf

    if isinstance(env, FetchEnv):
        return mujoco.MjSpec.from_string(
            build_mjcf(env.has_object, env.barrier_size, env.config.finger_condim)
        )
    raise TypeError(
        f"cannot rebuild the MJCF of {type(env).__name__}; pass spec=mujoco.MjSpec(...) of "
        "its scene to make_renderer(backend='warp')"
    )


def make_renderer(
    env,
    backend: str = "jax",
    width: int = 84,
    height: int = 84,
    *,
    cam: Camera | None = None,
    num_worlds: int | None = None,
    samples: int = 1,
    spec=None,
) -> Renderer:
    """Builds a renderer for ``env``'s scene.

    Args:
        env: a jaxsafe env (uses ``env.mj_model``; ``env.initial_gripper_xpos`` for the
            default camera).
        backend: ``"jax"`` (pure JAX, default) or ``"warp"`` (MuJoCo Warp; optional).
        width: output columns (84 in the thesis).
        height: output rows (84 in the thesis).
        cam: the camera; default :func:`camera.thesis_camera` of ``env``.
        num_worlds: ``warp`` only (required): the batch size of every render.
        samples: sub-pixel samples per axis (anti-aliasing; costs ``samples**2``).
        spec: ``warp`` only: a ``mujoco.MjSpec`` of the scene for non-Fetch envs.

    Raises:
        ValueError: unknown backend, or a missing/unused ``num_worlds``.
        ImportError: ``backend="warp"`` without ``warp-lang`` installed.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose one of {BACKENDS}")
    cam = thesis_camera(env) if cam is None else cam
    if backend == "jax":
        if num_worlds is not None:
            raise ValueError("num_worlds only applies to backend='warp' (jax renders any batch)")
        from jaxsafe.render.raycast import make_raycaster

        cast = make_raycaster(env.mj_model, cam, width, height, samples=samples)

        def render_one(state_or_data):
            return cast(_as_data(state_or_data))

        def render_many(*states):
            return tuple(render_one(s) for s in states)

        return Renderer("jax", cam, width, height, None, render_one, render_many)

    if num_worlds is None or num_worlds < 1:
        raise ValueError(
            "backend='warp' needs num_worlds (the fixed batch size the MuJoCo Warp render "
            "context is built for), e.g. num_worlds=num_envs"
        )
    from jaxsafe.render.warp_backend import make_warp_renderer

    wr = make_warp_renderer(
        scene_spec(env) if spec is None else spec, cam, width, height, num_worlds, samples
    )

    def warp_one(state_or_data):
        return wr.render_one(_as_data(state_or_data))

    def warp_many(*states):
        return wr.render_many(*(_as_data(s) for s in states))

    return Renderer("warp", cam, width, height, num_worlds, warp_one, warp_many, keepalive=wr)


__all__ = ["BACKENDS", "Camera", "Renderer", "camera", "make_renderer", "thesis_camera"]

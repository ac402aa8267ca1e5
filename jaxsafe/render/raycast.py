"""Pure-JAX renderer: analytic ray casting of the scene's primitive geoms.

One primary ray per pixel (or ``samples**2`` per pixel, averaged) is intersected with
every visible plane, sphere and box of the model at once (the Fetch scenes have five
geoms and one visible site, the red goal sphere), the nearest hit is shaded like MuJoCo's
classic OpenGL renderer (emission, then per light: ambient, Lambert diffuse and
Blinn-Phong specular; lights are the model's plus the headlight; no shadows, no textures,
no reflections), and missed rays get the skybox's mean colour.

Everything is ``jnp`` on fixed-shape arrays: the returned function renders one
``mjx.Data`` and composes with ``jax.jit`` and ``jax.vmap``. Only world poses
(``geom_xpos``/``geom_xmat``, ``site_xpos``/``site_xmat``) are read from the data, so it
must be after ``mjx.kinematics`` (every jaxsafe env state is).

The program is shaped for XLA's fusion: two elementwise passes over the rays (distances,
then shading) with one unrolled step per primitive; pass 1's result is a single int32
per ray (distance bits with the primitive index in the low bits), stored once
(:func:`_materialize`); and the three colour bytes of a pixel are packed into one uint32.
The straightforward versions (stacking per-primitive results and reducing over them,
stacking three float channels, two running selects) measured 3-10x slower on CPU.

Why not ``mjx.ray``: it returns distances but no surface normals (shading would need a
second pass), fails on models without materials, and a vmap of it over the 7,056 rays of
a frame (distances only) measured 2,500-4,000 frames/s per CPU core at 16 envs and
~1,000-1,800 at 64-256 envs, against 3,500-4,500 for this complete renderer at 16-256
envs (one XLA thread on a shared 2-core machine, 2026-12-12).

Shape letters: ``P`` rays (pixels x samples), ``G`` primitives of one kind, ``H``/``W``
output rows/columns.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxsafe.render import camera as camera_lib

_VISIBLE_GROUPS = (0, 1, 2)  # mjvOption's default geomgroup / sitegroup
_INF = 1e10
# MuJoCo's defaults for a geom or site without material (mjvGeom from mjv_addGeoms).
_DEFAULT_SPECULAR = 0.5
_DEFAULT_SHININESS = 0.5


def _prim_table(m: mujoco.MjModel) -> dict[str, list[tuple[str, int]]]:
    """Visible primitives by kind: lists of (source, index), source 'geom' or 'site'."""
    kinds: dict[str, list[tuple[str, int]]] = {"plane": [], "sphere": [], "box": []}
    names = {
        int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
        int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
        int(mujoco.mjtGeom.mjGEOM_BOX): "box",
    }
    for i in range(m.ngeom):
        if int(m.geom_group[i]) not in _VISIBLE_GROUPS or _geom_rgba(m, i)[3] <= 0:
            continue
        kind = names.get(int(m.geom_type[i]))
        if kind is None:
            raise NotImplementedError(
                f"the pure-JAX renderer supports plane, sphere and box geoms; geom "
                f"{m.geom(i).name!r} has type {mujoco.mjtGeom(m.geom_type[i]).name}. "
                "Use backend='warp' for other geoms."
            )
        kinds[kind].append(("geom", i))
    for i in range(m.nsite):
        if int(m.site_group[i]) not in _VISIBLE_GROUPS or m.site_rgba[i, 3] <= 0:
            continue
        kind = names.get(int(m.site_type[i]))
        if kind not in ("sphere", "box"):
            raise NotImplementedError(
                f"the pure-JAX renderer draws sphere and box sites; site {m.site(i).name!r} "
                f"has type {mujoco.mjtGeom(m.site_type[i]).name} (make it transparent, "
                "rgba alpha 0, to hide it)."
            )
        kinds[kind].append(("site", i))
    return kinds


def _geom_rgba(m: mujoco.MjModel, i: int) -> np.ndarray:
    mat = int(m.geom_matid[i])
    return np.asarray(m.mat_rgba[mat] if mat >= 0 else m.geom_rgba[i], np.float64)


def _appearance(m: mujoco.MjModel, source: str, i: int) -> np.ndarray:
    """float[6]: r, g, b, emission, specular, shininess exponent."""
    if source == "geom":
        rgba = _geom_rgba(m, i)
        mat = int(m.geom_matid[i])
    else:
        rgba = np.asarray(m.site_rgba[i], np.float64)
        mat = int(m.site_matid[i])
        if mat >= 0:
            rgba = np.asarray(m.mat_rgba[mat], np.float64)
    if mat >= 0:
        emission, spec, shin = m.mat_emission[mat], m.mat_specular[mat], m.mat_shininess[mat]
    else:
        emission, spec, shin = 0.0, _DEFAULT_SPECULAR, _DEFAULT_SHININESS
    # OpenGL's GL_SHININESS = 128 * MuJoCo shininess; keep >= 1 so pow() is smooth.
    return np.array([*rgba[:3], emission, spec, max(128.0 * shin, 1.0)])


def _lights(m: mujoco.MjModel, forward: np.ndarray) -> list[dict]:
    """Directional lights as dicts of float[3]: towards-light vector, ambient, diffuse,
    specular. The headlight shines along the camera's forward axis."""
    lights = []
    if m.vis.headlight.active:
        lights.append(
            {
                "to_light": -forward,
                "ambient": np.asarray(m.vis.headlight.ambient, np.float64),
                "diffuse": np.asarray(m.vis.headlight.diffuse, np.float64),
                "specular": np.asarray(m.vis.headlight.specular, np.float64),
            }
        )
    for i in range(m.nlight):
        if not m.light_active[i]:
            continue
        if int(m.light_bodyid[i]) != 0:
            raise NotImplementedError(
                f"light {m.light(i).name!r} is attached to a body; the pure-JAX renderer "
                "only supports lights fixed in the world."
            )
        if int(m.light_type[i]) != int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL):
            raise NotImplementedError(
                f"light {m.light(i).name!r} is not directional; the pure-JAX renderer only "
                "supports directional lights."
            )
        d = np.asarray(m.light_dir[i], np.float64)
        lights.append(
            {
                "to_light": -d / np.linalg.norm(d),
                "ambient": np.asarray(m.light_ambient[i], np.float64),
                "diffuse": np.asarray(m.light_diffuse[i], np.float64),
                "specular": np.asarray(m.light_specular[i], np.float64),
            }
        )
    return lights


def sky_color(m: mujoco.MjModel) -> np.ndarray:
    """float[3] in [0, 1]: mean colour of the model's skybox texture (black if none).

    The Fetch skybox is a near-uniform green gradient (rgb 0.44-0.46, 0.85-0.87,
    0.56-0.58), so one colour is within 2/255 of MuJoCo's sky everywhere.
    """
    for t in range(m.ntex):
        if int(m.tex_type[t]) == int(mujoco.mjtTexture.mjTEXTURE_SKYBOX):
            adr, w, h, nc = m.tex_adr[t], m.tex_width[t], m.tex_height[t], m.tex_nchannel[t]
            data = np.asarray(m.tex_data[adr : adr + w * h * nc]).reshape(-1, nc)
            return data[:, :3].mean(0) / 255.0
    return np.zeros(3)


def _byte_shifts() -> tuple[int, int, int]:
    """Bit shifts that put R, G, B into bytes 0, 1, 2 of a uint32 bitcast to uint8[4].

    The byte order of ``bitcast_convert_type`` is the device's; it is measured once on
    the default device (little-endian on x86, CUDA and TPU: shifts 0, 8, 16).
    """
    probe = np.asarray(jax.lax.bitcast_convert_type(jnp.uint32(0x03020100), jnp.uint8))
    return tuple(int(8 * np.nonzero(probe == k)[0][0]) for k in range(3))


def _materialize(x: jax.Array) -> jax.Array:
    """``x``, computed once and stored: a no-op minimum-reduction that XLA cannot fuse.

    XLA fuses cheap elementwise producers into *every* consumer. Without this, the ray
    tests of pass 1 were recomputed inside each of the ~6 shading fusions of pass 2, with
    each division stored separately to avoid recomputing it, which made 64-env batches
    2-3x slower per frame than 16-env ones on CPU. A reduction's output is never fused
    into its consumers, so it is written once. (``lax.optimization_barrier`` does not
    survive to XLA's fusion pass.)
    """
    cap = jnp.full_like(x, jnp.iinfo(x.dtype).max)
    return jnp.min(jnp.stack([x, cap], axis=-1), axis=-1)


def make_raycaster(
    mj_model: mujoco.MjModel,
    cam: camera_lib.Camera,
    width: int = 84,
    height: int = 84,
    samples: int = 1,
    output: str = "rgb",
) -> Callable:
    """Builds ``render(data) -> uint8[H, W, 3]`` for one ``mjx.Data`` of ``mj_model``.

    Args:
        mj_model: the CPU model; geom/site types, sizes, colours, lights and the skybox
            are read from it once (they are static in the Fetch tasks).
        cam: the camera (with its crop), e.g. :func:`camera.thesis_camera`.
        width: output columns ``W``.
        height: output rows ``H``.
        samples: sub-pixel samples per axis, averaged (1 = one ray per pixel centre;
            2 approximates MuJoCo's 4x multisampling at 4x the cost).
        output: ``"rgb"`` (uint8[H, W, 3]) or ``"segmentation"`` (int32[H, W]: the geom
            id seen at each pixel (its first sub-sample if ``samples > 1``), ``ngeom +
            site id`` for a site, -1 for sky).

    Returns:
        A pure function of one ``mjx.Data`` (jit- and vmap-compatible).

    Raises:
        NotImplementedError: a visible geom, site or light the caster does not support.
    """
    if width < 1 or height < 1 or samples < 1:
        raise ValueError(f"width, height and samples must be >= 1, got {width, height, samples}")
    if output not in ("rgb", "segmentation"):
        raise ValueError(f"output={output!r}; use 'rgb' or 'segmentation'")
    m = mj_model
    prims = _prim_table(m)
    origin_np, forward, _, _ = camera_lib.basis(cam)
    dirs_np = camera_lib.pixel_rays(cam, width, height, samples).reshape(-1, 3)
    lights = _lights(m, forward)

    # Rays as separate components: every operation below is elementwise on [P] arrays.
    ox, oy, oz = (float(v) for v in origin_np)
    dx, dy, dz = (jnp.asarray(dirs_np[:, k], jnp.float32) for k in range(3))
    order = [(k, s, i) for k in ("plane", "sphere", "box") for s, i in prims[k]]
    if not order:
        raise ValueError("the model has no visible plane, sphere or box")
    appearance = [_appearance(m, s, i) for _, s, i in order]
    sizes = [
        np.asarray(m.geom_size[i] if s == "geom" else m.site_size[i], np.float64)
        for _, s, i in order
    ]
    amb = np.stack([lt["ambient"] for lt in lights]).sum(0)

    def pose(data, source, i):
        xpos = data.geom_xpos if source == "geom" else data.site_xpos
        xmat = data.geom_xmat if source == "geom" else data.site_xmat
        return xpos[i].astype(jnp.float32), xmat[i].reshape(3, 3).astype(jnp.float32)

    # Pass 1 (distances): one closed-form ray test per primitive, kept as a running
    # minimum of (t, primitive index). Pass 2 (shading): the surface normal of the winning
    # primitive at the hit point, then the lights.

    def t_plane(pos, rot, size):
        nx, ny, nz = rot[0, 2], rot[1, 2], rot[2, 2]  # plane normal = local z
        denom = dx * nx + dy * ny + dz * nz
        num = (pos[0] - ox) * nx + (pos[1] - oy) * ny + (pos[2] - oz) * nz
        t = num / jnp.where(denom < 0, denom, -1.0)
        hx, hy, hz = ox - pos[0] + t * dx, oy - pos[1] + t * dy, oz - pos[2] + t * dz
        ok = (denom < 0) & (t > 0)
        # A plane's size 0 means infinite in that direction (MuJoCo).
        for axis in range(2):
            if size[axis] > 0:
                local = hx * rot[0, axis] + hy * rot[1, axis] + hz * rot[2, axis]
                ok = ok & (jnp.abs(local) <= float(size[axis]))
        return jnp.where(ok, t, _INF)

    def t_sphere(pos, rot, size):
        cx, cy, cz = ox - pos[0], oy - pos[1], oz - pos[2]
        b = dx * cx + dy * cy + dz * cz
        c = cx * cx + cy * cy + cz * cz - float(size[0]) ** 2
        disc = b * b - c
        t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
        return jnp.where((disc >= 0) & (t > 0), t, _INF)

    def t_box(pos, rot, size):
        rel = (ox - pos[0], oy - pos[1], oz - pos[2])
        t_near, t_far = None, None
        for a in range(3):
            o_a = rel[0] * rot[0, a] + rel[1] * rot[1, a] + rel[2] * rot[2, a]
            d_a = dx * rot[0, a] + dy * rot[1, a] + dz * rot[2, a]
            d_a = jnp.where(jnp.abs(d_a) < 1e-9, 1e-9, d_a)
            # Entry and exit of the slab |x_a| <= h: one division each, used once.
            h = float(size[a]) * jnp.sign(d_a)
            lo = (-h - o_a) / d_a
            hi = (h - o_a) / d_a
            t_near = lo if t_near is None else jnp.maximum(t_near, lo)
            t_far = hi if t_far is None else jnp.minimum(t_far, hi)
        return jnp.where((t_near <= t_far) & (t_near > 0), t_near, _INF)

    def n_plane(pos, rot, size, p):
        return rot[0, 2], rot[1, 2], rot[2, 2]

    def n_sphere(pos, rot, size, p):
        return tuple((p[k] - pos[k]) for k in range(3))  # normalised below

    def n_box(pos, rot, size, p):
        # The face the point lies on: the local axis with the largest |x_a| / half_a.
        rel = [p[k] - pos[k] for k in range(3)]
        local = [
            (rel[0] * rot[0, a] + rel[1] * rot[1, a] + rel[2] * rot[2, a]) / float(size[a])
            for a in range(3)
        ]
        mags = [jnp.abs(v) for v in local]
        pick_x = (mags[0] >= mags[1]) & (mags[0] >= mags[2])
        pick_y = (~pick_x) & (mags[1] >= mags[2])
        pick_z = (~pick_x) & (~pick_y)
        w = [
            jnp.where(pick, jnp.sign(v), 0.0)
            for pick, v in zip((pick_x, pick_y, pick_z), local, strict=True)
        ]
        return tuple(w[0] * rot[k, 0] + w[1] * rot[k, 1] + w[2] * rot[k, 2] for k in range(3))

    shifts = _byte_shifts()
    t_fns = {"plane": t_plane, "sphere": t_sphere, "box": t_box}
    n_fns = {"plane": n_plane, "sphere": n_sphere, "box": n_box}
    sky = sky_color(m)

    # The running minimum keeps one int32 per ray: the bits of the (positive) float
    # distance with the primitive index in its lowest mantissa bits. Positive floats
    # order like their bit patterns, so a plain integer minimum finds the nearest hit
    # and its primitive at once (relative distance error < 2**-(23 - id_bits), about
    # 1e-6 m here), and pass 1 has a single result to hand to pass 2.
    id_bits = max(1, int(np.ceil(np.log2(len(order) + 1))))
    id_mask = (1 << id_bits) - 1
    miss_key = int(np.float32(_INF).view(np.int32)) | id_mask

    def nearest(posed):
        """(t float32[P], primitive index int32[P], -1 for a miss)."""
        key = jnp.full(dx.shape, miss_key, jnp.int32)
        for g, ((kind, _, _), (pos, rot), size) in enumerate(zip(order, posed, sizes, strict=True)):
            t = t_fns[kind](pos, rot, size)
            bits = jax.lax.bitcast_convert_type(t, jnp.int32)
            key = jnp.minimum(key, (bits & ~id_mask) | g)
        key = _materialize(key)
        best_id = jnp.where((key | id_mask) == miss_key, -1, key & id_mask)
        best_t = jax.lax.bitcast_convert_type(key & ~id_mask, jnp.float32)
        return best_t, best_id

    if output == "segmentation":
        # Primitive index -> geom id, or ngeom + site id; -1 for the sky.
        ids_table = jnp.asarray([i if s == "geom" else m.ngeom + i for _, s, i in order], jnp.int32)

        def segment(data) -> jax.Array:
            _, best_id = nearest([pose(data, source, i) for _, source, i in order])
            seg = jnp.where(best_id >= 0, ids_table[jnp.maximum(best_id, 0)], -1)
            return seg.reshape(height * samples, width * samples)[::samples, ::samples]

        return segment

    def render(data) -> jax.Array:
        posed = [pose(data, source, i) for _, source, i in order]
        best_t, best_id = nearest(posed)
        hit = best_id >= 0
        t = jnp.where(hit, best_t, 0.0)
        p = (ox + t * dx, oy + t * dy, oz + t * dz)
        nx = ny = nz = jnp.zeros_like(dx)
        app = [jnp.zeros_like(dx) for _ in range(6)]
        for g, ((kind, _, _), (pos, rot), size) in enumerate(zip(order, posed, sizes, strict=True)):
            is_g = best_id == g
            n = n_fns[kind](pos, rot, size, p)
            nx, ny, nz = (
                jnp.where(is_g, n_k, old) for n_k, old in zip(n, (nx, ny, nz), strict=True)
            )
            app = [
                jnp.where(is_g, float(v), old) for v, old in zip(appearance[g], app, strict=True)
            ]
        inv_norm = jax.lax.rsqrt(jnp.maximum(nx * nx + ny * ny + nz * nz, 1e-18))
        nx, ny, nz = nx * inv_norm, ny * inv_norm, nz * inv_norm
        r, g_, b, emission, spec, shin = app
        terms = []
        for lt in lights:
            lx, ly, lz = (float(v) for v in lt["to_light"])
            n_dot_l = nx * lx + ny * ly + nz * lz
            # Blinn-Phong half vector with the viewer along -ray (local viewer).
            hx, hy, hz = lx - dx, ly - dy, lz - dz
            n_dot_h = (nx * hx + ny * hy + nz * hz) * jax.lax.rsqrt(hx * hx + hy * hy + hz * hz)
            lam = jnp.maximum(n_dot_l, 0.0)
            phong = jnp.where(n_dot_l > 0, jnp.maximum(n_dot_h, 0.0) ** shin, 0.0)
            terms.append((lam, phong))
        channels = []
        for k, base in enumerate((r, g_, b)):
            light = emission + float(amb[k])
            shine = jnp.zeros_like(dx)
            for lt, (lam, phong) in zip(lights, terms, strict=True):
                light = light + float(lt["diffuse"][k]) * lam
                shine = shine + float(lt["specular"][k]) * phong
            c = jnp.clip(base * light + spec * shine, 0.0, 1.0)
            channels.append(jnp.where(hit, c, float(sky[k])))
        if samples > 1:
            channels = [
                c.reshape(height, samples, width, samples).mean(axis=(1, 3)).reshape(-1)
                for c in channels
            ]
        # Pack the three bytes of a pixel into one uint32 and reinterpret it as 4 bytes:
        # a per-pixel expression XLA fuses into one loop. Stacking three float channels
        # instead made XLA recompute the whole shading per channel (7x slower on CPU).
        q = [jnp.round(c * 255.0).astype(jnp.uint32) for c in channels]
        packed = q[0] << shifts[0] | q[1] << shifts[1] | q[2] << shifts[2]
        rgba = jax.lax.bitcast_convert_type(packed, jnp.uint8)  # [P, 4]
        return rgba[:, :3].reshape(height, width, 3)

    return render

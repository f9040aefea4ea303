"""The ground under HAntR's MuJoCo model: the benchmark's terrains, and every one of them at once.

:func:`add_terrain` builds the ground of :func:`envs.hantr_model.make_mj_spec`:

``flat``
    A plane.
``rough``
    A heightfield of smooth value noise (:func:`rough_terrain_heights`), deterministic in
    ``rough_seed``, flat on a pad at the origin so that the ``home`` keyframe stands on it.
``slope``
    A plane inclined by ``slope_angle`` about the world y axis, rising towards +x.
``steps``
    A plane and a staircase of boxes rising towards +x, starting ``steps_start`` from the origin.
``mixed``
    Every terrain of a curriculum in one model (:class:`MixedTerrain`), overlapping at the
    origin: the floor, a slope plane, a heightfield geom with one asset per level, and a stepped
    pyramid built at the top level's rise: ``step_count`` square rings of ``step_length`` run
    around a flat centre ``steps_start`` from the origin, the outermost a landing reaching
    ``terrain_size`` (legged_gym's pyramid stairs), so that a robot sent in any direction
    climbs; along +x it is the benchmark's flight of steps. A simulation stands on one kind at
    one level through per-simulation fields of ``mujoco.batch``: ``geom_contype`` and
    ``geom_conaffinity`` (MuJoCo checks them at every collision) turn its ground's geoms on and
    the others off; ``geom_quat`` tilts the slope, ``geom_dataid`` picks the level's heightfield
    and ``geom_pos`` lowers the steps and places the heightfield. One geom per feature keeps the
    collision candidates close to those of a single terrain (a geom per level slowed every step
    by about a tenth). Moved geoms keep the bounding boxes compiled at the top level, which
    contain every lower level's surface, so the midphase never culls a contact it should keep.
    The geoms are compiled colliding (MuJoCo leaves a geom compiled with ``contype =
    conaffinity = 0`` out of collision detection for good); :func:`floor_only` turns all but
    the floor off in the compiled model. Each robot has a world of its own, so unlike a grid of
    tiles (legged_gym's terrain) there is no tile edge to walk off, and a change of level
    rewrites a few fields instead of moving the robot. MJX fixes the collision pairs when the
    model is put on the device, so ``mixed`` is for the CPU backend.

Every terrain geom has ``contype`` :data:`TERRAIN_BIT` and ``conaffinity`` :data:`ROBOT_BIT`
when it collides; robot geoms the reverse, so robot parts never collide with one another.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import mujoco
import numpy as np

TERRAINS: Final = ("flat", "rough", "slope", "steps", "mixed")
"""Values of :attr:`envs.hantr_model.ModelOptions.terrain`."""
KINDS: Final = ("flat", "rough", "slope", "steps")
"""The kinds of ground a simulation of the ``mixed`` terrain stands on, in table order."""

TERRAIN_BIT: Final = 1  # terrain contype; robots' conaffinity
ROBOT_BIT: Final = 2  # robots' contype; terrain conaffinity. Robot-robot pairs never match.
GROUP_TERRAIN: Final = 0
"""Geom group of every terrain geom."""

FLOOR_GEOM: Final = "floor"
TERRAIN_HFIELD: Final = "terrain"
"""Name of both the heightfield asset and its geom (``terrain="rough"``)."""
STEP_GEOM_PREFIX: Final = "step_"
SLOPE_GEOM: Final = "slope"
ROUGH_GEOM: Final = "rough"
"""``mixed``: the heightfield geom; its assets are ``rough_<level>``."""
ROUGH_FLOOR_GEOM: Final = "rough_floor"
"""``mixed``: the plane under the heightfields, at the lowest level's trough, so that a robot
walking past a heightfield's edge steps down less than its amplitude instead of falling."""
RING_SIDES: Final = ("px", "nx", "py", "ny")
"""``mixed``: the four boxes of a ring of the stepped pyramid, on the +x, -x, +y and -y sides."""

HFIELD_BASE: Final = 0.05
"""Thickness of the solid below the heightfield's lowest point [m]; only matters for objects
falling through, never reached by a standing robot."""
HFIELD_MAX_SAMPLES: Final = 2049
"""Largest heightfield side [samples]; 2049^2 floats is 16 MiB, beyond that MJX slows down."""

PARAMS: Final = ("slope_angle", "step_height", "rough_amplitude")
"""Columns of :attr:`MixedTerrain.params` and of the task's terrain parameters: the slope's
inclination [rad], the steps' rise [m] and the rough ground's peak-to-peak height [m]."""


def step_geom_names(count: int) -> tuple[str, ...]:
    """Names of the ``count`` step boxes of ``terrain="steps"``, lowest first."""
    return tuple(f"{STEP_GEOM_PREFIX}{i}" for i in range(count))


def pyramid_geom_names(count: int) -> tuple[str, ...]:
    """``mixed``: the boxes of the stepped pyramid, ring by ring.

    Box ``k`` belongs to ring ``k // 4``; each ring's sides come in :data:`RING_SIDES` order.
    """
    return tuple(f"ring_{i}_{side}" for i in range(count) for side in RING_SIDES)


def mixed_geom_names(kind: str, step_count: int) -> tuple[str, ...]:
    """Geoms of the ``mixed`` terrain that collide on ``kind``."""
    if kind == "flat":
        return (FLOOR_GEOM,)
    if kind == "rough":
        return (ROUGH_GEOM, ROUGH_FLOOR_GEOM)
    if kind == "slope":
        return (SLOPE_GEOM,)
    if kind == "steps":
        return (FLOOR_GEOM, *pyramid_geom_names(step_count))
    raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")


def rough_asset(level: int) -> str:
    """``mixed``: name of the heightfield asset of ``level``."""
    return f"rough_{level}"


def rough_terrain_heights(
    amplitude: float,
    feature_scale: float,
    seed: int,
    half_size: float,
    resolution: float,
    pad_radius: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Deterministic smooth value-noise terrain, flat (z = 0) on a pad around the origin.

    Uniform random heights on a coarse grid of spacing ``feature_scale`` (numpy's default
    generator seeded with ``seed``) are interpolated with a smoothstep (C1) bilinear blend,
    rescaled to span ``[-amplitude / 2, +amplitude / 2]``, then faded to 0 inside
    ``pad_radius`` (over one ``feature_scale``).

    Args:
        amplitude: peak-to-peak height [m].
        feature_scale: control-point spacing [m].
        seed: generator seed.
        half_size: the grid covers ``[-half_size, half_size]`` in x and y [m].
        resolution: grid spacing [m].
        pad_radius: radius of the flat pad at the origin [m].

    Returns:
        ``(x, y, z)``: x (n,), y (n,) sample coordinates [m] and heights ``z[row, col]`` (n, n)
        [m] with rows along y, as MuJoCo's heightfield data is laid out.
    """
    n = int(round(2.0 * half_size / resolution)) + 1
    x = np.linspace(-half_size, half_size, n)
    y = x.copy()
    rng = np.random.default_rng(seed)
    cells = int(math.ceil(2.0 * half_size / feature_scale)) + 1
    control = rng.uniform(0.0, 1.0, size=(cells + 1, cells + 1))

    def _cell(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = (v + half_size) / feature_scale
        i = np.clip(np.floor(u).astype(int), 0, cells - 1)
        t = u - i
        return i, t * t * (3.0 - 2.0 * t)  # smoothstep: C1 across cell borders

    iy, ty = _cell(y)
    ix, tx = _cell(x)
    c00 = control[np.ix_(iy, ix)]
    c01 = control[np.ix_(iy, ix + 1)]
    c10 = control[np.ix_(iy + 1, ix)]
    c11 = control[np.ix_(iy + 1, ix + 1)]
    tx, ty = tx[None, :], ty[:, None]
    noise = (c00 * (1 - tx) + c01 * tx) * (1 - ty) + (c10 * (1 - tx) + c11 * tx) * ty
    span = np.ptp(noise)
    z = (noise - noise.min()) / span - 0.5 if span > 0 else np.zeros_like(noise)
    z = z * amplitude
    radius = np.hypot(x[None, :], y[:, None])
    fade = np.clip((radius - pad_radius) / feature_scale, 0.0, 1.0)
    return x, y, z * fade * fade * (3.0 - 2.0 * fade)


def slope_quat(angle: Any, xp: Any = np) -> Any:
    """Orientation (w, x, y, z) of a plane rising by ``angle`` [rad] towards +x.

    A rotation by ``-angle`` about world y; over ``xp`` (numpy, or jax.numpy for a traced
    angle: the task's reset stands the robot on the slope with it).
    """
    half = -0.5 * angle
    return xp.array([xp.cos(half), 0.0, xp.sin(half), 0.0])


# --------------------------------------------------------------------------------------------
# Builders: ``opts`` is an envs.hantr_model.ModelOptions (read, never imported: that module
# imports this one)
# --------------------------------------------------------------------------------------------
def _collides(on: bool, opts: Any) -> dict[str, Any]:
    return {
        "contype": TERRAIN_BIT if on else 0,
        "conaffinity": ROBOT_BIT if on else 0,
        "friction": list(opts.terrain_friction),
        "group": GROUP_TERRAIN,
    }


def floor_only(model: mujoco.MjModel, opts: Any) -> None:
    """Turn the collisions of every ``mixed`` terrain geom but the floor off, in place."""
    names = {n for k in KINDS for n in mixed_geom_names(k, opts.step_count)} - {FLOOR_GEOM}
    ids = [_geom_id(model, n) for n in sorted(names)]
    model.geom_contype[ids] = 0
    model.geom_conaffinity[ids] = 0


_PLANE: Final = {"type": mujoco.mjtGeom.mjGEOM_PLANE, "size": [0.0, 0.0, 0.05], "material": "grid"}


def add_terrain(s: mujoco.MjSpec, opts: Any) -> None:
    """Add the ground of ``opts.terrain`` to the world of ``s``."""
    kw = _collides(True, opts)
    if opts.terrain == "slope":
        s.worldbody.add_geom(name=FLOOR_GEOM, quat=slope_quat(opts.slope_angle), **_PLANE, **kw)
        return
    if opts.terrain == "rough":
        _add_rough(s, opts, TERRAIN_HFIELD, opts.rough_amplitude, opts.rough_seed, kw)
        return
    s.worldbody.add_geom(name=FLOOR_GEOM, **_PLANE, **kw)  # flat, steps and mixed
    if opts.terrain == "steps":
        _add_steps(s, opts, kw)
    elif opts.terrain == "mixed":
        _add_mixed(s, opts)


def _top(values: tuple[float, ...]) -> int:
    """The level with the largest magnitude: what the ``mixed`` geoms are compiled at."""
    return max(range(len(values)), key=lambda lv: abs(values[lv]))


def _add_mixed(s: mujoco.MjSpec, opts: Any) -> None:
    on = _collides(True, opts)  # compiled colliding: floor_only turns them off afterwards
    amplitudes = opts.mixed_rough_amplitudes
    s.worldbody.add_geom(
        name=ROUGH_FLOOR_GEOM, pos=[0.0, 0.0, -0.5 * max(amplitudes)], **_PLANE, **on
    )
    angle = opts.mixed_slope_angles[_top(opts.mixed_slope_angles)]
    s.worldbody.add_geom(name=SLOPE_GEOM, quat=slope_quat(angle), **_PLANE, **on)
    lows = [
        # A seed per level: a robot promoted meets new ground, not the same bumps scaled.
        _rough_asset(s, opts, rough_asset(level), amplitude, opts.rough_seed + level)
        for level, amplitude in enumerate(amplitudes)
    ]
    top = _top(amplitudes)
    s.worldbody.add_geom(
        name=ROUGH_GEOM,
        type=mujoco.mjtGeom.mjGEOM_HFIELD,
        hfieldname=rough_asset(top),
        pos=[0.0, 0.0, lows[top]],
        material="grid",
        **on,
    )
    _add_pyramid(s, opts, opts.mixed_step_heights[_top(opts.mixed_step_heights)], on)


_STEP_RGBA: Final = [0.45, 0.42, 0.38, 1.0]


def _add_steps(s: mujoco.MjSpec, opts: Any, kw: dict[str, Any]) -> None:
    run = opts.step_length
    for i, name in enumerate(step_geom_names(opts.step_count)):
        top = (i + 1) * opts.step_height
        x0 = opts.steps_start + i * run
        s.worldbody.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[x0 + run / 2.0, 0.0, top / 2.0],
            size=[run / 2.0, opts.terrain_size, top / 2.0],
            rgba=_STEP_RGBA,
            **kw,
        )


def _add_pyramid(s: mujoco.MjSpec, opts: Any, rise: float, kw: dict[str, Any]) -> None:
    names = pyramid_geom_names(opts.step_count)
    for i in range(opts.step_count):
        inner = opts.steps_start + i * opts.step_length  # half width of the ring's hole
        last = i == opts.step_count - 1
        outer = (
            max(opts.terrain_size, inner + opts.step_length) if last else inner + opts.step_length
        )
        top, mid, half_run = (i + 1) * rise, 0.5 * (inner + outer), 0.5 * (outer - inner)
        # The x sides span the ring's whole width, the y sides fit between them.
        boxes = {
            "px": ([mid, 0.0], [half_run, outer]),
            "nx": ([-mid, 0.0], [half_run, outer]),
            "py": ([0.0, mid], [inner, half_run]),
            "ny": ([0.0, -mid], [inner, half_run]),
        }
        for k, side in enumerate(RING_SIDES):
            (x, y), (hx, hy) = boxes[side]
            s.worldbody.add_geom(
                name=names[4 * i + k],
                type=mujoco.mjtGeom.mjGEOM_BOX,
                pos=[x, y, top / 2.0],
                size=[hx, hy, top / 2.0],
                rgba=_STEP_RGBA,
                **kw,
            )


def _add_rough(
    s: mujoco.MjSpec, opts: Any, name: str, amplitude: float, seed: int, kw: dict[str, Any]
) -> None:
    low = _rough_asset(s, opts, name, amplitude, seed)
    s.worldbody.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_HFIELD,
        hfieldname=name,
        pos=[0.0, 0.0, low],
        material="grid",
        **kw,
    )


def _rough_heights(opts: Any, amplitude: float, seed: int) -> np.ndarray:
    return rough_terrain_heights(
        amplitude,
        opts.rough_feature_scale,
        seed,
        opts.terrain_size,
        opts.hfield_resolution,
        opts.spawn_pad_radius,
    )[2]


def _rough_asset(s: mujoco.MjSpec, opts: Any, name: str, amplitude: float, seed: int) -> float:
    """Add a heightfield asset of :func:`rough_terrain_heights`; returns its lowest height.

    That height [m] is where the geom goes: MuJoCo puts elevation 0 at the geom's origin.
    """
    z = _rough_heights(opts, amplitude, seed)
    low, span = float(z.min()), float(np.ptp(z))
    elevation = (z - low) / span if span > 0 else np.zeros_like(z)
    s.add_hfield(
        name=name,
        size=[opts.terrain_size, opts.terrain_size, max(span, 1e-6), HFIELD_BASE],
        nrow=z.shape[0],
        ncol=z.shape[1],
        userdata=elevation.ravel().tolist(),
    )
    return low


# --------------------------------------------------------------------------------------------
# Choosing a simulation's ground in the mixed terrain
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MixedTerrain:
    """The per-simulation model fields of a compiled ``mixed`` model on each kind and level.

    Attributes:
        geom_ids: (G,) every terrain geom of the model.
        fields: per ``mujoco.batch`` model field (``geom_contype``, ``geom_conaffinity``,
            ``geom_pos``, ``geom_quat``, ``geom_dataid``), its rows :attr:`geom_ids` on kind
            ``k`` (:data:`KINDS`) at level ``l``: (K, L, G, ...).
        params: (K, L, 3) the ground's :data:`PARAMS` on each kind and level (zero where a
            kind has no such feature): what the critic is told and how a reset tilts the robot.
    """

    geom_ids: np.ndarray
    fields: dict[str, np.ndarray]
    params: np.ndarray

    @classmethod
    def of(cls, model: mujoco.MjModel, opts: Any) -> MixedTerrain:
        """The table of a model compiled from ``opts`` (``terrain="mixed"``)."""
        if opts.terrain != "mixed":
            raise ValueError(f"MixedTerrain needs terrain='mixed', got {opts.terrain!r}")
        levels = len(opts.mixed_slope_angles)
        names = sorted({n for k in KINDS for n in mixed_geom_names(k, opts.step_count)})
        ids = np.array([_geom_id(model, n) for n in names])
        col = {n: i for i, n in enumerate(names)}
        shape = (len(KINDS), levels, len(names))
        on = np.zeros(shape, bool)
        pos = np.broadcast_to(model.geom_pos[ids], (*shape, 3)).copy()
        quat = np.broadcast_to(model.geom_quat[ids], (*shape, 4)).copy()
        dataid = np.broadcast_to(model.geom_dataid[ids], shape).copy()
        for k, kind in enumerate(KINDS):
            on[k, :, [col[n] for n in mixed_geom_names(kind, opts.step_count)]] = True
        slope, rough, steps = (KINDS.index(k) for k in ("slope", "rough", "steps"))
        for lv in range(levels):
            quat[:, lv, col[SLOPE_GEOM]] = slope_quat(opts.mixed_slope_angles[lv])
            dataid[:, lv, col[ROUGH_GEOM]] = _hfield_id(model, rough_asset(lv))
            z = _rough_heights(opts, opts.mixed_rough_amplitudes[lv], opts.rough_seed + lv)
            pos[:, lv, col[ROUGH_GEOM], 2] = z.min()
            # Each box stands on the floor at the top rise; lowering ring i by (i + 1) times the
            # difference puts its top at (i + 1) times this level's rise.
            built = opts.mixed_step_heights[_top(opts.mixed_step_heights)]
            for k, n in enumerate(pyramid_geom_names(opts.step_count)):
                ring = k // len(RING_SIDES)
                pos[:, lv, col[n], 2] -= (ring + 1) * (built - opts.mixed_step_heights[lv])
        params = np.zeros((len(KINDS), levels, len(PARAMS)))
        params[slope, :, 0] = opts.mixed_slope_angles
        params[steps, :, 1] = opts.mixed_step_heights
        params[rough, :, 2] = opts.mixed_rough_amplitudes
        fields = {
            "geom_contype": on * TERRAIN_BIT,
            "geom_conaffinity": on * ROBOT_BIT,
            "geom_pos": pos,
            "geom_quat": quat,
            "geom_dataid": dataid,
        }
        return cls(geom_ids=ids, fields=fields, params=params)

    @property
    def levels(self) -> int:
        """Levels of every kind."""
        return self.params.shape[1]

    def enabled(self, kind: int, level: int) -> np.ndarray:
        """The geoms of :attr:`geom_ids` that collide on ``kind`` at ``level``."""
        return self.geom_ids[self.fields["geom_contype"][kind, level] > 0]


def _hfield_id(model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, name)
    if i < 0:
        raise ValueError(f"the model has no heightfield {name!r}: compiled with terrain='mixed'?")
    return int(i)


def _geom_id(model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise ValueError(f"the model has no geom {name!r}: was it compiled with terrain='mixed'?")
    return int(i)

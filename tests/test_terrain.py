"""The mixed terrain and its curriculum: geometry per level, ground per slot, the level rule.

Numbers are checked against the curriculum's own definition (level ``l`` of ``L`` has
difficulty ``(l + 1) / L`` of each maximum) and against the physics: a robot on a slot collides
only with its slot's ground, and a reset on a slope stands the robot on it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import mujoco
import numpy as np
import pytest

from envs import hantr_model as hm
from envs import terrain
from envs.batch_env import BatchLocomotion
from envs.curriculum import TerrainCurriculum
from envs.locomotion import Locomotion, LocomotionConfig
from hantr_rl import spec

GEOMETRY_TOL = 1e-9
"""[m] or [rad]: positions and angles the builder computes in closed form."""
CLEARANCE_TOL = 1e-6
"""[m]: the reset's clearance, computed in float32 by the task and read back in float64."""
TILT_TOL = math.radians(2.0)
"""[rad]: a standing robot's torso follows the slope within the feet's compliance."""

CURRICULUM = TerrainCurriculum(levels=3, max_slope=math.radians(12.0))


def _mixed_config(**overrides: object) -> LocomotionConfig:
    return LocomotionConfig(**{"terrain": "mixed", "curriculum": CURRICULUM, **overrides})


def test_levels_grow_linearly_to_the_maxima() -> None:
    c = CURRICULUM
    np.testing.assert_allclose(c.difficulty, [1 / 3, 2 / 3, 1.0])
    opts = c.model_options()
    np.testing.assert_allclose(opts["mixed_slope_angles"], c.difficulty * c.max_slope)
    np.testing.assert_allclose(opts["mixed_step_heights"], c.difficulty * c.max_step_height)
    np.testing.assert_allclose(opts["mixed_rough_amplitudes"], c.difficulty * c.max_rough_amplitude)


def test_kinds_follow_the_proportions() -> None:
    kinds = TerrainCurriculum().assign_kinds(128, np.random.default_rng(0))
    # 0.2, 0.3, 0.25, 0.25 of 128 slots: 25.6, 38.4, 32, 32, by largest remainders.
    np.testing.assert_array_equal(np.bincount(kinds, minlength=4), [26, 38, 32, 32])


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("proportions", (0.5, 0.5, 0.5, 0.0)),
        ("levels", 0),
        ("start_level", 5),
        ("max_slope", math.radians(95.0)),
        ("promote_speed_error", 0.2),
    ],
)
def test_bad_curriculum_says_what_to_fix(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        TerrainCurriculum(**{field: value})


def test_level_rule() -> None:
    c = TerrainCurriculum(levels=3, promote_speed_error=0.05, demote_speed_error=0.1)
    level = np.array([0, 1, 2, 1, 1, 0, 2])
    timed_out = np.array([True, True, True, False, True, False, True])
    error = np.array([0.01, 0.05, 0.02, 0.01, 0.2, 0.3, 0.07])
    redraw = np.full(7, 1)
    # up, up, past the top -> redrawn, fell -> down, too slow -> down, clipped at 0, held
    expected = [1, 2, 1, 0, 0, 0, 2]
    np.testing.assert_array_equal(c.next_levels(level, timed_out, error, redraw), expected)


def test_compiled_mixed_model_collides_with_the_floor_only() -> None:
    opts = hm.ModelOptions(terrain="mixed", **CURRICULUM.model_options())
    m = hm.make_mj_model(opts)
    mixed = terrain.MixedTerrain.of(m, opts)
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, terrain.FLOOR_GEOM)
    colliding = mixed.geom_ids[m.geom_contype[mixed.geom_ids] > 0]
    np.testing.assert_array_equal(colliding, [floor])
    for level, amplitude in enumerate(opts.mixed_rough_amplitudes):
        assert m.hfield(terrain.rough_asset(level)).size[2] == pytest.approx(amplitude, rel=1e-6)


@pytest.fixture(scope="module")
def mixed_env() -> BatchLocomotion:
    """One slot per kind and level."""
    kinds, levels = len(terrain.KINDS), CURRICULUM.levels
    env = BatchLocomotion(kinds * levels, _mixed_config(), nthread=1, seed=0)
    env.terrain_kind[:] = np.repeat(np.arange(kinds), levels)
    env.terrain_level[:] = np.tile(np.arange(levels), kinds)
    env._apply_terrain(np.arange(env.num_envs))
    return env


def test_each_slot_has_its_levels_geometry(mixed_env: BatchLocomotion) -> None:
    env = mixed_env
    opts = env.task.model_options
    for i in range(env.num_envs):
        kind, level = terrain.KINDS[env.terrain_kind[i]], int(env.terrain_level[i])
        m = env.batch.get_model(i)
        if kind == "slope":
            quat = m.geom(terrain.SLOPE_GEOM).quat
            expected = terrain.slope_quat(opts.mixed_slope_angles[level])
            np.testing.assert_allclose(quat, expected, atol=GEOMETRY_TOL)
        if kind == "steps":
            rise = opts.mixed_step_heights[level]
            for k, name in enumerate(terrain.pyramid_geom_names(opts.step_count)):
                g = m.geom(name)
                ring = k // len(terrain.RING_SIDES)
                assert g.pos[2] + g.size[2] == pytest.approx((ring + 1) * rise, abs=GEOMETRY_TOL)
        if kind == "rough":
            g = m.geom(terrain.ROUGH_GEOM)
            hf = m.hfield(terrain.rough_asset(level))
            assert g.dataid == hf.id
            # Lowest and highest surface points: -amplitude / 2 and +amplitude / 2.
            half = 0.5 * opts.mixed_rough_amplitudes[level]
            assert g.pos[2] == pytest.approx(-half, abs=1e-6)
            assert g.pos[2] + hf.size[2] == pytest.approx(half, abs=1e-6)


def _contacts(env: BatchLocomotion, i: int) -> set[int]:
    m = env.batch.get_model(i)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = env.batch.bind("qpos")[i], env.batch.bind("qvel")[i]
    mujoco.mj_forward(m, d)
    return {int(g) for c in d.contact[: d.ncon] for g in (c.geom1, c.geom2)}


def test_each_slot_stands_on_its_own_ground(mixed_env: BatchLocomotion) -> None:
    env = mixed_env
    env.reset()
    env.set_command(np.zeros(3))
    for _ in range(25):  # 0.5 s standing: every foot down
        env.set_command(np.zeros(3))
        res = env.step(np.zeros((env.num_envs, env.task.action_size)))
    assert not res.done.any()
    mixed = env.task.mixed
    slope = terrain.KINDS.index("slope")
    for i in range(env.num_envs):
        k, lv = env.terrain_kind[i], env.terrain_level[i]
        touched = _contacts(env, i) & set(mixed.geom_ids.tolist())
        allowed = set(mixed.enabled(k, lv).tolist())
        assert touched and touched <= allowed, (terrain.KINDS[k], lv, touched, allowed)
        quat = env.batch.bind("qpos")[i, 3:7]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        tilt = math.acos(np.clip(rot.reshape(3, 3)[2, 2], -1.0, 1.0))
        expected = mixed.params[k, lv, 0] if k == slope else 0.0
        assert tilt == pytest.approx(expected, abs=TILT_TOL), (terrain.KINDS[k], lv)


@pytest.mark.parametrize("angle_deg", [10.0, 15.0])
def test_reset_stands_the_robot_on_a_slope(angle_deg: float) -> None:
    angle = math.radians(angle_deg)
    task = Locomotion(LocomotionConfig(terrain="slope", slope_angle=angle))
    m = task.mj_model
    d = mujoco.MjData(m)
    normal = np.array([-math.sin(angle), 0.0, math.cos(angle)])
    for seed in range(4):
        _, qpos, _ = task.reset(jax.random.PRNGKey(seed))
        d.qpos[:] = np.asarray(qpos, np.float64)
        mujoco.mj_forward(m, d)
        soles = d.site_xpos[task.idx.foot_site_id] @ normal - spec.FOOTTIP_RADIUS
        clearance = task.config.init_clearance
        assert soles.min() == pytest.approx(clearance, abs=CLEARANCE_TOL)
        assert d.ncon == 0
        torso_z = np.zeros(9)
        mujoco.mju_quat2Mat(torso_z, d.qpos[3:7])
        np.testing.assert_allclose(torso_z.reshape(3, 3)[:, 2], normal, atol=1e-6)


def test_curriculum_promotes_and_a_resumed_backend_keeps_the_levels() -> None:
    easy = dataclasses.replace(CURRICULUM, promote_speed_error=10.0, demote_speed_error=10.0)
    cfg = _mixed_config(curriculum=easy, episode_length=3)
    env = BatchLocomotion(8, cfg, nthread=1, seed=1)
    env.reset()
    for _ in range(3):
        res = env.step(np.zeros((8, env.task.action_size)))
    assert res.truncated.all()
    np.testing.assert_array_equal(env.terrain_level, 1)  # everyone timed out: one level up
    state = env.state_dict()
    again = BatchLocomotion(8, cfg, nthread=1, seed=1)
    np.testing.assert_array_equal(again.terrain_kind, env.terrain_kind)
    again.load_state_dict(state)
    np.testing.assert_array_equal(again.terrain_level, env.terrain_level)
    np.testing.assert_array_equal(
        again.batch.expanded("geom_contype"), env.batch.expanded("geom_contype")
    )
    stats = again.curriculum_stats()
    kinds = {terrain.KINDS[k] for k in env.terrain_kind}
    assert set(stats) == {f"{k}_{s}" for k in kinds for s in ("level", "speed_error")}
    assert all(stats[f"{k}_level"] == 1.0 for k in kinds)


def test_mjx_refuses_the_mixed_terrain() -> None:
    from envs.mjx_env import MjxLocomotion

    with pytest.raises(ValueError, match="CPU backend"):
        MjxLocomotion(_mixed_config())

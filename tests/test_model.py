"""Tests of the generated MuJoCo model :mod:`envs.hantr_model` against spec and kinematics."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from envs import hantr_model as hm
from envs.servo import servo_torque
from envs.terrain import KINDS
from hantr_rl import kinematics_np, spec

FOOT_TOL = 1e-6
"""Foot site vs kinematic foottip [m]: both are the same D-H product in float64."""
FRAME_TOL = 1e-9
"""Joint anchors [m] and axes [-] vs the D-H frames."""
MASS_REL_TOL = 0.01
"""Total mass vs the payload presets, relative (the brief's 1 %; the model is exact by design)."""
STAND_TOL = 0.005
"""Simulated vs kinematic standing height [m]. The AX-12A's compliance lets the Femur sag under
the leg's share of the weight: about 0.26 N m over kp = 9.2 N m/rad is 0.03 rad, which lowers
the torso by about 2 mm through the 71 mm Femur-to-foot lever; contact penetration adds well
under 1 mm. 5 mm covers both with margin and still catches a wrong foot radius (10 mm)."""
DROP_HEIGHT = 0.005
"""How far above the touching height the robot is released [m]."""
STAND_SECONDS = 1.0
"""Simulated time of the standing tests [s]: the drop settles within about 0.2 s."""
RANDOM_POSES = 16


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return hm.make_mj_model()


@pytest.fixture(scope="module")
def idx(model: mujoco.MjModel) -> hm.ModelIndices:
    return hm.model_indices(model)


def _random_state(
    model: mujoco.MjModel, idx: hm.ModelIndices, rng: np.random.Generator
) -> tuple[mujoco.MjData, np.ndarray]:
    """Data at a random torso pose and random joint angles within Table 4, and those angles."""
    data = mujoco.MjData(model)
    q = rng.uniform(spec.JOINT_LOWER, spec.JOINT_UPPER, size=(spec.NUM_LEGS, spec.JOINTS_PER_LEG))
    quat = rng.normal(size=4)
    adr = idx.free_qpos_adr
    data.qpos[adr : adr + 3] = rng.uniform(-1.0, 1.0, 3)
    data.qpos[adr + 3 : adr + 7] = quat / np.linalg.norm(quat)
    data.qpos[idx.qpos_adr] = q.ravel()
    mujoco.mj_kinematics(model, data)
    return data, q


def _in_torso(data: mujoco.MjData, idx: hm.ModelIndices, world: np.ndarray) -> np.ndarray:
    """World points (..., 3) in the torso frame R0."""
    rot = data.xmat[idx.torso_body_id].reshape(3, 3)
    return (world - data.xpos[idx.torso_body_id]) @ rot


def _in_torso_dir(data: mujoco.MjData, idx: hm.ModelIndices, world: np.ndarray) -> np.ndarray:
    return world @ data.xmat[idx.torso_body_id].reshape(3, 3)


def test_foot_sites_match_leg_dkt(model: mujoco.MjModel, idx: hm.ModelIndices) -> None:
    rng = np.random.default_rng(0)
    for _ in range(RANDOM_POSES):
        data, q = _random_state(model, idx, rng)
        sites = _in_torso(data, idx, data.site_xpos[idx.foot_site_id])
        for leg in hm.LEGS:
            expected = kinematics_np.leg_dkt(q[leg], leg)
            np.testing.assert_allclose(sites[leg], expected, atol=FOOT_TOL, rtol=0)


def test_joint_anchors_and_axes_match_leg_frames(
    model: mujoco.MjModel, idx: hm.ModelIndices
) -> None:
    rng = np.random.default_rng(1)
    for _ in range(RANDOM_POSES):
        data, q = _random_state(model, idx, rng)
        anchors = _in_torso(data, idx, data.xanchor[idx.joint_id]).reshape(6, 4, 3)
        axes = _in_torso_dir(data, idx, data.xaxis[idx.joint_id]).reshape(6, 4, 3)
        for leg in hm.LEGS:
            frames = kinematics_np.leg_frames(q[leg], leg)[: spec.JOINTS_PER_LEG]
            np.testing.assert_allclose(anchors[leg], frames[:, :3, 3], atol=FRAME_TOL, rtol=0)
            np.testing.assert_allclose(axes[leg], frames[:, :3, 2], atol=FRAME_TOL, rtol=0)


def test_joints_ranges_and_actuators(model: mujoco.MjModel, idx: hm.ModelIndices) -> None:
    assert model.nu == spec.NUM_JOINTS
    assert np.all(model.jnt_type[idx.joint_id] == mujoco.mjtJoint.mjJNT_HINGE)
    assert np.all(model.jnt_limited[idx.joint_id])
    ranges = model.jnt_range[idx.joint_id].reshape(6, 4, 2)
    np.testing.assert_allclose(ranges[..., 0], np.broadcast_to(spec.JOINT_LOWER, (6, 4)))
    np.testing.assert_allclose(ranges[..., 1], np.broadcast_to(spec.JOINT_UPPER, (6, 4)))
    # Actuator i drives joint i (canonical order, servo ID = 4 l + j).
    np.testing.assert_array_equal(model.actuator_trnid[idx.actuator_id, 0], idx.joint_id)
    np.testing.assert_allclose(model.actuator_ctrlrange[idx.actuator_id, 1], spec.AX12_STALL_TORQUE)
    np.testing.assert_allclose(model.dof_armature[idx.dof_adr], hm.ModelOptions().armature)
    for i, name in enumerate(hm.JOINT_NAMES):
        leg, joint = spec.leg_joint_of(i)
        assert name == f"{spec.JOINT_NAMES[joint]}_{leg}"


def test_position_actuator_alternative() -> None:
    m = hm.make_mj_model(actuator="position")
    ix = hm.model_indices(m)
    assert np.all(m.actuator_biastype[ix.actuator_id] == mujoco.mjtBias.mjBIAS_AFFINE)
    np.testing.assert_allclose(m.actuator_gainprm[ix.actuator_id, 0], hm.ModelOptions().position_kp)
    np.testing.assert_allclose(m.actuator_forcerange[ix.actuator_id, 1], spec.AX12_STALL_TORQUE)
    np.testing.assert_allclose(m.key(hm.KEY_HOME).ctrl, 0.0)


@pytest.mark.parametrize(
    ("payload", "extra", "expected"),
    [
        ("as_built", 0.0, spec.MASS_AS_BUILT),
        ("autonomous", 0.0, spec.MASS_AUTONOMOUS),
        ("as_built", 0.5, spec.MASS_AS_BUILT + 0.5),
    ],
)
def test_total_mass_matches_presets(payload: str, extra: float, expected: float) -> None:
    m = hm.make_mj_model(payload=payload, extra_payload_kg=extra)
    ix = hm.model_indices(m)
    assert m.body_subtreemass[ix.torso_body_id] == pytest.approx(expected, rel=MASS_REL_TOL)


def test_link_masses_come_from_table_2(model: mujoco.MjModel, idx: hm.ModelIndices) -> None:
    budget = hm.mass_budget()
    link_mass = model.body_mass[idx.link_body_id]
    for j, name in enumerate(spec.JOINT_NAMES):
        np.testing.assert_allclose(link_mass[:, j], budget[name])
    servo = spec.MASS["servo_ax12a"]
    # Coxa Bracket alone; two servos ride the Trochanter; the Tibia servo rides the Femur.
    assert budget["coxa"] == pytest.approx(spec.MASS["coxa_bracket"])
    assert budget["trochanter"] > 2 * servo > budget["femur"] > servo > budget["tibia"]
    assert model.body_mass[idx.torso_body_id] == pytest.approx(budget["torso"])


def _stand(model: mujoco.MjModel, idx: hm.ModelIndices, key: str) -> mujoco.MjData:
    """Release the robot DROP_HEIGHT above keyframe ``key``, servos holding its joint angles."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(key).id)
    data.qpos[idx.free_qpos_adr + 2] += DROP_HEIGHT
    goal = data.qpos[idx.qpos_adr].copy()
    motor = model.actuator_biastype[idx.actuator_id[0]] == mujoco.mjtBias.mjBIAS_NONE
    for _ in range(int(round(STAND_SECONDS / model.opt.timestep))):
        if motor:
            data.ctrl[idx.actuator_id] = servo_torque(
                goal, data.qpos[idx.qpos_adr], data.qvel[idx.dof_adr]
            )
        mujoco.mj_step(model, data)
    return data


def _torso_contacts(data: mujoco.MjData, idx: hm.ModelIndices) -> int:
    geoms = data.contact.geom[: data.ncon]
    return int(np.sum(np.any(geoms == idx.torso_geom_id, axis=1)))


def test_home_pose_stands_at_kinematic_height(model: mujoco.MjModel, idx: hm.ModelIndices) -> None:
    predicted = -kinematics_np.leg_dkt(np.zeros(4), 0)[2] + spec.FOOTTIP_RADIUS
    assert hm.home_torso_height() == pytest.approx(predicted)
    assert model.key(hm.KEY_HOME).qpos[idx.free_qpos_adr + 2] == pytest.approx(predicted)
    data = _stand(model, idx, hm.KEY_HOME)
    z = data.qpos[idx.free_qpos_adr + 2]
    assert abs(z - predicted) < STAND_TOL, f"torso at {z:.4f} m, kinematics {predicted:.4f} m"
    assert np.all(data.sensordata[idx.touch_adr] > 0.0)
    # The feet carry the whole weight, shared equally by symmetry.
    weight = model.body_subtreemass[idx.torso_body_id] * -model.opt.gravity[2]
    assert data.sensordata[idx.touch_adr].sum() == pytest.approx(weight, rel=0.02)
    assert _torso_contacts(data, idx) == 0
    # Level and at rest: the IMU reads gravity's reaction and an upright z axis.
    np.testing.assert_allclose(data.sensordata[idx.zaxis_adr], [0, 0, 1], atol=1e-3)
    np.testing.assert_allclose(data.sensordata[idx.accel_adr], [0, 0, 9.81], atol=0.05)
    np.testing.assert_allclose(data.sensordata[idx.gyro_adr], 0.0, atol=1e-2)


def test_position_actuators_also_stand() -> None:
    m = hm.make_mj_model(actuator="position")
    ix = hm.model_indices(m)
    data = _stand(m, ix, hm.KEY_HOME)
    assert abs(data.qpos[ix.free_qpos_adr + 2] - hm.home_torso_height()) < STAND_TOL
    assert np.all(data.sensordata[ix.touch_adr] > 0.0)


def test_sit_pose_rests_torso_and_feet_on_ground(
    model: mujoco.MjModel, idx: hm.ModelIndices
) -> None:
    key = model.key(hm.KEY_SIT)
    q = key.qpos[idx.qpos_adr].reshape(6, 4)
    assert np.all(q >= spec.JOINT_LOWER + hm.SIT_LIMIT_CLEARANCE - 1e-12)
    assert np.all(q <= spec.JOINT_UPPER - hm.SIT_LIMIT_CLEARANCE + 1e-12)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, key.id)
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(
        data.site_xpos[idx.foot_site_id][:, 2], spec.FOOTTIP_RADIUS, atol=1e-6
    )
    g = idx.torso_geom_id
    mesh = model.geom_dataid[g]
    start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    verts = model.mesh_vert[start : start + count] @ data.geom_xmat[g].reshape(3, 3).T
    assert np.min(verts[:, 2] + data.geom_xpos[g][2]) == pytest.approx(0.0, abs=1e-6)


def test_slope_home_feet_touch_the_incline() -> None:
    angle = 0.3
    m = hm.make_mj_model(terrain="slope", slope_angle=angle)
    ix = hm.model_indices(m)
    data = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, data, m.key(hm.KEY_HOME).id)
    mujoco.mj_kinematics(m, data)
    normal = np.array([-math.sin(angle), 0.0, math.cos(angle)])
    heights = data.site_xpos[ix.foot_site_id] @ normal  # the plane passes through the origin
    np.testing.assert_allclose(heights, spec.FOOTTIP_RADIUS, atol=1e-9)


@pytest.mark.parametrize("terrain", KINDS)
def test_every_terrain_builds_and_mjx_accepts_it(terrain: str) -> None:
    from mujoco import mjx

    m = hm.make_mj_model(terrain=terrain)
    names = {m.geom(i).name for i in range(m.ngeom)}
    expected = {
        "flat": {hm.FLOOR_GEOM},
        "rough": {hm.TERRAIN_HFIELD},
        "slope": {hm.FLOOR_GEOM},
        "steps": {hm.FLOOR_GEOM, *hm.step_geom_names(hm.ModelOptions().step_count)},
    }[terrain]
    assert expected <= names
    mjx.put_model(m)


def test_rough_terrain_is_deterministic_with_flat_pad() -> None:
    args = {"amplitude": 0.04, "feature_scale": 0.2, "half_size": 1.0, "resolution": 0.05}
    x, y, z = hm.rough_terrain_heights(seed=3, pad_radius=0.3, **args)
    _, _, z_again = hm.rough_terrain_heights(seed=3, pad_radius=0.3, **args)
    _, _, z_other = hm.rough_terrain_heights(seed=4, pad_radius=0.3, **args)
    np.testing.assert_array_equal(z, z_again)
    assert not np.allclose(z, z_other)
    assert z.shape == (y.size, x.size)
    assert np.ptp(z) <= args["amplitude"] + 1e-12
    pad = np.hypot(x[None, :], y[:, None]) <= 0.3
    np.testing.assert_allclose(z[pad], 0.0)
    m1 = hm.make_mj_model(terrain="rough", rough_seed=5)
    m2 = hm.make_mj_model(terrain="rough", rough_seed=5)
    np.testing.assert_array_equal(m1.hfield_data, m2.hfield_data)


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("terrain", "lava"),
        ("payload", "heavy"),
        ("actuator", "velocity"),
        ("solver", "pgs"),
        ("foot_condim", 2),
        ("timestep", 0.0),
        ("rough_amplitude", -0.1),
        ("slope_angle", math.pi / 2),
        ("extra_payload_kg", -5.0),
        ("foot_friction", (1.0, 0.0)),
        ("tibia_tube_length", 1.0),
        ("rough_seed", 1.5),
        ("shin_collision", "yes"),
    ],
)
def test_bad_options_raise_naming_the_option(option: str, value: object) -> None:
    with pytest.raises(ValueError, match=option):
        hm.make_mj_model(**{option: value})


def test_unknown_option_raises_naming_it() -> None:
    with pytest.raises(ValueError, match="terrian"):
        hm.make_mj_model(terrian="flat")


def test_model_indices_are_canonical(model: mujoco.MjModel, idx: hm.ModelIndices) -> None:
    assert idx.qpos_adr.shape == idx.dof_adr.shape == idx.actuator_id.shape == (spec.NUM_JOINTS,)
    assert np.all(np.diff(idx.qpos_adr) > 0)  # leg-major body order gives increasing addresses
    names = [model.joint(i).name for i in idx.joint_id]
    assert names == list(hm.JOINT_NAMES)
    assert [model.sensor(n).adr[0] for n in hm.TOUCH_SENSOR_NAMES] == list(idx.touch_adr)
    assert idx.quat_adr.size == 4 and idx.zaxis_adr.size == 3


def test_rough_heightfield_matches_generated_heights() -> None:
    opts = hm.ModelOptions(terrain="rough", rough_seed=2)
    m = hm.make_mj_model(opts)
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)
    x, y, z = hm.rough_terrain_heights(
        opts.rough_amplitude,
        opts.rough_feature_scale,
        opts.rough_seed,
        opts.terrain_size,
        opts.hfield_resolution,
        opts.spawn_pad_radius,
    )
    rng = np.random.default_rng(0)
    terrain_only = np.zeros(mujoco.mjNGROUP, np.uint8)
    terrain_only[hm.GROUP_TERRAIN] = 1
    hit = np.zeros(1, np.int32)
    for row, col in rng.integers(0, x.size, size=(32, 2)):
        start = np.array([x[col], y[row], 1.0])
        dist = mujoco.mj_ray(m, data, start, np.array([0.0, 0.0, -1.0]), terrain_only, 1, -1, hit)
        assert 1.0 - dist == pytest.approx(z[row, col], abs=1e-6)

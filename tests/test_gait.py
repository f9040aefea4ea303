"""The seamless tripod gait (thesis 4.2.2) with fixed-threshold strike detection (thesis 4.2).

Covers the JAX gait against its numpy twin step by step (replaying servo readings recorded in
the simulator, strikes included), jit + vmap over a batch of different parameters, the gait's
geometry with perfect tracking, strike freezing, parameter validation, and the gait walking the
simulated robot (CPU batch backend, and a short MJX rollout) on flat and rough ground.

Tolerances and floors:

- ``ATOL_Q_TWIN``: JAX (float64) against numpy joint goals [rad]; the same formulas in the same
  order, so only XLA's fused arithmetic differs (about 1e-15 in practice).
- ``MIN_PROGRESS``: torso travel along the commanded direction, as a fraction of the nominal
  support speed times the duration. The simulated robot travels about 1.1 to 1.3 times the
  nominal (segment C's backstep pushes while in contact); 0.6 leaves room for slips and for
  the servo model's calibration, and still fails a gait that walks the wrong way or stalls.
- ``MAX_DRIFT``: sideways travel as a fraction of the nominal travel.
- ``TURN_RATE_RTOL``: the torso's yaw rate against the turning gait's ``yaw_rate`` in the
  simulator, relative. Measured 0.330 rad/s for 0.3 walking and -0.303 for -0.3 treading in
  place (seed 3, 5 s after a 1 s warm-up); 0.25 fails a gait that does not turn or turns the
  wrong way.
- ``MIN_PRECISION``: fraction of detected strikes with the foot truly in contact; with Table 6's
  threshold at 0.5 m/s the simulator gives about 0.99 (measured when this test was written).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import gait_policy as gp
from envs.batch_env import BatchLocomotion
from envs.locomotion import Locomotion, LocomotionConfig, default_config
from envs.mjx_env import MjxLocomotion
from hantr_rl import gait, gait_np, metrics, spec
from hantr_rl import kinematics_np as kn
from hantr_rl.config import override
from hantr_rl.gait import DESCEND, JOINED, RISE, SUPPORT, TRAVEL, GaitParams

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

ATOL_Q_TWIN = 1e-6  # [rad]
ATOL_GEOM = 1e-9  # [m] open-loop geometry in float64
MIN_PROGRESS = 0.6
MAX_DRIFT = 0.35
MIN_PRECISION = 0.8
TURN_RATE = 0.3  # [rad/s]
TURN_RATE_RTOL = 0.25
TREAD_MAX_TRAVEL = 0.05  # [m] torso travel of the gait turning on the spot over the run
MIN_DETECTIONS = 10  # per rollout of the strike test, so that the precision means something
SIM_STEPS = 300  # 6 s at the environment's 50 Hz
ROUGH_STEPS = 250
STRIKE_SPEED = 0.5  # [m/s] a Table 6 speed at which the simulated servos trigger it reliably
DIRECTIONS_DEG = (0.0, 90.0, 210.0)
STRIKE_DIRECTIONS_DEG = (45.0, 270.0)
WALK_ENVS = [0, 1, 2, 5]
STRIKE_ENVS = [3, 4]
NON_ADAPTIVE_ENV = 5


# --------------------------------------------------------------------------------------------
# Shared simulations (module scope: built and run once)
# --------------------------------------------------------------------------------------------
def _config(**kw) -> LocomotionConfig:
    return override(default_config(), {"action_mode": "joint_absolute", **kw})


@pytest.fixture(scope="module")
def flat_run():
    """Six gaits on flat ground, see WALK_ENVS, STRIKE_ENVS and NON_ADAPTIVE_ENV.

    The default gait in three directions, Table 6 at 0.5 m/s in two more, one non-adaptive.
    """
    env = BatchLocomotion(6, config=_config(), nthread=1, seed=1)
    params = (
        [GaitParams(direction=math.radians(a)) for a in DIRECTIONS_DEG]
        + [
            GaitParams(direction=math.radians(a), foottip_speed=STRIKE_SPEED)
            for a in STRIKE_DIRECTIONS_DEG
        ]
        + [GaitParams(direction=math.radians(300.0), mode="non_adaptive")]
    )
    return env, params, gp.rollout(env, params, SIM_STEPS)


@pytest.fixture(scope="module")
def rough_run():
    env = BatchLocomotion(2, config=_config(terrain="rough"), nthread=1, seed=2)
    params = [GaitParams(direction=math.radians(a)) for a in (30.0, 240.0)]
    return gp.rollout(env, params, ROUGH_STEPS)


def _perfect_tracking(step_fn, arrays, state, n, inject=None):
    """Drive a gait open loop: the servos reach every goal (present = goal, in ticks)."""
    goal = spec.rad_to_ticks(np.asarray(state.q_goal)).astype(float)
    out = []
    for k in range(n):
        present = goal.copy()
        g = goal.copy()
        if inject is not None:
            g = g + inject(k, state)
        state, q, info = step_fn(arrays, state, present, g)
        out.append((state, np.asarray(q), info))
        goal = spec.rad_to_ticks(np.asarray(q)).astype(float)
    return out


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------
def test_defaults_match_environment_home_pose_and_period(flat_run):
    env, _, _ = flat_run
    p = GaitParams()
    np.testing.assert_allclose(p.footprints(), np.asarray(env.task.home_feet), atol=1e-7)
    assert p.control_period == LocomotionConfig().ctrl_dt
    assert p.resolved_body_height == pytest.approx(env.task.nominal_height, abs=1e-7)


def test_threshold_defaults_to_table6_interpolated():
    for v, ticks in zip(spec.STRIKE_THRESHOLD_SPEEDS, spec.STRIKE_THRESHOLD_TICKS, strict=True):
        assert GaitParams(foottip_speed=float(v)).resolved_threshold_ticks == pytest.approx(ticks)
    v0, v1 = spec.STRIKE_THRESHOLD_SPEEDS[1:3]
    t0, t1 = spec.STRIKE_THRESHOLD_TICKS[1:3]
    mid = GaitParams(foottip_speed=float(0.5 * (v0 + v1))).resolved_threshold_ticks
    assert mid == pytest.approx(0.5 * (t0 + t1))
    assert GaitParams(threshold_ticks=12.0).resolved_threshold_ticks == 12.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"stride": -0.01}, "stride must be >= 0"),
        ({"lift_height": 0.0}, "lift_height must be > 0"),
        ({"foottip_speed": 0.0}, "foottip_speed must be > 0"),
        ({"direction": math.nan}, "direction must be finite"),
        ({"mode": "fast"}, "mode must be one of"),
        ({"threshold_ticks": -3.0}, "threshold_ticks must be > 0"),
        ({"control_period": 0.0}, "control_period must be > 0"),
        ({"foot_orientation": (0.0, 0.0, 0.0)}, "foot_orientation"),
        ({"stride": "long"}, "stride must be a number"),
        ({"foottip_speed": 2.0}, "must be below lift_height"),
        ({"stride": 0.4}, "outside the workspace"),
        ({"body_height": 0.4}, "outside the workspace"),
    ],
)
def test_params_validation_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GaitParams(**kwargs)


def test_policy_rejects_wrong_action_mode_and_period(flat_run):
    env, _, _ = flat_run
    with pytest.raises(ValueError, match="joint_absolute"):
        gp.GaitPolicy(Locomotion(default_config()), GaitParams(), 1)
    with pytest.raises(ValueError, match="ctrl_dt"):
        gp.GaitPolicy(env.task, GaitParams(control_period=spec.CONTROL_PERIOD), 1)
    with pytest.raises(ValueError, match="one GaitParams per environment"):
        gp.GaitPolicy(env.task, [GaitParams()] * 3, 2)


# --------------------------------------------------------------------------------------------
# Geometry with perfect tracking (numpy twin)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("direction_deg", [0.0, 135.0])
def test_segments_follow_the_thesis_geometry(direction_deg):
    p = GaitParams(direction=math.radians(direction_deg), mode="non_adaptive")
    arrays = gait_np.arrays(p)
    d = np.array([math.cos(p.direction), math.sin(p.direction), 0.0])
    shift = p.support_speed() * p.control_period
    run = _perfect_tracking(gait_np.step, arrays, gait_np.init_state(p), 160)
    prev = gait_np.init_state(p)
    tripods_seen = []
    for state, _, info in run:
        delta = state.feet - prev.feet
        seg = prev.segment  # the segment the leg was in during this step
        for leg in range(spec.NUM_LEGS):
            if info["stride_switch"]:
                continue  # a step that starts a stride mixes two segments
            if seg[leg] in (SUPPORT, JOINED):  # support: against d at the support speed
                np.testing.assert_allclose(delta[leg], -shift * d, atol=ATOL_GEOM)
            elif seg[leg] == RISE:  # A: straight up
                np.testing.assert_allclose(delta[leg][:2], 0.0, atol=ATOL_GEOM)
                assert delta[leg][2] > 0
            elif seg[leg] == TRAVEL:  # B: horizontal, along d
                assert abs(delta[leg][2]) < ATOL_GEOM
                assert delta[leg] @ d > 0
            elif seg[leg] == DESCEND:  # C: down, against d
                assert delta[leg][2] < 0 and delta[leg] @ d <= ATOL_GEOM
        if info["stride_switch"]:
            tripods_seen.append(int(state.swing_tripod))
            # the legs that just finished C stand on their touchdown points, on the plane
            landed = [leg for leg in range(spec.NUM_LEGS) if info["segment"][leg] == SUPPORT]
            td = p.footprints() + 0.5 * p.stride * d
            for leg in landed:
                np.testing.assert_allclose(prev.feet[leg], td[leg], atol=ATOL_GEOM)
        prev = state
    assert tripods_seen[:4] == [0, 1, 0, 1]  # Table 7: the tripods alternate
    # Goals are the IKT of the targets: DKT of the goals gives the targets back.
    state, q, _ = run[-1]
    np.testing.assert_allclose(kn.body_dkt(q), state.feet, atol=1e-9)


@pytest.mark.parametrize("freeze", gait.FREEZE_RULES)
def test_a_striking_leg_is_frozen_and_joins_the_support(freeze):
    p = GaitParams(threshold_ticks=20.0, freeze=freeze)
    arrays = gait_np.arrays(p)
    hit_leg, other = 3, 1  # both in the first swinging tripod

    def inject(k, state):
        err = np.zeros(spec.NUM_JOINTS)
        # a big error on every leg while not in C (must be ignored), and on hit_leg in C
        for leg in range(spec.NUM_LEGS):
            in_c = state.segment[leg] == DESCEND
            if not in_c or leg == hit_leg:
                err[4 * leg : 4 * leg + 4] = 30.0
        return err

    run = _perfect_tracking(gait_np.step, arrays, gait_np.init_state(p), 40, inject)
    strikes = np.array([info["strike"] for _, _, info in run])
    first = int(np.flatnonzero(strikes[:, hit_leg])[0])
    assert strikes.sum() == 1  # only hit_leg, once, and only in segment C
    state, q, info = run[first]
    assert info["segment"][hit_leg] == JOINED and info["segment"][other] == DESCEND
    # Frozen where it touched (the DKT of the present reading: with perfect tracking, the last
    # goals), or, under "commanded", at its target when the strike was detected.
    present_q = spec.ticks_to_rad(spec.rad_to_ticks(np.asarray(run[first - 1][1])))
    measured = kn.leg_dkt(present_q.reshape(6, 4)[hit_leg], hit_leg)
    commanded = run[first - 1][0].feet[hit_leg]
    frozen = commanded if freeze == "commanded" else measured
    shift = -p.support_speed() * p.control_period * np.array([1.0, 0.0, 0.0])
    z_plane = p.footprints()[hit_leg, 2]
    dz_max = p.restore_speed * p.control_period

    def restored(before):
        """Where "restore" takes a support foot in one period: back towards the plane."""
        if freeze != "restore":
            return before + shift
        return before + shift + [0.0, 0.0, np.clip(z_plane - before[2], -dz_max, dz_max)]

    np.testing.assert_allclose(state.feet[hit_leg], restored(frozen), atol=ATOL_GEOM)
    # Afterwards it moves with the support legs until the stride ends.
    for (s0, _, _), (s1, _, i1) in zip(run[first:], run[first + 1 :], strict=False):
        if i1["stride_switch"]:
            break
        np.testing.assert_allclose(s1.feet[hit_leg], restored(s0.feet[hit_leg]), atol=ATOL_GEOM)
        np.testing.assert_allclose(s1.feet[0], restored(s0.feet[0]), atol=ATOL_GEOM)
    assert i1["stride_switch"]
    if freeze == "restore":  # the torso comes back to its commanded height
        assert abs(s1.feet[hit_leg, 2] - z_plane) < abs(frozen[2] - z_plane)
    # "level": the new support triplet (the struck leg, and `other`, which ended C below the
    # plane) starts its stride on the nominal support plane.
    new_support = [hit_leg, other]
    if freeze == "level":
        np.testing.assert_allclose(s1.feet[new_support, 2], z_plane, atol=ATOL_GEOM)
    else:
        assert abs(s1.feet[other, 2] - z_plane) > 0.5 * p.descent_depth


@pytest.mark.parametrize("mode", ["non_adaptive", "detection_off"])
def test_without_detection_no_leg_strikes_and_c_ends_at_its_mode_depth(mode):
    p = GaitParams(threshold_ticks=20.0, mode=mode)

    def inject(k, state):  # an error far above the threshold on every joint, all the time
        return np.full(spec.NUM_JOINTS, 30.0)

    run = _perfect_tracking(gait_np.step, gait_np.arrays(p), gait_np.init_state(p), 40, inject)
    assert not any(info["strike"].any() for _, _, info in run)
    z_plane = p.footprints()[:, 2]
    lowest = min(float(np.min(state.feet[:, 2] - z_plane)) for state, _, _ in run)
    depth = p.descent_depth if mode == "detection_off" else 0.0
    assert lowest == pytest.approx(-depth, abs=ATOL_GEOM)
    assert p.depth == depth and p.descends == (mode == "detection_off") and not p.adaptive


def test_per_leg_threshold_override_in_both_twins():
    p = GaitParams(threshold_ticks=1e6)  # the params' own threshold never fires
    per_leg = np.array([100.0, 5.0, 100.0, 100.0, 100.0, 100.0])

    def inject(k, state):  # 10 ticks on every joint of legs 1 and 3 while in C
        err = np.zeros(spec.NUM_JOINTS)
        for leg in (1, 3):
            if state.segment[leg] == DESCEND:
                err[4 * leg : 4 * leg + 4] = 10.0
        return err

    def step_np(a, s, present, goal):
        return gait_np.step(a, s, present, goal, per_leg)

    run = _perfect_tracking(step_np, gait_np.arrays(p), gait_np.init_state(p), 20, inject)
    strikes = np.array([i["strike"] for _, _, i in run]).sum(axis=0)
    assert strikes.tolist() == [0, 1, 0, 0, 0, 0]
    with jax.enable_x64(True):

        def step_j(a, s, present, goal):
            return gait.step(a, s, present, goal, per_leg)

        run_j = _perfect_tracking(step_j, gait.arrays(p), gait.init_state(p), 20, inject)
    for (_, q_n, i_n), (_, q_j, i_j) in zip(run, run_j, strict=True):
        np.testing.assert_allclose(q_j, q_n, atol=ATOL_Q_TWIN)
        np.testing.assert_array_equal(np.asarray(i_j["strike"]), i_n["strike"])


def test_numpy_twin_keeps_each_parameter_sets_plan():
    """Two gaits stepped in turn walk exactly as each does alone (numpy's kept plan).

    Two robots in one process, or a command changing every period.
    """
    a = gait_np.arrays(GaitParams(direction=0.3, yaw_rate=0.3))
    b = gait_np.command_arrays(GaitParams(), np.array([0.1, -0.2, 0.0]))
    alone = {}
    for name, p in (("a", a), ("b", b)):
        alone[name] = _perfect_tracking(gait_np.step, p, gait_np.init_state(p), 40)
    s = {"a": gait_np.init_state(a), "b": gait_np.init_state(b)}
    goal = {k: spec.rad_to_ticks(np.asarray(v.q_goal)).astype(float) for k, v in s.items()}
    for k in range(40):
        for name, p in (("a", a), ("b", b)):
            s[name], q, _ = gait_np.step(p, s[name], goal[name], goal[name].copy())
            np.testing.assert_array_equal(q, alone[name][k][1], err_msg=f"{name} period {k}")
            goal[name] = spec.rad_to_ticks(q).astype(float)


def test_leg_errors_read_femur_first_and_average_absolute_ticks():
    present = np.full(24, 512.0)
    goal = present.copy()
    goal[4 * 2 + spec.FEMUR] += 8.0
    goal[4 * 2 + spec.TIBIA] -= 4.0
    np.testing.assert_allclose(gait_np.leg_errors(present, goal), [0, 0, 3.0, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(gait.leg_errors(present, goal)), [0, 0, 3.0, 0, 0, 0])
    assert spec.STRIKE_READ_ORDER[0] == spec.FEMUR


# --------------------------------------------------------------------------------------------
# JAX against numpy, jit and vmap
# --------------------------------------------------------------------------------------------
def test_jax_matches_numpy_replaying_simulated_readings(flat_run):
    """Drive both twins with the servo readings of a simulated run (strikes included)."""
    _, params, r = flat_run
    env_i = STRIKE_ENVS[0]
    assert not r.done[:, env_i].any()  # one episode: the replay restarts no gait state
    present, goal = r.present_ticks[:, env_i], r.goal_ticks[:, env_i]
    with jax.enable_x64(True):
        p_j = gait.arrays(params[env_i])
        assert p_j.footprints.dtype == jnp.float64
        step_j = jax.jit(gait.step)
        s_j = gait.init_state(p_j)
        p_n = gait_np.arrays(params[env_i])
        s_n = gait_np.init_state(p_n)
        n_strikes = 0
        for k in range(present.shape[0]):
            s_j, q_j, i_j = step_j(p_j, s_j, present[k], goal[k])
            s_n, q_n, i_n = gait_np.step(p_n, s_n, present[k], goal[k])
            np.testing.assert_allclose(np.asarray(q_j), q_n, atol=ATOL_Q_TWIN, err_msg=f"step {k}")
            np.testing.assert_array_equal(np.asarray(i_j["segment"]), i_n["segment"])
            np.testing.assert_array_equal(np.asarray(i_j["strike"]), i_n["strike"])
            n_strikes += int(i_n["strike"].sum())
    assert n_strikes >= 3  # the replay exercised strike detection
    # The replay reproduces what the simulated policy (float32) detected.
    assert n_strikes == int(r.strike[:, env_i].sum())


def test_jit_vmap_over_a_batch_of_different_params():
    plist = [
        GaitParams(direction=0.0),
        GaitParams(direction=math.radians(90.0), mode="non_adaptive"),
        GaitParams(direction=math.radians(210.0), foottip_speed=0.2, stride=0.04),
        GaitParams(direction=math.radians(-60.0), threshold_ticks=5.0, lift_height=0.04),
        GaitParams(direction=math.radians(30.0), freeze="level"),
        GaitParams(direction=math.radians(150.0), mode="detection_off", freeze="level"),
        GaitParams(direction=math.radians(270.0), freeze="measured"),
        GaitParams(direction=math.radians(45.0), yaw_rate=0.4),
        GaitParams(stride=0.0, yaw_rate=-0.3, freeze="restore"),
    ]

    def inject(k, _state):  # a growing error on leg 1 and leg 4: strikes late in each C
        err = np.zeros(spec.NUM_JOINTS)
        err[4:8] = 2.0 * (k % 25)
        err[16:20] = 1.5 * (k % 30)
        return err

    n = 120
    with jax.enable_x64(True):
        batch = gait.stack_params(plist)
        states = jax.vmap(gait.init_state)(batch)
        step_b = jax.jit(jax.vmap(gait.step))
        goal = spec.rad_to_ticks(np.asarray(states.q_goal)).astype(float)
        qs, strikes = [], []
        for k in range(n):
            g = goal + inject(k, None)[None]
            states, q, info = step_b(batch, states, goal, g)
            qs.append(np.asarray(q))
            strikes.append(np.asarray(info["strike"]))
            goal = spec.rad_to_ticks(np.asarray(q)).astype(float)
    qs = np.stack(qs, axis=1)  # (B, T, 24)
    for b, p in enumerate(plist):
        ref = _perfect_tracking(gait_np.step, gait_np.arrays(p), gait_np.init_state(p), n, inject)
        np.testing.assert_allclose(qs[b], np.stack([q for _, q, _ in ref]), atol=ATOL_Q_TWIN)
        ref_strikes = np.stack([i["strike"] for _, _, i in ref])
        np.testing.assert_array_equal(np.stack(strikes)[:, b], ref_strikes)
    total = np.stack(strikes).sum(axis=(0, 2))
    assert total[1] == 0 and total[0] > 0 and total[3] > 0  # non-adaptive never detects


# --------------------------------------------------------------------------------------------
# The simulated robot
# --------------------------------------------------------------------------------------------
def _progress(r: gp.GaitRollout) -> tuple[np.ndarray, np.ndarray]:
    disp = r.torso_pos[-1, :, :2] - r.torso_pos[0, :, :2]
    h = r.heading[0]
    along = np.einsum("ni,ni->n", disp, h)
    side = disp[:, 0] * h[:, 1] - disp[:, 1] * h[:, 0]
    expected = gp.expected_displacement(r)
    return along / expected, np.abs(side) / expected


def test_gait_walks_in_any_direction_without_falling(flat_run):
    _, _, r = flat_run
    along, side = _progress(r)
    w = WALK_ENVS
    assert not r.done[:, w].any() and not r.fell[:, w].any()
    assert np.all(along[w] > MIN_PROGRESS), along
    assert np.all(side[w] < MAX_DRIFT), side
    assert np.all(r.segment[:, w].max(axis=(0, 2)) == JOINED)


def test_turning_support_turns_about_the_torso_axis():
    """Perfect tracking: the support feet turn by -yaw_rate * period about R0's z each period.

    They also shift by the support speed along -d, and each swing ends on its footprint turned
    by half the stride's turn and shifted by half the stride.
    """
    p = GaitParams(yaw_rate=0.5, direction=math.radians(30.0))
    out = _perfect_tracking(gait_np.step, gait_np.arrays(p), gait_np.init_state(p), 80)

    def turn(xy: np.ndarray, angle: float) -> np.ndarray:
        c, s = math.cos(angle), math.sin(angle)
        return xy @ np.array([[c, -s], [s, c]]).T

    d = np.array([math.cos(p.direction), math.sin(p.direction)])
    shift = -p.support_speed() * p.control_period * d
    swing_time = p.stride / p.support_speed()  # one stride per nominal swing
    half_turn = min(0.5 * p.yaw_rate * swing_time, gait_np.MAX_HALF_TURN)
    touchdown = turn(p.footprints()[:, :2], half_turn) + 0.5 * p.stride * d
    moved = landed = 0
    for (before, _, _), (after, _, info) in zip(out[:-1], out[1:], strict=True):
        support = (before.segment == SUPPORT) & (after.segment == SUPPORT)
        if info["support_moved"] and support.any() and not info["stride_switch"]:
            want = turn(before.feet[support, :2], -p.yaw_rate * p.control_period) + shift
            np.testing.assert_allclose(after.feet[support, :2], want, atol=ATOL_GEOM)
            moved += 1
        lands = (before.segment == DESCEND) & (after.segment == JOINED)
        np.testing.assert_allclose(after.feet[lands, :2], touchdown[lands], atol=ATOL_GEOM)
        landed += int(lands.sum())
    assert moved > 20 and landed >= 6


@pytest.fixture(scope="module")
def turn_run():
    """The gait turning at TURN_RATE while walking, and at -TURN_RATE on the spot."""
    env = BatchLocomotion(2, config=_config(), nthread=1, seed=3)
    params = [GaitParams(yaw_rate=TURN_RATE), GaitParams(stride=0.0, yaw_rate=-TURN_RATE)]
    return params, gp.rollout(env, params, SIM_STEPS)


def test_gait_turns_at_its_yaw_rate(turn_run):
    params, r = turn_run
    assert not r.done.any() and not r.fell.any()
    warm = SIM_STEPS // 6
    yaw = np.unwrap(np.arctan2(r.heading[:, :, 1], r.heading[:, :, 0]), axis=0)
    rate = (yaw[-1] - yaw[warm]) / ((SIM_STEPS - 1 - warm) * params[0].control_period)
    np.testing.assert_allclose(rate, [p.yaw_rate for p in params], rtol=TURN_RATE_RTOL)
    on_spot = np.linalg.norm(r.torso_pos[-1, 1, :2] - r.torso_pos[warm, 1, :2])
    assert on_spot < TREAD_MAX_TRAVEL


def test_strikes_are_detected_against_true_contacts(flat_run):
    _, params, r = flat_run
    e = STRIKE_ENVS
    st = metrics.strike_stats(r.strike[:, e], r.contact[:, e], r.swinging[:, e], r.dt)
    assert st.detections.sum() >= MIN_DETECTIONS
    assert np.nanmean(st.precision) > MIN_PRECISION, st.precision
    assert not params[NON_ADAPTIVE_ENV].adaptive
    assert not r.strike[:, NON_ADAPTIVE_ENV].any()
    # A leg that struck stays with the support until it lifts: its height never moves away from
    # the nominal support plane (the default freeze rule, "level", holds it until the stride
    # ends; "restore" would bring it back at restore_speed).
    dz_max = params[e[0]].restore_speed * r.dt + 1e-6
    z_plane = params[e[0]].footprints()[0, 2]
    for t, n, leg in np.argwhere(r.strike[:-1])[:20]:
        k = t + 1
        while k < r.segment.shape[0] - 1 and r.segment[k + 1, n, leg] == JOINED:
            z0, z1 = r.foot_targets[k, n, leg, 2], r.foot_targets[k + 1, n, leg, 2]
            assert abs(z1 - z0) <= dz_max
            assert abs(z1 - z_plane) <= abs(z0 - z_plane) + 1e-9
            k += 1


def test_gait_walks_on_rough_terrain(rough_run):
    r = rough_run
    along, _ = _progress(r)
    assert not r.fell.any()
    assert np.all(along > MIN_PROGRESS), along


def test_observation_decoding_by_layout_names(flat_run):
    env, params, _ = flat_run
    policy = gp.GaitPolicy(env.task, params, env.num_envs)
    present, goal = policy.decode_ticks(jnp.asarray(env.obs["state"]))
    np.testing.assert_array_equal(np.asarray(present), env.info["present_ticks"])
    np.testing.assert_array_equal(np.asarray(goal), spec.rad_to_ticks(env.info["goal"]))


def test_mjx_backend_runs_the_same_policy():
    env = MjxLocomotion(_config(**{"randomization.enabled": False}))
    r = gp.rollout_mjx(env, GaitParams(), 4, jax.random.PRNGKey(0), num_envs=1)
    assert r.q_goal.shape == (4, 1, 24) and np.all(np.isfinite(r.q_goal))
    # The first action is the gait's own first step on the decoded first observation.
    p = gait_np.arrays(GaitParams())
    _, q0, _ = gait_np.step(p, gait_np.init_state(p), r.present_ticks[0, 0], r.goal_ticks[0, 0])
    np.testing.assert_allclose(r.q_goal[0, 0], q0, atol=1e-5)
    assert (r.segment[:, 0] == RISE).sum() > 0 and not r.fell.any()

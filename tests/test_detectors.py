"""Learned strike detectors: the numpy and JAX twins, the event definitions, files, the runtime.

References: the features against their definitions computed by hand, the event counts of a
hand-built descent sequence, numpy against jax.numpy on random readings, and the runner (the
robot's code) against the training features of the same rollout.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hantr_rl import _strike_core as core
from hantr_rl import metrics, spec
from hantr_rl.strike_detector import DetectorRunner, StrikeDetector

TWIN_TOL = 1e-4  # [ticks or logit] jax runs float32; numpy float64
EXACT = 1e-12


def _readings(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return spec.AX12_CENTER_TICK + rng.uniform(-150.0, 150.0, shape + (spec.NUM_JOINTS,))


def _classifier(rng: np.random.Generator) -> StrikeDetector:
    f, h = core.NUM_SUMMARY, 8
    arrays = {
        "mean": rng.normal(size=f),
        "std": rng.uniform(0.5, 2.0, f),
        "w0": rng.normal(size=(f, h)) / np.sqrt(f),
        "b0": rng.normal(size=h),
        "w1": rng.normal(size=(h, 1)),
        "b1": rng.normal(size=1),
        "offset": np.asarray(0.3),
    }
    return StrikeDetector("classifier", arrays)


def _dynamic(rng: np.random.Generator) -> StrikeDetector:
    return StrikeDetector(
        "dynamic", {"coef": rng.normal(size=(4, 3)) * 0.3, "margin": np.array([2.0, 5.0])}
    )


def test_features_follow_their_definitions() -> None:
    rng = np.random.default_rng(0)
    p = [_readings(rng, ()) for _ in range(3)]  # p[0] now, p[1] one period ago, p[2] two
    g = [x + rng.uniform(-9, 9, spec.NUM_JOINTS) for x in p]
    hist = core.start_history(np, p[2], g[2])
    hist = core.push_history(np, hist, p[2], g[2])
    hist = core.push_history(np, hist, p[1], g[1])
    heights = rng.uniform(-0.01, 0.03, spec.NUM_LEGS)
    f = core.leg_features(np, hist, p[0], g[0], 0.3, heights)
    assert f.shape == (spec.NUM_LEGS, core.NUM_FEATURES)
    col = {name: i for i, name in enumerate(core.FEATURE_NAMES)}
    leg, joint = 4, 2
    i = spec.JOINTS_PER_LEG * leg + joint
    for k in range(core.HISTORY + 1):
        assert f[leg, col[f"e{k}_{joint}"]] == pytest.approx(g[k][i] - p[k][i], abs=EXACT)
    assert f[leg, col[f"dgoal_{joint}"]] == pytest.approx(g[0][i] - g[1][i], abs=EXACT)
    assert f[leg, col[f"dpresent0_{joint}"]] == pytest.approx(p[0][i] - p[1][i], abs=EXACT)
    assert f[leg, col[f"dpresent1_{joint}"]] == pytest.approx(p[1][i] - p[2][i], abs=EXACT)
    q = spec.ticks_to_rad(p[0]).reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG)
    assert f[leg, col[f"q_{joint}"]] == pytest.approx(q[leg, joint], abs=EXACT)
    assert f[leg, col["target_height"]] == heights[leg]
    assert np.all(f[:, col["foottip_speed"]] == 0.3)
    # The classifier's inputs, by name: the named features, or means over the leg's joints.
    x = core.classifier_inputs(np, f)
    assert x.shape == (spec.NUM_LEGS, core.NUM_SUMMARY)
    for i, name in enumerate(core.SUMMARY_NAMES):
        if name.startswith("mean_abs_"):
            stem = name.removeprefix("mean_abs_")
            cols = [col[f"{stem}_{j}"] for j in range(spec.JOINTS_PER_LEG)]
            want = np.abs(f[:, cols]).mean(axis=-1)
        else:
            want = f[:, col[name]]
        np.testing.assert_allclose(x[:, i], want, atol=EXACT, err_msg=name)


def test_numpy_and_jax_twins_agree() -> None:
    jnp = pytest.importorskip("jax.numpy")
    rng = np.random.default_rng(1)
    batch = (5,)
    p0, p1, p2 = (_readings(rng, batch) for _ in range(3))
    g0, g1, g2 = (x + rng.uniform(-9, 9, x.shape) for x in (p0, p1, p2))
    heights = rng.uniform(-0.01, 0.03, batch + (spec.NUM_LEGS,))
    speed = rng.uniform(0.1, 0.5, batch)

    def feats(xp):
        h = core.start_history(xp, xp.asarray(p2), xp.asarray(g2))
        h = core.push_history(xp, h, xp.asarray(p1), xp.asarray(g1))
        return core.leg_features(xp, h, xp.asarray(p0), xp.asarray(g0), speed, heights)

    f_np, f_jx = feats(np), np.asarray(feats(jnp))
    np.testing.assert_allclose(f_jx, f_np, atol=TWIN_TOL * 10, rtol=TWIN_TOL)
    clf, dyn = _classifier(rng), _dynamic(rng)
    jx_arrays = {k: jnp.asarray(v) for k, v in clf.arrays.items()}
    np.testing.assert_allclose(
        np.asarray(core.classifier_logit(jnp, jx_arrays, jnp.asarray(f_np))),
        clf.score(f_np),
        atol=TWIN_TOL,
    )
    coef, margin = (jnp.asarray(dyn.arrays[k]) for k in ("coef", "margin"))
    np.testing.assert_allclose(
        np.asarray(core.dynamic_score(jnp, coef, margin, jnp.asarray(f_np))),
        dyn.score(f_np),
        atol=TWIN_TOL,
    )


def test_strike_events_count_descents_by_their_definitions() -> None:
    # One robot, one leg, 12 periods; three descents (periods in segment C):
    #   [1, 4): touchdown at 2, detection at 3        -> a true strike, delay 1 period
    #   [5, 8): detection at 5, touchdown at 6        -> a false strike (mid-air stop)
    #   [9, 11): touchdown at 9, never detected       -> a miss
    window = np.zeros((12, 1, 1), bool)
    window[1:4] = window[5:8] = window[9:11] = True
    contact = np.zeros_like(window)
    contact[2:5] = contact[6:9] = contact[9:12] = True
    fired = np.zeros_like(window)
    fired[3] = fired[5] = True
    fired[0] = True  # outside every window: ignored
    ev = metrics.strike_events(fired, contact, window, 0.02)
    assert (ev.true_strikes[0], ev.false_strikes[0], ev.misses[0]) == (1, 1, 1)
    np.testing.assert_allclose(ev.delays, [0.02])
    s = ev.summary()
    assert s["f1"] == pytest.approx(0.5) and s["precision"] == pytest.approx(0.5)
    assert s["midair_per_s"] == pytest.approx(1 / (12 * 0.02))
    # A descent that an episode end cuts short is not scored.
    done = np.zeros((12, 1), bool)
    done[6] = True
    cut = metrics.strike_events(fired, contact, window, 0.02, done)
    assert (cut.true_strikes[0], cut.false_strikes[0], cut.misses[0]) == (1, 0, 1)
    with pytest.raises(ValueError, match="same"):
        metrics.strike_events(fired[:5], contact, window, 0.02)


def test_detector_files_round_trip_and_refuse_others(tmp_path) -> None:
    rng = np.random.default_rng(2)
    f = rng.normal(size=(7, spec.NUM_LEGS, core.NUM_FEATURES))
    for det in (_classifier(rng), _dynamic(rng)):
        path = tmp_path / f"{det.kind}.npz"
        det.save(path)
        back = StrikeDetector.load(path)
        assert back.kind == det.kind and back.bus_schedule == "runtime"
        np.testing.assert_array_equal(back.score(f), det.score(f))
    data = dict(np.load(tmp_path / "dynamic.npz"))
    data["format_version"] = np.asarray(99)
    np.savez(tmp_path / "future.npz", **data)
    with pytest.raises(ValueError, match="format 99.*refit"):
        StrikeDetector.load(tmp_path / "future.npz")
    data["format_version"] = np.asarray(1)
    data["feature_names"] = np.asarray(["a", "b"])
    np.savez(tmp_path / "other.npz", **data)
    with pytest.raises(ValueError, match="fitted on features"):
        StrikeDetector.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a strike detector"):
        StrikeDetector.load(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="kind"):
        StrikeDetector("svm", {})
    with pytest.raises(ValueError, match="coef must be"):
        StrikeDetector("dynamic", {"coef": np.zeros((4, 4)), "margin": np.zeros(2)})
    bad = dict(_classifier(rng).arrays, w1=np.zeros((8, 2)), b1=np.zeros(2))
    with pytest.raises(ValueError, match="1 output"):
        StrikeDetector("classifier", bad)


def test_runner_matches_the_training_features_of_a_rollout() -> None:
    """The robot's runner and the fit's feature pass see the same numbers, resets included."""
    from types import SimpleNamespace

    from training import detectors

    rng = np.random.default_rng(3)
    t_len, n = 9, 3
    present = _readings(rng, (t_len, n))
    goal = present + rng.uniform(-9, 9, present.shape)
    heights = rng.uniform(-0.01, 0.03, (t_len, n, spec.NUM_LEGS))
    done = np.zeros((t_len, n), bool)
    done[4, 1] = True  # robot 1's episode ends after period 4
    legs = (t_len, n, spec.NUM_LEGS)
    r = SimpleNamespace(
        present_ticks=present,
        goal_ticks=goal,
        target_height=heights,
        done=done,
        dt=0.02,
        error_ticks=np.zeros(legs),
        contact=np.zeros(legs, bool),
        in_descent=np.zeros(legs, bool),
        swinging=np.zeros(legs, bool),
    )
    speed = np.array([0.1, 0.3, 0.5])
    data = detectors.from_rollout(r, speed)
    det = _dynamic(rng)
    runner = DetectorRunner(det, (n,))
    for t in range(t_len):
        fired = runner.step(present[t], goal[t], speed, heights[t])
        np.testing.assert_allclose(runner.last_score, det.score(data.features[t]), atol=EXACT)
        np.testing.assert_array_equal(fired, det.score(data.features[t]) > 0)
        runner.reset(done[t])
    with pytest.raises(ValueError, match="must be"):
        runner.step(present[0, 0], goal[0, 0], 0.3, heights[0, 0])


def test_the_robot_side_imports_no_training_stack() -> None:
    code = (
        "import sys\n"
        "import hantr_rl.strike_detector, deploy.cli, deploy.controllers\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('jax', 'optax', 'torch', 'mujoco', 'brax'))\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_deploy_cli_refuses_a_detector_of_another_loop(tmp_path) -> None:
    from deploy.bundle import BundleError
    from deploy.cli import load_detector

    path = tmp_path / "d.npz"
    _dynamic(np.random.default_rng(4)).save(path)
    assert load_detector(path, "runtime", spec.CONTROL_PERIOD).kind == "dynamic"
    with pytest.raises(BundleError, match="bus schedule.*refit"):
        load_detector(path, "thesis", 0.05)


@pytest.mark.parametrize("always", [True, False])
def test_the_tripod_controller_strikes_where_its_detector_says(always: bool) -> None:
    """The robot's gait with a detector: strikes exactly in segment C where it fires."""
    from types import SimpleNamespace

    from deploy.controllers import TripodGaitController
    from hantr_rl import gait_np

    margin = -1e9 if always else 1e9  # a residual always above / never above the margin
    det = StrikeDetector("dynamic", {"coef": np.zeros((4, 3)), "margin": np.array([margin, 0])})
    ctl = TripodGaitController(detector=det)
    params = gait_np.arrays(ctl.params)
    state = gait_np.init_state(params)
    goal = np.rint(spec.rad_to_ticks(ctl.home)).astype(np.int64)
    ctl.reset(ctl.home)
    descents = strikes = 0
    for k in range(120):
        present = goal.copy()  # a servo that reaches every goal: strikes only by the detector
        inp = SimpleNamespace(
            t=0.02 * k, period=0.02, reading=SimpleNamespace(present_ticks=present),
            goal_ticks=goal, command=np.zeros(3),
        )  # fmt: skip
        q = ctl.act(inp)
        info = ctl.last_info
        state, q_ref, ref = gait_np.step(
            params, state, present, goal, None, np.full(spec.NUM_LEGS, always)
        )
        np.testing.assert_array_equal(q, q_ref)
        np.testing.assert_array_equal(info["strike"], ref["strike"])
        np.testing.assert_array_equal(info["strike"], info["in_descent"] & always)
        descents += int(info["in_descent"].sum())
        strikes += int(info["strike"].sum())
        goal = np.rint(spec.rad_to_ticks(q)).astype(np.int64)
    assert descents > 0 and (strikes == descents if always else strikes == 0)


def test_the_simulated_gait_strikes_where_its_detector_says() -> None:
    """gait_policy.rollout with a detector: the runner over the batch decides, in segment C."""
    from envs import gait_policy
    from envs.batch_env import BatchLocomotion
    from envs.locomotion import LocomotionConfig
    from hantr_rl.gait import GaitParams

    cfg = LocomotionConfig(action_mode="joint_absolute")
    env = BatchLocomotion(2, cfg, nthread=1, seed=7)
    det = StrikeDetector("dynamic", {"coef": np.zeros((4, 3)), "margin": np.array([-1e9, 0.0])})
    r = gait_policy.rollout(env, GaitParams(control_period=cfg.ctrl_dt), 60, detector=det)
    assert r.in_descent.any()
    np.testing.assert_array_equal(r.strike, r.in_descent)  # fires always: at C's first period
    with pytest.raises(ValueError, match="not both"):
        gait_policy.rollout(env, GaitParams(control_period=cfg.ctrl_dt), 2, threshold_model=1,
                            detector=det)  # fmt: skip

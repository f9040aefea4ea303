"""The bus schedule model (deploy.schedule) against the wire model, the thesis and the simulator.

Timings against the wire model and the thesis; the simulator's stages (goals per physics step,
interpolated readings) against the schedule.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from deploy import protocol as p
from deploy import schedule as bus
from hantr_rl import spec

TOL_S = 1e-12  # seconds: schedule times are sums of wire times, exact up to rounding
THESIS_ALL_24 = 0.048  # the thesis's bus time for all 24 servos, about 2 ms each [s] (3.2.3)
THESIS_READ_AFTER_WRITE = (0.001, 0.002)  # "immediately after writing", within one slot [s]


def test_thesis_schedule_writes_then_reads_each_servo_femurs_first():
    s = bus.thesis_schedule()
    assert s.period == spec.CONTROL_PERIOD
    joints = [spec.leg_joint_of(i)[1] for i in s.order]
    assert joints == [j for j in spec.STRIKE_READ_ORDER for _ in range(spec.NUM_LEGS)]
    # One 2 ms slot per servo in bus order, all 24 within the thesis's 48 ms.
    starts = np.array([s.write[i] for i in s.order]) - s.write[s.order[0]]
    np.testing.assert_allclose(starts, bus.THESIS_SERVO_SLOT * np.arange(24), atol=TOL_S)
    assert s.busy < THESIS_ALL_24
    # Each servo is read right after its own write.
    lo, hi = THESIS_READ_AFTER_WRITE
    assert np.all((s.error_age > lo) & (s.error_age < hi))
    # The first write takes effect when its 9-byte WRITE packet has crossed the wire.
    timing = p.WireTiming(baud=p.DEFAULT_BAUD)
    assert s.write[s.order[0]] == pytest.approx(timing.wire_time(p.packet_size(4)), abs=TOL_S)


def test_thesis_slot_must_hold_its_transactions():
    with pytest.raises(ValueError, match="slot"):
        bus.thesis_schedule(slot=0.0005)
    with pytest.raises(ValueError, match="period"):
        bus.thesis_schedule(period=0.02)  # 24 slots of 2 ms do not fit in 20 ms


def test_runtime_schedule_reads_then_writes_as_the_wire_model_says():
    timing = bus.RUNTIME_TIMING
    s = bus.runtime_schedule(0.02)
    n = spec.NUM_JOINTS
    sync = timing.sync_write_time(n, bus.GOAL_LENGTH)
    np.testing.assert_allclose(s.write, bus.RUNTIME_COMPUTE_TIME + sync, atol=TOL_S)
    # The BULK_READ ends with the last reply and one USB turnaround at the end of the cycle.
    reply = timing.wire_time(p.packet_size(bus.FEEDBACK_LENGTH))
    last = s.order[-1]
    assert s.read[last] + reply + timing.usb_latency == pytest.approx(0.02, abs=TOL_S)
    assert np.all(np.diff([s.read[i] for i in s.order]) == pytest.approx(reply))
    # The reading comes most of a period after the goal was written.
    assert np.all(s.error_age > 0.5 * s.period)
    with pytest.raises(ValueError, match="exceed the period"):
        bus.runtime_schedule(0.02, bulk=False)  # 24 single READs take 29 ms


def test_json_round_trip_and_bad_input():
    s = bus.thesis_schedule()
    back = bus.BusSchedule.from_json(s.to_json())
    assert back.name == s.name and back.order == s.order and back.period == s.period
    np.testing.assert_array_equal(back.write, s.write)
    np.testing.assert_array_equal(back.read, s.read)
    with pytest.raises(ValueError, match="malformed"):
        bus.BusSchedule.from_json({"name": "x"})
    bad = s.to_json() | {"order": list(range(23)) + [0]}
    with pytest.raises(ValueError, match="permutation"):
        bus.BusSchedule.from_json(bad)
    with pytest.raises(ValueError, match="bus schedule must be one of"):
        bus.named("fast", 0.02)


def test_delayed_reads_are_later_and_stay_in_the_period():
    s = bus.runtime_schedule(0.02)
    d = s.delayed(0.001)
    np.testing.assert_allclose(d.read, np.minimum(s.read + 0.001, 0.02), atol=TOL_S)
    assert np.all(d.read < d.period)
    np.testing.assert_array_equal(d.write, s.write)


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_read_weights_interpolate_linearly_and_sum_to_one(xp):
    n, sim_dt = 25, 0.002
    s = bus.thesis_schedule()
    timing = bus.sim_timing(s, sim_dt)
    w = np.asarray(bus.read_weights(xp, timing.read_position, n))
    assert w.shape == (n + 1, spec.NUM_JOINTS)
    np.testing.assert_allclose(w.sum(axis=0), 1.0, atol=1e-6)
    # A joint moving at constant speed is read exactly where it is at its read time.
    t = sim_dt * np.arange(n + 1)[:, None]
    q = 0.3 + 2.0 * t * np.ones((1, spec.NUM_JOINTS))
    np.testing.assert_allclose((w * q).sum(axis=0), 0.3 + 2.0 * s.read, atol=1e-6)


def test_goals_follow_the_schedule_in_substeps():
    s = bus.thesis_schedule()
    timing = bus.sim_timing(s, 0.002)
    new, old = np.ones(24), np.zeros(24)
    first = s.order[0]
    last = s.order[-1]
    g0 = bus.goals_in_substep(np, timing.write_substep, 0, new, old)
    assert g0[first] == 1.0 and g0[last] == 0.0
    g = bus.goals_in_substep(np, timing.write_substep, 24, new, old)
    np.testing.assert_array_equal(g, new)  # every goal written by the last slot
    # The k-th servo in bus order changes its goal in the k-th physics step (2 ms slots).
    np.testing.assert_array_equal([timing.write_substep[i] for i in s.order], np.arange(24))
    with pytest.raises(ValueError, match="whole multiple"):
        bus.sim_timing(s, 0.003)


def test_robot_side_imports_no_simulator():
    """deploy.schedule runs on the robot: numpy and deploy.protocol only."""
    import subprocess
    import sys

    code = (
        "import sys, deploy.schedule; "
        "bad = [m for m in ('jax', 'mujoco', 'torch', 'brax', 'optax') if m in sys.modules]; "
        "print(bad); sys.exit(bool(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr

"""Bus cost of one HAntR control cycle: the wire-time model, then real round trips.

Prints the modelled time of reading 24 positions by single READs, by the Femur-first read
schedule and by one BULK_READ, and of one SYNC_WRITE of 24 goals, at 1 Mbps with return delay 0
and a 1 ms USB latency, next to the thesis's 48 ms for all 24 (about 2 ms a servo, 50 ms loop).
Then it measures the same transactions through :class:`deploy.bus.Bus` over a pty served by an
in-process :class:`deploy.virtual_bus.VirtualBus`, whose replies are timed by the same model,
so the difference is the host's overhead (Python, pty, thread hand-off).

Run: ``.venv/bin/python benchmarks/bench_bus.py [--cycles N]``. A script that prints figures,
not a test.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

from deploy import protocol as p
from deploy import schedule as bus_schedule
from deploy.bus import Bus, read_schedule
from deploy.virtual_bus import VirtualBus
from hantr_rl import spec

THESIS_ALL_24_READS = 0.048
"""The thesis's measured time to read all 24 servos, about 2 ms each [s] (thesis 4.2)."""
POSITION = p.PRESENT_POSITION


def ms(seconds: float) -> str:
    """Seconds as milliseconds with two decimals."""
    return f"{seconds * 1e3:7.2f} ms"


def modelled(timing: p.WireTiming) -> dict[str, float]:
    """Modelled cost of each part of a cycle under ``timing`` [s]."""
    read = timing.read_time(POSITION.size)
    return {
        "24 single READs": spec.NUM_JOINTS * read,
        "6 Femur READs": spec.NUM_LEGS * read,
        "BULK_READ of 24": timing.bulk_read_time([POSITION.size] * spec.NUM_JOINTS),
        "SYNC_WRITE of 24 goals": timing.sync_write_time(spec.NUM_JOINTS, 2),
        "one READ": read,
        "thesis cycle: 24 x (WRITE + READ)": spec.NUM_JOINTS
        * (timing.write_time(2, reply=False) + timing.read_time(bus_schedule.FEEDBACK_LENGTH)),
    }


def print_model() -> None:
    """The wire-time model's figures."""
    fast = p.WireTiming(baud=p.DEFAULT_BAUD, return_delay=0.0, usb_latency=1e-3)
    cost = modelled(fast)
    sync = cost["SYNC_WRITE of 24 goals"]
    print("Modelled bus time, 1 Mbps, return delay 0, USB latency 1 ms")
    print(f"  one position READ (8 + 8 bytes)       {ms(cost['one READ'])}")
    print(f"  24 positions by single READs          {ms(cost['24 single READs'])}")
    print(f"  6 Femur positions (schedule, first)   {ms(cost['6 Femur READs'])}")
    print(f"  24 positions by one BULK_READ         {ms(cost['BULK_READ of 24'])}")
    print(f"  one SYNC_WRITE of 24 goals            {ms(sync)}")
    print(f"  cycle, single READs + SYNC_WRITE      {ms(cost['24 single READs'] + sync)}")
    print(f"  cycle, BULK_READ + SYNC_WRITE         {ms(cost['BULK_READ of 24'] + sync)}")
    print(
        f"  thesis loop, 24 x (WRITE + READ)      {ms(cost['thesis cycle: 24 x (WRITE + READ)'])}"
    )
    print(f"  thesis: all 24 servos read            {ms(THESIS_ALL_24_READS)}")
    print(f"  thesis: control period                {ms(spec.CONTROL_PERIOD)}")
    print()
    print("Femur-first read schedule: positions that fit in a read budget per cycle")
    names = spec.JOINT_NAMES
    for budget in (0.005, 0.010, 0.020, spec.CONTROL_PERIOD - sync):
        ids = read_schedule(budget, fast)
        joints = [spec.leg_joint_of(i)[1] for i in ids]
        counts = {names[j]: joints.count(j) for j in spec.STRIKE_READ_ORDER}
        parts = ", ".join(f"{n} {c}" for n, c in counts.items() if c)
        print(f"  budget {ms(budget)}: {len(ids):2d} reads ({parts or 'none'})")
    print()
    print("Same cycle under other adapter settings (single READs of 24 / BULK_READ of 24)")
    for label, rd, usb in (
        ("factory return delay 500 us, latency 1 ms", 500e-6, 1e-3),
        ("factory return delay 500 us, latency 16 ms", 500e-6, 16e-3),
    ):
        c = modelled(p.WireTiming(p.DEFAULT_BAUD, rd, usb))
        print(f"  {label:44s} {ms(c['24 single READs'])} / {ms(c['BULK_READ of 24'])}")
    print()


def measure(fn: Callable[[], object], cycles: int) -> tuple[float, float]:
    """Median and 95th percentile wall time of ``fn`` over ``cycles`` calls [s]."""
    samples = []
    for _ in range(cycles):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    samples.sort()
    return statistics.median(samples), samples[min(len(samples) - 1, int(0.95 * len(samples)))]


def print_measured(cycles: int) -> None:
    """Round trips through the driver against the in-process virtual bus."""
    fast = p.WireTiming(baud=p.DEFAULT_BAUD, return_delay=0.0, usb_latency=1e-3)
    cost = modelled(fast)
    goals = {i: spec.AX12_CENTER_TICK for i in spec.SERVO_IDS}
    bulk = [(i, POSITION.address, POSITION.size) for i in spec.SERVO_IDS]
    with VirtualBus(usb_latency=1e-3) as vbus, Bus.open(vbus.path, usb_latency=1e-3) as bus:
        bus.set_return_delay(0.0)
        bus.set_status_return_level(1)  # as the runtime: WRITEs unanswered
        assert bus.supports_bulk_read()
        femurs = read_schedule(cost["6 Femur READs"] + 1e-9, fast)
        cases: list[tuple[str, Callable[[], object], float]] = [
            ("one PING", lambda: bus.ping(0), fast.ping_time()),
            ("one position READ", lambda: bus.read_u16(2, POSITION.address), cost["one READ"]),
            (
                "24 single READs",
                lambda: [bus.read_u16(i, POSITION.address) for i in spec.SERVO_IDS],
                cost["24 single READs"],
            ),
            (
                "6 Femur READs",
                lambda: [bus.read_u16(i, POSITION.address) for i in femurs],
                cost["6 Femur READs"],
            ),
            ("BULK_READ of 24", lambda: bus.bulk_read(bulk), cost["BULK_READ of 24"]),
            (
                "SYNC_WRITE of 24 goals",
                lambda: bus.write_goal_positions(goals),
                cost["SYNC_WRITE of 24 goals"],
            ),
            (
                "thesis cycle: 24 x (WRITE + READ)",
                lambda: [
                    (
                        bus.write(i, p.GOAL_POSITION.address, p.GOAL_POSITION.encode(512)),
                        bus.read(i, bus_schedule.FEEDBACK_SPAN[0], bus_schedule.FEEDBACK_LENGTH),
                    )
                    for i in bus_schedule.femur_first_order()
                ],
                cost["thesis cycle: 24 x (WRITE + READ)"],
            ),
            (
                "cycle: BULK_READ + SYNC_WRITE",
                lambda: (bus.bulk_read(bulk), bus.write_goal_positions(goals)),
                cost["BULK_READ of 24"] + cost["SYNC_WRITE of 24 goals"],
            ),
        ]
        print(
            f"Measured through deploy.bus over a pty to the in-process virtual bus, {cycles} runs"
        )
        print(f"  {'transaction':32s} {'median':>10s} {'p95':>10s} {'modelled':>10s}")
        for name, fn, model in cases:
            median, p95 = measure(fn, cycles)
            print(f"  {name:32s} {ms(median):>10s} {ms(p95):>10s} {ms(model):>10s}")
        errors = dict(bus.stats.errors)
        print(f"  driver errors during the run: {errors or 'none'}")
        print(f"  worst reply lateness behind the model: {ms(vbus.stats.worst_lateness)}")
        if bus.stats.last_error is not None:
            print(f"  last error: {bus.stats.last_error}")
    print(
        "  (a SYNC_WRITE returns once its bytes are queued; their wire time delays the next"
        " transaction instead, which is why the cycle costs more than BULK_READ alone)"
    )


def main() -> None:
    """Print the model, then the measurements."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=30, help="runs per measured transaction")
    args = ap.parse_args()
    print_model()
    print_measured(args.cycles)


if __name__ == "__main__":
    main()

"""Servo identification against the truth: the issue's targets, measured once and printed.

1. The simulators: one physics step of the stand model on ``mujoco.batch`` (per simulation, a
   batch of 64) against MJX on this CPU (jitted, vmapped over 64), and one gradient through
   MJX of a 0.2 s replay: what chose the optimiser (:mod:`envs.sysid`).
2. The truth: two 60 s ``hantr-deploy --sysid`` logs recorded through the real runtime over the
   pty of ``python -m envs.virtual_robot --stand`` in its own process, one with the datasheet's
   servos, one with hidden ones (compliance slope 48, 10.5 V, 30 % more gearbox friction and
   damping, 4 ms more read latency); each fitted with every parameter. Printed: the recovered
   values against the truth; each fit's read delay and jitter against the ones its robot
   measured (``--timing-log``: the added latency, the wire and the operating system's delivery
   of the pty's bytes, :func:`envs.replay.measured_read_delay`), and the difference of the two
   fits' delays against the 4 ms added; held-out RMS of nominal and fitted, fit time.

With ``--ground`` the logs are walks instead: ``hantr-deploy --gait tripod --command 0.15,0,0``
for ``--seconds`` on the virtual robot free on its flat floor, fitted with the torso free
(:class:`envs.replay.GroundReplay`).

Run: ``nice -n 5 .venv/bin/python benchmarks/bench_sysid.py [--seconds 60] [--skip-mjx]
[--ground]``. A script that prints figures, not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Final

import numpy as np

from deploy.priority import CONTROL_NICENESS
from deploy.runlog import RunLog, read_log
from deploy.virtual_bus import load_timing_record
from envs.replay import measured_read_delay
from envs.servo import CALIBRATION_FORMAT, CALIBRATION_VERSION, ServoCalibration, ServoParams
from envs.sysid import FitError, SysidConfig, identify, log_timings

TRUTH = ServoCalibration(
    servo=ServoParams(compliance_slope=48.0, voltage=10.5),
    joint_frictionloss=0.05 * 1.3,
    joint_damping=0.02 * 1.3,
)
LATENCY_MS = 4.0


def bench_simulators(n: int = 16, steps: int = 50) -> None:
    """Seconds per physics step and simulation: mujoco.batch, MJX, MJX's gradient."""
    import mujoco
    import mujoco.batch

    from envs import hantr_model

    m = hantr_model.make_mj_model(stand=True)
    m.opt.disableflags |= int(
        mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_SENSOR
    )  # as the replay runs it
    b = mujoco.batch.Batch(m, n)
    ctrl = b.bind("ctrl")
    t0 = time.perf_counter()
    for k in range(steps):
        ctrl[:] = 0.3 * np.sin(0.05 * k)
        b.step()
    c_step = (time.perf_counter() - t0) / steps / n
    print(f"mujoco.batch: {c_step * 1e6:.1f} us per physics step and simulation (batch {n})")

    import jax
    import jax.numpy as jnp

    from envs.mjx_import import mjx

    mx = mjx.put_model(m)
    dx = mjx.make_data(mx)

    def rollout(u: jax.Array) -> jax.Array:
        def body(d, uk):
            d = mjx.step(mx, d.replace(ctrl=uk))
            return d, d.qpos

        _, qs = jax.lax.scan(body, dx, u)
        return qs

    many = jax.jit(jax.vmap(rollout))
    u = jnp.full((n, steps, m.nu), 0.3)
    many(u).block_until_ready()
    t0 = time.perf_counter()
    many(u).block_until_ready()
    x_step = (time.perf_counter() - t0) / steps / n
    print(f"MJX (CPU): {x_step * 1e6:.1f} us per physics step and simulation, vmapped over {n}")
    grad = jax.jit(jax.grad(lambda u: jnp.sum(rollout(u)[-1] ** 2)))
    u1 = jnp.full((100, m.nu), 0.3)
    grad(u1).block_until_ready()
    t0 = time.perf_counter()
    grad(u1).block_until_ready()
    g_step = (time.perf_counter() - t0) / 100
    print(f"MJX gradient (CPU): {g_step * 1e6:.1f} us per physics step of a 0.2 s replay")
    print(
        f"  one finite-difference Jacobian of 6 parameters costs 6 forward replays: "
        f"{6 * c_step * 1e6:.0f} us a step on mujoco.batch against {g_step * 1e6:.0f} us for"
        " one MJX gradient (and a least-squares Jacobian needs one per residual, or"
        " forward-mode over 6 parameters)"
    )


def _realtime() -> None:
    """Give a recording's process the control loop's priority, as the suite's realtime tests.

    Whatever this script's niceness; unchanged without the right to raise it.
    """
    try:
        os.setpriority(os.PRIO_PROCESS, 0, CONTROL_NICENESS)
    except OSError:
        pass


WALK_COMMAND: Final = "0.15,0,0"
"""The walk of ``--ground``: the tripod gait's command [m/s, m/s, rad/s]."""


def record(directory: Path, seconds: float, hidden: bool, ground: bool = False) -> Path:
    """A --sysid log (or with ``ground`` a walk) through hantr-deploy over a virtual robot's pty.

    The robot's timing record goes to ``timing.npz`` beside the log.
    """
    cmd = [
        sys.executable,
        "-m",
        "envs.virtual_robot",
        "--timing-log",
        str(directory / "timing.npz"),
    ]
    cmd += ["--initial", "sit"] if ground else ["--stand", "--initial", "home"]
    if hidden:
        truth = directory / "truth.json"
        truth.write_text(
            json.dumps(
                {
                    "format": CALIBRATION_FORMAT,
                    "format_version": CALIBRATION_VERSION,
                    "calibration": TRUTH.to_json(),
                }
            )
        )
        cmd += ["--servo-json", str(truth), "--read-latency-ms", str(LATENCY_MS)]
    robot = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_realtime
    )
    try:
        port = robot.stdout.readline().strip()
        log = directory / "sysid.csv"
        deploy = [sys.executable, "-m", "deploy.cli", "--port", port, "--log", str(log)]
        deploy += ["--gait", "tripod", "--command", WALK_COMMAND] if ground else ["--sysid"]
        subprocess.run(
            [*deploy, "--duration", str(seconds)],
            check=True,
            timeout=seconds + 60,
            preexec_fn=_realtime,
        )
    finally:
        robot.terminate()
        _, err = robot.communicate(timeout=30)
    print(f"  virtual robot: {err.strip().splitlines()[-1]}")
    return log


def true_delay(log: RunLog, config: SysidConfig) -> tuple[float, float]:
    """The read delay and jitter [s] the robot measured for ``log`` (its ``timing.npz``)."""
    reads, writes = load_timing_record(Path(log.path).parent / "timing.npz")
    _, (timing,) = log_timings([log], config)
    got = measured_read_delay(log, timing, reads, writes)
    return got.delay, got.jitter


def main() -> int:
    """Print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--skip-mjx", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ground", action="store_true", help="walking logs, torso free on the floor")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    if not args.skip_mjx:
        bench_simulators()
    fits = {}
    with tempfile.TemporaryDirectory() as tmp:
        for hidden in (False, True):
            name = "hidden" if hidden else "nominal"
            d = Path(tmp) / name
            d.mkdir()
            what = "walking" if args.ground else "the sysid routine"
            print(f"recording {args.seconds:g} s of {what} with the {name} servos ...")
            log = read_log(record(d, args.seconds, hidden, args.ground))
            cfg = SysidConfig(nthread=args.threads, ground=args.ground)
            try:
                fit = identify([log], cfg, progress=lambda s: print("  " + s, flush=True))
            except FitError as exc:  # a figure too: say it, and measure the other log
                print(f"{name}: the fit did not converge: {exc}")
                continue
            fits[name] = fit
            print(f"{name}: fit in {fit.seconds:.0f} s, {fit.iterations} iterations")
            delay, jitter = true_delay(log, cfg)
            got = fit.values["read_delay"]
            print(
                f"  read delay against the log's instants: fitted {got * 1e3:.2f} ms, measured"
                f" by the robot {delay * 1e3:.2f} ms ({(got - delay) / delay:+.1%}); jitter"
                f" fitted {fit.calibration.read_jitter * 1e3:.2f} ms, measured {jitter * 1e3:.2f}"
            )
            for part, rms in fit.rms.items():
                print(
                    f"  RMS {part}: nominal {rms['nominal'] * 1e3:.2f} mrad, fitted"
                    f" {rms['fitted'] * 1e3:.2f} mrad (ratio {rms['fitted'] / rms['nominal']:.2f})"
                )
    truth = {
        "compliance_margin": TRUTH.servo.compliance_margin,
        "compliance_slope": TRUTH.servo.compliance_slope,
        "punch": TRUTH.servo.punch,
        "voltage": TRUTH.servo.voltage,
        "joint_frictionloss": TRUTH.joint_frictionloss,
        "joint_damping": TRUTH.joint_damping,
    }
    hid, nom = fits.get("hidden"), fits.get("nominal")
    if hid is None:
        return 1
    print("hidden servos: fitted (std) against the truth; the nominal robot's fit for reference")
    for name, value in truth.items():
        got = hid.values[name]
        err = (got - value) / value if value else float("nan")
        print(
            f"  {name:20s} truth {value:.4g}  fitted {got:.4g} (+- {hid.std[name]:.2g},"
            f" {err:+.1%}){'' if hid.identifiable[name] else ' not determined'};"
            f" nominal robot {nom.values[name] if nom else float('nan'):.4g}"
        )
    if nom is None:
        return 1
    extra = (hid.values["read_delay"] - nom.values["read_delay"]) * 1e3
    print(
        f"  read latency: hidden {hid.values['read_delay'] * 1e3:.2f} ms, nominal"
        f" {nom.values['read_delay'] * 1e3:.2f} ms: {extra:.2f} ms more (truth {LATENCY_MS:g});"
        f" jitter {hid.calibration.read_jitter * 1e3:.2f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The servo identification's outputs: ``servo.json`` and its plot, each written atomically.

:func:`report` is the JSON: the calibration (:class:`envs.servo.ServoCalibration`, what
``train.py env.servo_params=servo.json`` reads), each fitted value with its standard deviation
and whether the data determine it, the RMS joint error of the nominal and the fitted simulator
on the fitted and the held-out segments, and how the fit went. :func:`write_json` and
:func:`write_plot` write to a temporary file in the target's directory and rename it, so a
reader never sees half a file and an interrupted fit leaves none.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deploy.runlog import RunLog
from envs.servo import CALIBRATION_FORMAT, CALIBRATION_VERSION
from envs.sysid import PARAMETERS, Fit, SysidConfig
from hantr_rl import spec
from hantr_rl.atomic import atomic_path, write_text_atomic


def report(fit: Fit, logs: Sequence[RunLog], config: SysidConfig) -> dict[str, Any]:
    """The JSON document of ``fit`` (see the module docstring)."""
    ticks = 1.0 / spec.AX12_RAD_PER_TICK
    return {
        "format": CALIBRATION_FORMAT,
        "format_version": CALIBRATION_VERSION,
        "calibration": fit.calibration.to_json(),
        "parameters": {
            name: {
                "value": fit.values[name],
                "std": fit.std[name],
                "nominal": PARAMETERS[name].nominal,
                "unit": PARAMETERS[name].unit,
                "identifiable": fit.identifiable[name],
            }
            for name in fit.values
        },
        "rms_joint_error": {
            part: {k: {"rad": v, "ticks": v * ticks} for k, v in errors.items()}
            for part, errors in fit.rms.items()
        },
        "fit": {
            "optimiser": "Levenberg-Marquardt, finite differences over mujoco.batch",
            "uncertainty": "segment-clustered sandwich covariance (linearised bootstrap)",
            "converged": True,
            "iterations": fit.iterations,
            "seconds": fit.seconds,
            "segments_fitted": fit.segments[0],
            "segments_held_out": fit.segments[1],
            "trace_rms_rad": [rms for _, rms, _ in fit.trace],
            "notes": fit.notes,
            "config": {k: getattr(config, k) for k in config.__dataclass_fields__},
        },
        "logs": [{"path": log.path, "rows": log.rows, "seconds": log.duration} for log in logs],
    }


def write_json(path: str | Path, document: dict[str, Any]) -> None:
    """Write ``document`` to ``path`` atomically."""
    text = json.dumps(document, indent=2, default=_plain) + "\n"
    write_text_atomic(path, text)


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON: {type(value).__name__}")


def write_plot(path: str | Path, fit: Fit) -> None:
    """RMS error per joint group and a held-out stretch, logged against nominal and fitted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    ax = axes[0]
    ax.plot([np.degrees(rms) for _, rms, _ in fit.trace], "o-")
    ax.set_xlabel("iteration")
    ax.set_ylabel("RMS joint error on the fitted segments [deg]")
    for part, style in (("fit", "--"), ("heldout", ":")):
        if part in fit.rms:
            ax.axhline(np.degrees(fit.rms[part]["nominal"]), ls=style, c="gray")
    ax.set_title("per iteration; gray: the nominal servo (dashed fitted, dotted held-out)")
    ax = axes[1]
    if fit.heldout_traces is not None:
        readings, owner = fit.heldout_traces
        rows = owner == owner[0]
        servo = int(np.argmax(np.ptp(readings[0, rows], axis=0)))  # the one moving most
        for k, label in enumerate(("logged", "nominal servo", "fitted servo")):
            ax.plot(np.degrees(readings[k, rows, servo]), label=label, lw=1.5 - 0.4 * k)
        ax.set_xlabel("control cycle of the first held-out segment")
        leg, joint = spec.leg_joint_of(servo)
        ax.set_ylabel(f"leg {leg} {spec.JOINT_NAMES[joint]} [deg]")
        ax.legend()
    else:
        ax.set_axis_off()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)

"""Shared report writing for the experiments: Markdown tables and PNG figures, written atomically.

Every file goes to a temporary name in its destination folder first and is then renamed over the
target (``os.replace``), so a reader never sees half a report and an interrupted run leaves the
previous report intact. Figures use matplotlib's non-interactive Agg backend.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display on the training machines or the robot
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen before pyplot loads)

from hantr_rl.atomic import atomic_path  # noqa: E402
from hantr_rl.atomic import write_bytes_atomic as atomic_write_bytes  # noqa: E402
from hantr_rl.atomic import write_text_atomic as atomic_write_text  # noqa: E402

__all__ = [
    "DEFAULT_OUT_ROOT",
    "atomic_write_bytes",
    "atomic_write_text",
    "fmt",
    "markdown_table",
    "new_figure",
    "out_dir",
    "save_figure",
]

DEFAULT_OUT_ROOT = Path("out") / "experiments"
"""Reports go to ``DEFAULT_OUT_ROOT / <experiment name>`` unless ``--out`` says otherwise."""


def out_dir(name: str, out: str | os.PathLike[str] | None) -> Path:
    """The output folder of experiment ``name`` (created): ``out`` or the default location."""
    path = Path(out) if out is not None else DEFAULT_OUT_ROOT / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def new_figure(rows: int = 1, cols: int = 1, **kwargs: Any) -> tuple[Any, Any]:
    """A matplotlib figure and its axes (``plt.subplots`` on the Agg backend)."""
    return plt.subplots(rows, cols, **kwargs)


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Save ``fig`` as PNG to ``path`` atomically and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def fmt(value: Any, digits: int = 3) -> str:
    """A table cell: floats with ``digits`` significant digits, NaN as ``n/a``, else ``str``."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value != value:  # NaN
            return "n/a"
        return f"{value:.{digits}g}"
    return str(value)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 3) -> str:
    """A GitHub Markdown table; cells pass through :func:`fmt`."""
    if any(len(r) != len(header) for r in rows):
        raise ValueError(f"every row must have {len(header)} cells like the header {header!r}")
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
    ]
    lines += ["| " + " | ".join(fmt(c, digits) for c in r) + " |" for r in rows]
    return "\n".join(lines)

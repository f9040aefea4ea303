"""Progress reporting shared by both algorithms: the bar, TensorBoard, a quiet stdout.

:mod:`training.rsl` and :mod:`training.brax_ppo` report every iteration through
:class:`Progress` and write TensorBoard events with :func:`summary_writer`;
:func:`quiet_stdout` swallows what the libraries print.
"""

from __future__ import annotations

import contextlib
import io
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tqdm import tqdm


def summary_writer(log_dir: str | Path) -> Any:
    """A TensorBoard ``SummaryWriter`` (torch's, else tensorboardX's) writing into ``log_dir``."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch without the tensorboard package
        from tensorboardX import SummaryWriter
    return SummaryWriter(log_dir=str(log_dir), flush_secs=10)


class Progress:
    """A tqdm bar over training iterations with ETA, env steps/s and the main metrics.

    Args:
        total: iterations of the whole run.
        start: iterations already done (a resumed run).
        steps_per_iteration: environment steps one iteration collects (for steps/s).
        disable: no bar (e.g. in tests); :attr:`history` is still kept.
    """

    def __init__(
        self, total: int, start: int, steps_per_iteration: int, disable: bool = False
    ) -> None:
        self.bar = tqdm(total=total, initial=start, unit="it", dynamic_ncols=True, disable=disable)
        self.steps_per_iteration = steps_per_iteration
        self.history: list[dict[str, float]] = []
        """One dict of metrics per iteration completed in this process."""
        self._t = time.perf_counter()

    def update(self, iteration: int, metrics: dict[str, float]) -> None:
        """Record ``iteration`` (0-based, just completed) and refresh the bar."""
        now = time.perf_counter()
        sps = self.steps_per_iteration / max(now - self._t, 1e-9)
        self._t = now
        row = {"iteration": float(iteration), "env_steps_per_s": sps, **metrics}
        self.history.append(row)
        shown = {"sps": f"{sps:.0f}"}
        for k in ("reward", "ep_len", "speed_err", "nan"):
            if k in metrics:
                shown[k] = f"{metrics[k]:.3g}"
        self.bar.set_postfix(shown, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        """Close the bar."""
        self.bar.close()


@contextlib.contextmanager
def quiet_stdout(enabled: bool = True) -> Iterator[None]:
    """Swallow what a library prints to stdout (rsl_rl's per-iteration report) in the block."""
    if not enabled:
        yield
        return
    with contextlib.redirect_stdout(io.StringIO()):
        yield

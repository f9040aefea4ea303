"""Nothing is lost when a step of a run fails: injected failures in each step of ``train.py``.

A failure (an exception, a full disk, Ctrl-C) in training, the strike-threshold fit or the
export must leave the run directory with its config and checkpoints, name the failed step and
the one command that finishes the run, and exit non-zero; that command must then do exactly
the missing steps. The failures are injected with ``monkeypatch`` into the real ``train.py``
entry point on a tiny rsl_rl run (seconds).
"""

from __future__ import annotations

import errno
import shutil
from pathlib import Path

import pytest
from support import TINY_RSL

import train as train_cli
from training import export, rsl, strikes
from training.progress import Progress
from training.run import RunStepError
from training.rundir import checkpoints

TINY = TINY_RSL


def _main(argv: list[str]) -> int:
    return train_cli.main(argv)


def _only_run(root: Path) -> Path:
    (run,) = [p for p in root.iterdir() if p.is_dir()]
    return run


def _refuse_training(monkeypatch: pytest.MonkeyPatch) -> None:
    """Finishing a complete run must not train again."""

    def no(*args, **kwargs):
        raise AssertionError("a complete run was trained again")

    monkeypatch.setattr(rsl, "train", no)


@pytest.fixture(scope="module")
def trained_once(tmp_path_factory) -> Path:
    """A tiny run whose export failed as rsl-rl-lib 5.5.2's ``as_onnx()`` made it fail."""
    root = tmp_path_factory.mktemp("runs")
    with pytest.MonkeyPatch.context() as mp:

        def broken(*args, **kwargs):
            raise TypeError("MLPModel.as_onnx() got an unexpected keyword argument 'verbose'")

        mp.setattr(export, "export_run", broken)
        assert _main([*TINY, f"runs_dir={root}"]) == 1
    return _only_run(root)


@pytest.fixture
def failed_run(trained_once: Path, tmp_path: Path) -> Path:
    run = tmp_path / trained_once.name
    shutil.copytree(trained_once, run)
    return run


def test_failed_export_keeps_the_run_and_says_how_to_finish(failed_run, capsys, monkeypatch):
    assert [k for k, _ in checkpoints(failed_run)] == [1, 2, 3]
    assert not (failed_run / "bundle").exists()
    # The message of the fixture's run (stderr is per test, so re-fail on the copy).
    monkeypatch.setattr(export, "export_run", lambda *a, **k: 1 / 0)
    _refuse_training(monkeypatch)
    assert _main(["--resume", str(failed_run)]) == 1
    err = capsys.readouterr().err
    assert "step 'export' failed: ZeroDivisionError" in err
    assert f"{failed_run} keeps its config and 3 checkpoint(s), the latest after 3" in err
    assert f"finish the run with: python train.py --resume {failed_run}" in err


def test_the_printed_command_finishes_only_the_missing_step(failed_run, capsys, monkeypatch):
    stamps = {p: p.stat().st_mtime_ns for _, p in checkpoints(failed_run)}
    _refuse_training(monkeypatch)
    assert _main(["--resume", str(failed_run)]) == 0
    assert (failed_run / "bundle" / export.CONTRACT_FILE).is_file()
    assert (failed_run / "bundle" / export.ONNX_FILE).is_file()
    assert {p: p.stat().st_mtime_ns for _, p in checkpoints(failed_run)} == stamps
    assert f"run directory: {failed_run}" in capsys.readouterr().out
    # Nothing is missing any more: a second finish does nothing, and succeeds.
    monkeypatch.setattr(export, "export_run", lambda *a, **k: pytest.fail("exported twice"))
    assert _main(["--resume", str(failed_run)]) == 0


def test_full_disk_during_export(failed_run, capsys, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export, "export_run", full)
    _refuse_training(monkeypatch)
    assert _main(["--resume", str(failed_run)]) == 1
    err = capsys.readouterr().err
    assert "step 'export' failed: OSError: [Errno 28] No space left on device" in err
    assert [k for k, _ in checkpoints(failed_run)] == [1, 2, 3]


def test_ctrl_c_in_the_threshold_fit_then_finish(failed_run, capsys, monkeypatch):
    # The run as if thresholds were enabled from the start (its config says so).
    config = failed_run / "config.yaml"
    config.write_text(config.read_text().replace("  enabled: false", "  enabled: true"))
    calls: list[str] = []

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    def fitted(cfg, run_dir, seed, ctrl_dt, servo_params=None):
        calls.append("thresholds")
        (Path(run_dir) / strikes.THRESHOLD_FILE).write_bytes(b"model")
        (Path(run_dir) / strikes.REPORT_FILE).write_text('{"held_out": []}')
        return Path(run_dir) / strikes.THRESHOLD_FILE

    def exported(run_dir, out, overwrite=False):
        calls.append("export")
        (Path(out)).mkdir()
        (Path(out) / export.CONTRACT_FILE).write_text("{}")
        return Path(out)

    _refuse_training(monkeypatch)
    monkeypatch.setattr(strikes, "fit_for_run", interrupted)
    monkeypatch.setattr(export, "export_run", exported)
    assert _main(["--resume", str(failed_run)]) == 130
    err = capsys.readouterr().err
    assert "step 'thresholds' interrupted" in err and "--resume" in err
    assert calls == []  # the export, after the interrupted fit, did not run
    # The fit runs, then the export, since it depends on the fit's output.
    monkeypatch.setattr(strikes, "fit_for_run", fitted)
    assert _main(["--resume", str(failed_run)]) == 0
    assert calls == ["thresholds", "export"]


def test_ctrl_c_during_training_then_resume(tmp_path, capsys, monkeypatch):
    update = Progress.update

    def interrupt_after_two(self, iteration, metrics):
        update(self, iteration, metrics)
        if iteration == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(Progress, "update", interrupt_after_two)
    assert _main([*TINY, "export_bundle=false", f"runs_dir={tmp_path}"]) == 130
    run = _only_run(tmp_path)
    err = capsys.readouterr().err
    assert "step 'train' interrupted" in err
    assert f"finish the run with: python train.py --resume {run}" in err
    kept = [k for k, _ in checkpoints(run)]
    assert kept and max(kept) < 3
    monkeypatch.setattr(Progress, "update", update)
    assert _main(["--resume", str(run)]) == 0
    assert max(k for k, _ in checkpoints(run)) == 3


def test_run_step_error_without_checkpoints(tmp_path):
    err = RunStepError("train", tmp_path, RuntimeError("boom"))
    assert "keeps its config and no checkpoint yet" in str(err)
    assert err.step == "train" and isinstance(err.cause, RuntimeError)

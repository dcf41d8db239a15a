"""The run folder's safety: what ``train`` deletes, overwrites, locks and resumes from.

Every test here trains on one module-scoped tiny log whose labels and features are cached
once, so each training is a few decoder steps.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from safetensors.torch import save as st_save

from tests.support.training import small_config
from vstrong.training import StopTraining, TrainConfig, train
from vstrong.training.trainer import Trainer, stop_after
from vstrong.utils.errors import UserError


@pytest.fixture(scope="module")
def log(tiny_forest_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny log with its label and feature caches already filled."""
    path = tmp_path_factory.mktemp("integrity") / "log"
    shutil.copytree(tiny_forest_log, path)
    train(small_config(), [path], path.parent / "warmup", progress=False)
    return path


def two_epochs() -> TrainConfig:
    cfg = small_config()
    cfg.optim.epochs = 2
    return cfg


def interrupted(log: Path, run: Path, cfg: TrainConfig | None = None, at: int = 3) -> Path:
    with pytest.raises(StopTraining):
        trainer = Trainer(cfg or small_config(), [log], run, progress=False)
        trainer.after_step = stop_after(at)
        trainer.run()
    return run


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "model.safetensors"))


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)


def one_line(e: pytest.ExceptionInfo[BaseException]) -> str:
    text = str(e.value)
    assert "\n" not in text, text
    return text


# --- deleting and overwriting only what vstrong wrote --------------------------------


@pytest.mark.parametrize(
    "files",
    [
        {"notes.txt": "my own notes"},
        # a folder with the names vstrong uses but not written by it
        {"config.yaml": "mine: true\n", "model.yaml": "mine: true\n"},
    ],
    ids=["foreign-files", "lookalike-files"],
)
def test_start_over_keeps_a_state_folder_vstrong_did_not_write(
    log: Path, tmp_path: Path, files: dict[str, str]
) -> None:
    run = tmp_path / "run"
    (run / "state").mkdir(parents=True)
    for name, text in files.items():
        (run / "state" / name).write_text(text)
    for resume in (False, True):
        with pytest.raises(UserError) as e:
            train(small_config(), [log], run, progress=False, resume=resume)
        assert str(run / "state") in one_line(e)
    for name, text in files.items():
        assert (run / "state" / name).read_text() == text
    assert sorted(p.name for p in (run / "state").iterdir()) == sorted(files)


def test_start_over_discards_a_state_vstrong_wrote(log: Path, tmp_path: Path) -> None:
    run = interrupted(log, tmp_path / "run")
    other = small_config()
    other.optim.lr = 1e-2  # a different config: only allowed because we start over
    result = train(other, [log], run, progress=False, resume=False)
    assert result.resumed_from == 0
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, result.steps + 1))


def test_state_of_an_older_vstrong_is_not_resumed_but_can_be_discarded(
    log: Path, tmp_path: Path
) -> None:
    run = interrupted(log, tmp_path / "run")
    (run / "state" / "state.json").unlink()  # what an older vstrong left: no manifest
    with pytest.raises(UserError) as e:
        train(small_config(), [log], run, progress=False)
    assert "older vstrong" in one_line(e) and "--no-resume" in one_line(e)
    assert train(small_config(), [log], run, progress=False, resume=False).resumed_from == 0


def test_out_holding_foreign_files_is_refused_untouched(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"not a run")
    with pytest.raises(UserError) as e:
        train(small_config(), [log], out, progress=False)
    assert str(out) in one_line(e) and "holiday.jpg" in str(e.value)
    assert [p.name for p in out.iterdir()] == ["holiday.jpg"]


def test_out_that_is_a_finished_run_or_empty_is_fine(log: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    train(small_config(), [log], empty, progress=False)
    again = train(small_config(), [log], empty, progress=False)
    assert again.resumed_from == again.steps  # the final state: nothing left to do


# --- resume checks: data, config ------------------------------------------------------


@pytest.mark.slow
def test_resume_refuses_other_training_data(log: Path, tmp_path: Path) -> None:
    run = interrupted(log, tmp_path / "run")
    other = tmp_path / "other-log"
    shutil.copytree(log, other)
    meta = other / "log.yaml"
    meta.write_text(meta.read_text().replace("name:", "name: edited-", 1))
    with pytest.raises(UserError) as e:
        train(small_config(), [other], run, progress=False)
    line = one_line(e)
    assert "--no-resume" in line and str(other.resolve()) in line
    with pytest.raises(UserError) as e:
        train(small_config(), [log, log], run, progress=False)
    assert "--no-resume" in one_line(e)
    with pytest.raises(UserError) as e:
        train(small_config(), [log], run, progress=False, frames={0: [0, 1, 2, 3, 4, 5, 6, 7]})
    assert "frames" in one_line(e)
    # the state is untouched by the refusals: the right data still resumes
    assert train(small_config(), [log], run, progress=False).resumed_from == 3


def test_resume_accepts_the_same_log_moved(log: Path, tmp_path: Path) -> None:
    run = interrupted(log, tmp_path / "run")
    moved = tmp_path / "moved"
    shutil.copytree(log, moved)
    assert train(small_config(), [moved], run, progress=False).resumed_from == 3


def test_resume_with_other_config_is_a_user_error_naming_keys(log: Path, tmp_path: Path) -> None:
    run = interrupted(log, tmp_path / "run")
    other = small_config()
    other.loss.mask_weight = 0.5
    other.optim.lr = 0.01
    with pytest.raises(UserError) as e:
        train(other, [log], run, progress=False)
    assert isinstance(e.value, ValueError)  # callers guarding with `except ValueError`
    line = one_line(e)
    assert "different config" in line and "loss.mask_weight" in line and "optim.lr" in line
    assert "--no-resume" in line


# --- the lock --------------------------------------------------------------------------

HOLD = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.ftruncate(fd, 0)
os.write(fd, f"{os.getpid()}\\n".encode())
print("locked", flush=True)
time.sleep(120)
"""


def test_second_run_into_a_locked_out_fails_at_once(log: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run / ".lock")], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        with pytest.raises(UserError) as e:
            train(small_config(), [log], run, progress=False)
        assert f"PID {holder.pid}" in one_line(e) and str(run) in one_line(e)
        assert sorted(p.name for p in run.iterdir()) == [".lock"]  # nothing else written
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone (its lock with it): the same run now goes through
    train(small_config(), [log], run, progress=False)


def test_lock_file_left_by_a_dead_process_does_not_block(log: Path, tmp_path: Path) -> None:
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").write_text(dead.stdout)
    train(small_config(), [log], run, progress=False)
    assert (run / ".lock").read_text().split()[0] == str(os.getpid())


def test_lock_is_released_when_a_run_stops(log: Path, tmp_path: Path) -> None:
    run = interrupted(log, tmp_path / "run")  # raised out of train: the lock must be gone
    with pytest.raises(UserError):
        train(small_config(seed=5), [log], run, progress=False)  # refused, lock released too
    assert train(small_config(), [log], run, progress=False).resumed_from == 3


# --- the checkpoint's files belong together ----------------------------------------------


class Killed(BaseException):
    """The process dying mid-checkpoint (nothing catches a BaseException subclass)."""


@pytest.mark.slow
def test_kill_between_checkpoint_files_resumes_a_consistent_state(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import vstrong.training.trainer as trainer

    full = tmp_path / "full"
    train(two_epochs(), [log], full, progress=False)

    original = trainer._state_bytes
    calls: list[int] = []

    def dies_on_second_checkpoint(*args: object, **kw: object) -> bytes:
        calls.append(1)
        if len(calls) == 2:  # step 6: model.safetensors already written, trainer not yet
            raise Killed
        return original(*args, **kw)  # type: ignore[arg-type]

    part = tmp_path / "part"
    monkeypatch.setattr(trainer, "_state_bytes", dies_on_second_checkpoint)
    with pytest.raises(Killed):
        train(two_epochs(), [log], part, progress=False)
    monkeypatch.setattr(trainer, "_state_bytes", original)
    resumed = train(two_epochs(), [log], part, progress=False)
    assert resumed.resumed_from == 3
    assert_same_weights(full, part)
    assert not [p for p in part.iterdir() if p.name.startswith(".state")]  # no temp left


def test_torn_state_is_refused(log: Path, tmp_path: Path) -> None:
    early = interrupted(log, tmp_path / "early", two_epochs(), at=3)
    late = interrupted(log, tmp_path / "late", two_epochs(), at=6)
    shutil.copy(late / "state" / "model.safetensors", early / "state" / "model.safetensors")
    with pytest.raises(UserError) as e:
        train(two_epochs(), [log], early, progress=False)
    line = one_line(e)
    assert "model.safetensors" in line and "--no-resume" in line


def test_state_moved_aside_mid_swap_is_recovered(log: Path, tmp_path: Path) -> None:
    run = interrupted(log, tmp_path / "run", two_epochs())
    # a kill between replace_dir's two renames leaves the old state under .state.old-*
    os.replace(run / "state", run / ".state.old-x1")
    assert train(two_epochs(), [log], run, progress=False).resumed_from == 3


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:100])


def _pickle(path: Path) -> None:
    path.write_bytes(pickle.dumps({"step": 3}))


def _no_metadata(path: Path) -> None:
    path.write_bytes(st_save({"x": torch.zeros(2)}, metadata={"step": "3"}))


@pytest.mark.parametrize(
    "damage", [_truncate, _pickle, _no_metadata], ids=["truncated", "pickled", "no-metadata"]
)
def test_unreadable_trainer_state_is_one_user_error(
    log: Path, tmp_path: Path, damage: Callable[[Path], None]
) -> None:
    run = interrupted(log, tmp_path / "run")
    damage(run / "state" / "trainer.safetensors")
    with pytest.raises(UserError) as e:
        train(small_config(), [log], run, progress=False)
    line = one_line(e)
    assert str(run / "state" / "trainer.safetensors") in line and "--no-resume" in line


def test_resume_accepts_another_encoder_backend_and_uncertainty(log: Path, tmp_path: Path) -> None:
    # Neither changes a training step: the backend computes the same features and the
    # memory is fitted after the last step.
    run = interrupted(log, tmp_path / "run")
    other = small_config()
    other.backend = "torch"
    other.uncertainty.size = 64
    assert train(other, [log], run, progress=False).resumed_from == 3

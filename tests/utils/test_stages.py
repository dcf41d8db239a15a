"""Stages are reused only with the same key; another key replaces only the stage's output."""

import json

import pytest

from vstrong.utils.stages import Stage, StageError, stage_key


def _build(folder, text):
    def run():
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "out.txt").write_text(text)

    return run


def test_key_is_canonical_and_changes_with_any_input():
    a = stage_key({"sim": {"frames": 40, "seed": 0}, "logs": ["x"]})
    assert a == stage_key({"logs": ["x"], "sim": {"seed": 0, "frames": 40}})
    assert len(a) == 16 and int(a, 16) >= 0
    assert a != stage_key({"sim": {"frames": 400, "seed": 0}, "logs": ["x"]})
    assert a != stage_key({"sim": {"frames": 40, "seed": 0}, "logs": ["y"]})


def test_same_key_reuses_other_key_recomputes(tmp_path):
    folder = tmp_path / "logs" / "train"
    quick = Stage(folder, {"frames": 40}, outputs=("out.txt",))
    assert not quick.done()
    assert quick.ensure(_build(folder, "quick")) is True
    assert quick.done() and (folder / "out.txt").read_text() == "quick"
    record = json.loads((tmp_path / "logs" / "train.stage.json").read_text())
    assert record["key"] == quick.key and record["complete"] is True
    assert record["inputs"] == {"frames": 40}

    # The same settings again: nothing runs.
    again = Stage(folder, {"frames": 40}, outputs=("out.txt",))
    assert again.ensure(_build(folder, "never")) is False
    assert (folder / "out.txt").read_text() == "quick"

    # Other settings: the quick output is removed (a stale file with it) and rebuilt.
    (folder / "stale.txt").write_text("from the quick run")
    full = Stage(folder, {"frames": 400}, outputs=("out.txt",))
    assert not full.done()
    assert full.ensure(_build(folder, "full")) is True
    assert (folder / "out.txt").read_text() == "full" and not (folder / "stale.txt").exists()
    assert not Stage(folder, {"frames": 40}, outputs=("out.txt",)).done()


def test_unfinished_stage_with_the_same_key_is_continued(tmp_path):
    folder = tmp_path / "run"
    stage = Stage(folder, {"steps": 10}, outputs=("done.txt",))
    stage.begin()
    folder.mkdir()
    (folder / "partial.txt").write_text("step 5")  # interrupted here
    resumed = Stage(folder, {"steps": 10}, outputs=("done.txt",))
    assert not resumed.done()
    resumed.begin()  # same key: what the interrupted run wrote is kept for resuming
    assert (folder / "partial.txt").is_file()
    other = Stage(folder, {"steps": 20}, outputs=("done.txt",))
    other.begin()
    assert not folder.exists()


def test_finished_record_without_its_outputs_is_not_reused(tmp_path):
    folder = tmp_path / "eval"
    stage = Stage(folder, {"a": 1}, outputs=("metrics.json",))
    stage.ensure(lambda: (folder.mkdir(), (folder / "metrics.json").write_text("{}")))
    assert stage.done()
    (folder / "metrics.json").unlink()
    assert not stage.done()


def test_an_older_output_without_a_record_is_replaced(tmp_path):
    folder = tmp_path / "logs" / "train"
    folder.mkdir(parents=True)
    (folder / "log.yaml").write_text("format: vstrong-log\n")
    stage = Stage(folder, {"frames": 40}, outputs=("log.yaml",))
    assert not stage.done()  # no record: its settings are unknown
    stage.begin()
    assert not folder.exists()


def test_a_foreign_folder_is_never_removed(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "thesis.txt").write_text("mine")
    stage = Stage(folder, {"x": 1}, outputs=("train_summary.json",))
    with pytest.raises(StageError, match=r"run exists but was not written by this job"):
        stage.begin()
    assert (folder / "thesis.txt").read_text() == "mine"
    assert not stage.record_path.exists()


def test_an_empty_folder_is_taken(tmp_path):
    folder = tmp_path / "eval"
    folder.mkdir()
    stage = Stage(folder, {"x": 1}, outputs=("metrics.json",))
    stage.begin()
    assert stage.record() is not None and stage.record()["complete"] is False


def test_a_failed_build_leaves_the_stage_unfinished(tmp_path):
    folder = tmp_path / "s"

    def boom():
        folder.mkdir()
        raise RuntimeError("interrupted")

    stage = Stage(folder, {"x": 1})
    with pytest.raises(RuntimeError):
        stage.ensure(boom)
    assert not stage.done() and stage.record()["complete"] is False

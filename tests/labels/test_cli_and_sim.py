"""The ``vstrong labels`` command and labels on a small synthetic log."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vstrong.cli.main import main
from vstrong.labels import LabelConfig, ensure_labels, label_quality
from vstrong.logs import Log


def test_cli_writes_cache_overlays_and_quality(flat_log, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(
        [
            "labels",
            "--log",
            str(flat_log.root),
            "--out",
            str(out),
            "--cache-dir",
            str(tmp_path / "cache"),
            "--quiet",
            "--overlays",
            "2",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "3 of 3 frames labelled" in printed and "trajectory mask: precision" in printed
    overlays = sorted((out / "overlays").glob("*.png"))
    assert len(overlays) == 2
    from vstrong.logs.imageio import read_rgb

    pic = read_rgb(overlays[0])
    assert pic.shape == (120, 3 * 160, 3)
    q = json.loads((out / "label_quality.json").read_text())
    assert q["frames"] == 3 and q["trajectory_mask"]["precision"] == 1.0
    assert q["proposer_mask"]["precision"] > 0.95 and q["mask_over_traj_area"] > 2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["labelled"] == 3 and summary["skipped"] == 0
    # Rerun: everything comes from the cache.
    assert (
        main(
            [
                "labels",
                "--log",
                str(flat_log.root),
                "--out",
                str(out),
                "--cache-dir",
                str(tmp_path / "cache"),
                "--quiet",
                "--proposer",
                "none",
            ]
        )
        == 0
    )
    assert "proposer mask" not in capsys.readouterr().out


def test_cli_sam_without_weights_fails_with_a_clear_message(flat_log, tmp_path, capsys):
    rc = main(
        [
            "labels",
            "--log",
            str(flat_log.root),
            "--out",
            str(tmp_path / "o"),
            "--cache-dir",
            str(tmp_path / "c"),
            "--proposer",
            "sam",
            "--sam-weights",
            str(tmp_path / "missing"),
            "--quiet",
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "sam-vit-huge" in err


def test_interrupted_cli_leaves_the_old_output_or_none(flat_log, tmp_path, capsys, monkeypatch):
    import vstrong.cli.labels as cli_labels

    out = tmp_path / "out"
    args = [
        "labels",
        "--log",
        str(flat_log.root),
        "--out",
        str(out),
        "--cache-dir",
        str(tmp_path / "cache"),
        "--quiet",
        "--proposer",
        "none",
        "--overlays",
        "1",
    ]
    real = cli_labels.write_overlays

    def interrupted(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_labels, "write_overlays", interrupted)
    assert main(args) == 130
    assert not out.exists()  # no half-written output folder
    assert not list(tmp_path.glob(".out.tmp-*"))
    monkeypatch.setattr(cli_labels, "write_overlays", real)
    assert main(args) == 0
    first = json.loads((out / "summary.json").read_text())
    assert len(list((out / "overlays").glob("*.png"))) == 1
    monkeypatch.setattr(cli_labels, "write_overlays", interrupted)
    assert main([*args[:-1], "3", "--seed", "4"]) == 130
    assert json.loads((out / "summary.json").read_text()) == first  # the old output, whole
    assert len(list((out / "overlays").glob("*.png"))) == 1
    capsys.readouterr()


def test_cli_refuses_to_replace_a_folder_it_did_not_write(flat_log, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    rc = main(
        [
            "labels",
            "--log",
            str(flat_log.root),
            "--out",
            str(out),
            "--cache-dir",
            str(tmp_path / "cache"),
            "--quiet",
            "--proposer",
            "none",
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--out" in err and "notes.txt" in err
    assert (out / "notes.txt").read_text() == "keep me"


@pytest.mark.slow
def test_labels_on_a_small_synthetic_log(tmp_path):
    try:
        from vstrong.sim import SimConfig, synthesize
    except ImportError:
        pytest.skip("vstrong.sim is not available")
    out = tmp_path / "forest"
    synthesize(SimConfig(biome="forest-trail", frames=3, seed=1, width=160, height=120), out)
    log = Log.open(out)
    ls = ensure_labels(log, LabelConfig(), progress=False)
    assert len(ls) + len(ls.skipped) == 3 and len(ls) >= 2
    q = label_quality(log, ls)
    # The label-quality bars (measured on 30-frame logs in docs/labels.md), with a margin for
    # three tiny frames: trajectory precision >= 0.97, classical mask >= 2x at >= 0.9.
    assert q["trajectory_mask"]["precision"] >= 0.97
    assert q["proposer_mask"]["precision"] >= 0.9 and q["mask_over_traj_area"] >= 2.0
    for fl in ls:
        assert not (fl.traj_mask & log.ego_mask).any()
        ego_hit = log.ego_mask[fl.traj_neg[:, 1].astype(int), fl.traj_neg[:, 0].astype(int)]
        assert not ego_hit.any()
        assert np.isfinite(fl.trace_uv[fl.trace_state == 0]).all()


def test_cli_quiet_turns_the_progress_off(flat_log, tmp_path, capsys):
    # The same flag as every other command: progress lines on stderr unless --quiet.
    base = ["labels", "--log", str(flat_log.root), "--proposer", "none", "--overlays", "0"]
    for quiet in (False, True):
        run = tmp_path / ("quiet" if quiet else "loud")
        extra = ["--quiet"] if quiet else []
        args = [*base, "--out", str(run / "out"), "--cache-dir", str(run / "cache"), *extra]
        assert main(args) == 0
        err = capsys.readouterr().err
        progress_lines = [line for line in err.splitlines() if line.startswith("labels ")]
        assert bool(progress_lines) is not quiet, err

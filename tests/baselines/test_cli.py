"""``vstrong train METHOD``: a flag a method does not use is refused, never ignored."""

from __future__ import annotations

from pathlib import Path

import pytest

from ..cli.bad_input import assert_one_line_error, run_vstrong


@pytest.mark.slow
def test_a_baseline_refuses_vstrong_only_settings(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["--log", str(tmp_path / "no-log"), "--out", str(out), "--quiet"]
    line = assert_one_line_error(
        run_vstrong(["train", "schmid", *args, "--config.optim.epochs", "3"]),
        "--config.optim.epochs",
        "--config.schmid.epochs",
    )
    assert "not used by method 'schmid'" in line
    assert_one_line_error(
        run_vstrong(["train", "--method", "seo", *args, "--config.model.ema-alpha", "0.5"]),
        "--config.model.ema-alpha",
    )
    # V-STRONG's own flag does not exist for a baseline (tyro's usage error, as one line)
    assert_one_line_error(
        run_vstrong(["train", "seo", *args, "--mask-weight", "0.5"]), "--mask-weight"
    )
    assert_one_line_error(run_vstrong(["train", "magic", *args]), "unknown method 'magic'")
    assert not out.exists()

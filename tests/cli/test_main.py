import json

import pytest

from tests.cli.bad_input import run_vstrong
from tests.support.logs import write_small_log
from vstrong.cli.main import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_version(capsys):
    import vstrong

    assert main(["--version"]) == 0
    assert vstrong.__version__ in capsys.readouterr().out


def test_unknown_command(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command" in capsys.readouterr().err
    assert main(["logs"]) == 2
    assert "check" in capsys.readouterr().err


@pytest.mark.parametrize("group", ["import", "experiment", "logs"])
def test_command_group_help_lists_its_commands_and_exits_0(group, capsys):
    assert main([group, "--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        if name.split()[0] == group:
            assert f"  {name.split()[1]} " in out, out
    assert main([group, "-h"]) == 0


def test_tyro_usage_box_is_condensed_to_one_line():
    from vstrong.cli.main import condense_usage

    box = (
        "╭─ Value error ──────────────────────────────────────────────────╮\n"
        "│ Error parsing vehicle: track_width: must be positive, got -1.0 │\n"
        "│ ────────────────────────────────────────────────────────────── │\n"
        "│ For full helptext, see vstrong import folder --help            │\n"
        "╰────────────────────────────────────────────────────────────────╯\n"
    )
    assert condense_usage(box) == "--vehicle.track-width: must be positive, got -1.0"
    box = (
        "╭─ Required options ─────────────────────────────╮\n"
        "│ Missing from vstrong train:                    │\n"
        "│     --log [PATH [PATH ...]]                    │\n"
        "│         log folder(s) to train on (required)   │\n"
        "│     --out PATH                                 │\n"
        "│         run folder to write. (required)        │\n"
        "│ ────────────────────────────────────────────── │\n"
        "│ For full helptext, run:                        │\n"
        "│     vstrong train --help                       │\n"
        "╰────────────────────────────────────────────────╯\n"
    )
    assert condense_usage(box, "vstrong train") == (
        "missing required --log [PATH [PATH ...]], --out PATH"
    )
    assert condense_usage("plain text\n  on two lines\n") == "plain text on two lines"


def test_logs_check_ok_and_bad(tmp_path, capsys):
    log = write_small_log(tmp_path / "log")
    assert main(["logs", "check", str(log)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("OK") and "frames" in out
    (log / "images" / "000001.png").unlink()
    assert main(["logs", "check", str(log), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and "frames.csv, line 3" in report["error"]


def test_info_json(capsys):
    assert main(["info", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["packages"]["numpy"] and "weights_dir" in data


@pytest.mark.parametrize("name", [n for n in COMMANDS])
@pytest.mark.slow
def test_every_command_has_help(name):
    # Commands whose module is not built yet are reported by the import, not hidden.
    proc = run_vstrong([*name.split(), "--help"])
    assert proc.returncode == 0, proc.stderr
    assert "usage" in proc.stdout.lower() and len(proc.stdout) > 200

import pytest

from vstrong.cli.main import main
from vstrong.logs import Log


@pytest.mark.slow
def test_synth_command_writes_a_log(tmp_path, capsys):
    out = tmp_path / "log"
    rc = main(
        [
            "synth",
            "--biome",
            "grass-hills",
            "--frames",
            "2",
            "--seed",
            "5",
            "--out",
            str(out),
            "--width",
            "96",
            "--height",
            "72",
            "--quiet",
        ]
    )
    assert rc == 0
    log = Log.open(out)
    assert len(log) == 2 and log.meta.camera.size == (96, 72)
    assert log.meta.source["config"]["seed"] == 5
    assert (out / "preview.png").is_file()
    assert "wrote" in capsys.readouterr().out


def test_synth_unknown_biome_is_one_line(tmp_path, capsys):
    rc = main(["synth", "--biome", "moon", "--frames", "3", "--out", str(tmp_path / "x")])
    assert rc == 1
    err = capsys.readouterr().err
    assert "unknown biome" in err and "forest-trail, desert, grass-hills" in err
    assert "Traceback" not in err


def test_synth_bad_spec_names_file_and_key(tmp_path, capsys):
    spec = tmp_path / "bad.yaml"
    spec.write_text("name: x\nterrain: {relief: [{wavelength: 10, amplitude: foo}]}\n")
    rc = main(["synth", "--biome", str(spec), "--frames", "2", "--out", str(tmp_path / "x")])
    assert rc == 1
    assert f"{spec}: terrain.relief[0].amplitude: must be a number" in capsys.readouterr().err

"""``--backend`` of the commands that run a model: parsed, passed on, ``auto`` by default,
an unknown name refused in one line (the runs themselves are tested where they live)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from vstrong.cli.main import main


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture
def replay_calls(monkeypatch) -> list[dict[str, Any]]:
    """What ``vstrong replay`` would run with (its body replaced)."""
    from vstrong.cli import replay as replay_cli

    calls: list[dict[str, Any]] = []

    def fake(*args: Any) -> int:
        calls.append({"autocast": args[8], "backend": args[9], "learning": args[11]})
        return 0

    monkeypatch.setattr(replay_cli, "_replay", fake)
    return calls


def test_replay_takes_backend_default_auto(replay_calls, tmp_path, capsys) -> None:
    base = ["replay", "--source", str(tmp_path), "--run", str(tmp_path), "--out", str(tmp_path)]
    assert main(base) == 0
    assert main([*base, "--backend", "openvino", "--autocast"]) == 0
    assert main([*base, "--backend", "torch", "--learn"]) == 0
    assert [(c["backend"], c["autocast"]) for c in replay_calls] == [
        ("auto", False),
        ("openvino", True),
        ("torch", False),
    ]
    assert replay_calls[2]["learning"].learn
    assert main([*base, "--backend", "tensorrt"]) == 1
    line = one_error_line(capsys)
    assert "--backend" in line and "tensorrt" in line


def test_replay_learn_gives_the_learner_the_backend(tmp_path, monkeypatch) -> None:
    from vstrong.cli import replay as replay_cli
    from vstrong.runtime import online

    seen: list[Any] = []
    monkeypatch.setattr(online, "build_learner", lambda run, T, cfg, **kw: seen.append(cfg))

    src = SimpleNamespace(name=str(tmp_path), T_base_camera=np.eye(4), ego_mask=None)
    flags = replay_cli.LearnFlags(learn=True)
    replay_cli._learner(tmp_path, src, None, flags, False, "openvino")
    assert seen[0].backend == "openvino"


@pytest.fixture
def online_configs(monkeypatch) -> list[Any]:
    """The configs ``vstrong experiment online`` would run (the experiment replaced)."""
    from vstrong.experiments import online as online_exp

    configs: list[Any] = []

    def fake(out: Path, cfg: Any, progress: bool = True) -> dict[str, Any]:
        configs.append(cfg)
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "tables.md").write_text("tables\n")
        return {"seconds": 0.0}

    monkeypatch.setattr(online_exp, "run_online", fake)
    return configs


def test_experiment_online_takes_backend(online_configs, tmp_path, capsys) -> None:
    base = ["experiment", "online", "--out", str(tmp_path / "o"), "--quiet"]
    assert main(base) == 0
    assert main([*base, "--quick", "--backend", "torch"]) == 0
    assert main([*base, "--config.online.backend", "openvino"]) == 0
    # the flag wins over the config field, as evaluate's --backend does
    assert main([*base, "--config.online.backend", "openvino", "--backend", "torch"]) == 0
    got = [(c.online.backend, c.online.mode) for c in online_configs]
    assert got == [
        ("auto", "thread"),
        ("torch", "sync"),
        ("openvino", "thread"),
        ("torch", "thread"),
    ]
    capsys.readouterr()
    assert main([*base, "--backend", "onnx"]) == 1
    line = one_error_line(capsys)
    assert "--backend" in line and "onnx" in line


def test_predict_and_evaluate_default_to_auto() -> None:
    import inspect

    from vstrong.cli.evaluate import evaluate
    from vstrong.cli.predict import predict
    from vstrong.evaluation.evaluate import EvalConfig
    from vstrong.inference import predict_images
    from vstrong.utils.errors import ConfigError

    assert inspect.signature(predict).parameters["backend"].default == "auto"
    assert inspect.signature(predict_images).parameters["backend"].default == "auto"
    assert inspect.signature(evaluate).parameters["backend"].default is None  # config's
    assert EvalConfig().backend == "auto"
    for name in ("auto", "torch", "openvino"):
        EvalConfig(backend=name).validate()  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"--config\.backend must be 'auto', 'torch' or"):
        EvalConfig(backend="onnx").validate()  # type: ignore[arg-type]


def test_compiled_line_says_converted_or_cached() -> None:
    from vstrong.inference.files import compiled_line

    first = SimpleNamespace(backend="openvino", from_cache=False, compile_seconds=11.96)
    again = SimpleNamespace(backend="openvino", from_cache=True, compile_seconds=0.4)
    assert compiled_line(first) == "openvino encoder converted (first use) and compiled in 12.0 s"
    assert compiled_line(again) == "openvino encoder read from the cache and compiled in 0.4 s"

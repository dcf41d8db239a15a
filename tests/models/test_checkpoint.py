from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
import yaml

import vstrong
from vstrong.models import (
    CheckpointError,
    EncoderMismatchError,
    load_model,
    read_checkpoint,
    save_model,
)
from vstrong.models.checkpoint import read_checkpoint_files


@pytest.fixture
def saved(small_model, tmp_path):
    small_model.update_z(F.normalize(torch.randn(6, 64), dim=1))
    with torch.no_grad():
        for p in small_model.decoder.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_model(small_model, tmp_path / "run", config={"lr": 1e-3, "epochs": 1})
    return small_model, tmp_path / "run"


def test_round_trip(saved):
    model, folder = saved
    assert (folder / "model.safetensors").is_file() and (folder / "model.yaml").is_file()
    assert not list(folder.glob(".*tmp"))  # atomic writes leave no temp files
    loaded = load_model(folder)
    assert loaded.config == model.config
    torch.testing.assert_close(loaded.z, model.z)
    assert bool(loaded.z_initialised)
    x = torch.randn(1, 3, 64, 96)
    model.eval()
    torch.testing.assert_close(loaded(x), model(x))
    _, tensors, meta = read_checkpoint(folder / "model.safetensors")
    assert meta["encoder"] == "efficientnet-lite1" and meta["dim"] == "64"
    assert (meta["input_width"], meta["input_height"]) == ("96", "64")
    assert meta["vstrong_version"] == vstrong.__version__
    assert not any(k.startswith("encoder.") for k in tensors)
    doc = yaml.safe_load((folder / "model.yaml").read_text())
    assert doc["config"] == {"lr": 1e-3, "epochs": 1}
    assert doc["model"]["decoder"]["dim"] == 64


def test_refuses_another_encoder(saved):
    _, folder = saved
    with pytest.raises(EncoderMismatchError, match=r"'efficientnet-lite1'.*'sam-vit-h'"):
        load_model(folder, expect_encoder="sam-vit-h")
    load_model(folder, expect_encoder="efficientnet-lite1")


def test_mixed_folder_is_detected(saved):
    _, folder = saved
    doc = yaml.safe_load((folder / "model.yaml").read_text())
    doc["model"]["encoder"] = "dinov2-small"
    (folder / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CheckpointError, match="dinov2-small"):
        load_model(folder)


def test_missing_and_corrupt_files_are_named(saved, tmp_path):
    _, folder = saved
    with pytest.raises(CheckpointError, match=r"model\.yaml"):
        load_model(tmp_path / "nowhere")
    good = (folder / "model.safetensors").read_bytes()
    (folder / "model.safetensors").write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors.*corrupt"):
        load_model(folder)
    (folder / "model.safetensors").write_bytes(good)
    (folder / "model.yaml").write_text("model: [unclosed")
    with pytest.raises(CheckpointError, match=r"model\.yaml.*corrupt"):
        load_model(folder)


def test_weights_that_do_not_fit_the_config(saved):
    _, folder = saved
    doc = yaml.safe_load((folder / "model.yaml").read_text())
    doc["model"]["decoder"]["hidden"] = 64
    (folder / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CheckpointError, match="does not fit"):
        load_model(folder)


def test_metadata_is_plain_json_header(saved):
    _, folder = saved
    raw = (folder / "model.safetensors").read_bytes()
    header = json.loads(raw[8 : 8 + int.from_bytes(raw[:8], "little")])
    assert header["__metadata__"]["format"] == "1"


def _rewrite(folder, **changes):
    """Rewrite ``model.safetensors`` with some tensors replaced (metadata kept)."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    path = folder / "model.safetensors"
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    tensors = load_file(str(path))
    for name, edit in changes.items():
        tensors[name] = edit(tensors[name].clone())
    save_file(tensors, str(path), metadata=meta)


def _nan_first(t):
    t.view(-1)[0] = float("nan")
    return t


@pytest.mark.parametrize(
    ("tensor", "edit", "reason"),
    [
        ("z", _nan_first, r"'z' holds 1 NaN"),
        ("decoder", _nan_first, r"'decoder\..*' holds 1 NaN"),
        ("decoder", lambda t: t.fill_(float("inf")), r"NaN / infinite"),
        ("z", torch.zeros_like, r"z is zero"),
        ("z_initialised", torch.zeros_like, r"z was never initialised"),
    ],
)
def test_load_refuses_a_broken_model_naming_the_file(saved, tensor, edit, reason):
    from safetensors.torch import load_file

    _, folder = saved
    if tensor == "decoder":  # the first decoder weight, whatever the decoder calls it
        tensor = next(k for k in load_file(str(folder / "model.safetensors")) if "weight" in k)
    _rewrite(folder, **{tensor: edit})
    match = rf"model\.safetensors is not a usable model: .*{reason}"
    with pytest.raises(CheckpointError, match=match) as err:
        load_model(folder)
    assert str(folder) in str(err.value) and "\n" not in str(err.value)


def test_save_refuses_non_finite_tensors_and_writes_nothing(small_model, tmp_path):
    small_model.update_z(F.normalize(torch.randn(6, 64), dim=1))
    with torch.no_grad():
        next(small_model.decoder.parameters()).view(-1)[0] = float("nan")
    with pytest.raises(CheckpointError, match="refusing to save"):
        save_model(small_model, tmp_path / "run")
    assert not (tmp_path / "run" / "model.safetensors").exists()
    assert not (tmp_path / "run" / "model.yaml").exists()


def test_checkpoints_of_the_older_layout_still_load(saved, tmp_path):
    """V-STRONG checkpoints written before the one format for every method had no
    ``method`` / ``format`` keys in ``model.yaml`` and no ``method`` metadata."""
    from safetensors.torch import load_file, save_file

    from vstrong.methods import load_checkpoint, method_of

    model, folder = saved
    old = tmp_path / "old"
    old.mkdir()
    doc = yaml.safe_load((folder / "model.yaml").read_text())
    assert (doc["method"], doc["format"]) == ("vstrong", "1")
    (old / "model.yaml").write_text(
        yaml.safe_dump({"model": doc["model"], "config": doc["config"]})
    )
    from safetensors import safe_open

    with safe_open(str(folder / "model.safetensors"), framework="pt") as f:
        meta = {k: v for k, v in f.metadata().items() if k != "method"}
    save_file(load_file(str(folder / "model.safetensors")), str(old / "model.safetensors"), meta)
    assert method_of(old) == "vstrong"
    for loaded in (load_model(old), load_checkpoint(old)):
        torch.testing.assert_close(loaded.z, model.z, rtol=0, atol=0)
        assert loaded.config == model.config
    # a folder whose YAML says one method and whose weights say another is refused
    doc["method"] = "schmid"
    (old / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CheckpointError, match="mixes two checkpoints"):
        read_checkpoint_files(old)


def test_read_checkpoint_files_refuses_a_broken_model_of_any_method(saved, tmp_path):
    from safetensors.torch import load_file, save_file

    _, folder = saved
    files = read_checkpoint_files(folder)
    assert files.method == "vstrong" and files.metadata["method"] == "vstrong"
    tensors = load_file(str(folder / "model.safetensors"))
    tensors["z"] = torch.full_like(tensors["z"], float("inf"))
    save_file(tensors, str(folder / "model.safetensors"), files.metadata)
    with pytest.raises(CheckpointError, match=r"run/model\.safetensors.*NaN / infinite"):
        read_checkpoint_files(folder)

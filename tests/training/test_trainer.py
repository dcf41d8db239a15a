import json
import os
import shutil
import socket

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file

from vstrong.labels import LabelConfig, SamplingConfig
from vstrong.models.decoder import DecoderConfig
from vstrong.models.model import ModelConfig
from vstrong.training import (
    StopTraining,
    TrainConfig,
    adapt,
    config_from_dict,
    load_run_config,
    train,
)
from vstrong.training.trainer import batches, epoch_order


def small_config(**kw) -> TrainConfig:
    labels = LabelConfig(
        sampling=SamplingConfig(
            traj_positives=32, traj_negatives=64, mask_positives=32, mask_negatives=64
        )
    )
    cfg = TrainConfig(
        model=ModelConfig(
            input_width=128, input_height=96, decoder=DecoderConfig(dim=16, hidden=32)
        ),
        labels=labels,
        checkpoint_every=3,
        **kw,
    )
    return cfg


def weights(run):
    return load_file(str(run / "model.safetensors"))


@pytest.fixture(scope="module")
def cached_log(tiny_forest_log, tmp_path_factory):
    """The tiny log with labels and features already cached (so tests time the decoder)."""
    log = tmp_path_factory.mktemp("train") / "log"
    shutil.copytree(tiny_forest_log, log)
    train(small_config(), [log], log.parent / "warmup", progress=False)
    return log


def test_config_round_trip():
    cfg = small_config(seed=3)
    again = config_from_dict(cfg.to_dict())
    assert again == cfg
    with pytest.raises(ValueError, match="unknown"):
        config_from_dict({"optim": {"nope": 1}})


def test_epoch_order_and_batches():
    assert sorted(epoch_order(10, 0, 0)) == list(range(10))
    assert epoch_order(10, 0, 0) == epoch_order(10, 0, 0)
    assert epoch_order(10, 0, 0) != epoch_order(10, 0, 1)
    assert batches(list(range(5)), 2, 1) == [[0, 1], [2, 3], [4]]
    assert batches(list(range(5)), 2, 2) == [[0, 1], [2, 3]]


def test_train_writes_run_and_learns(cached_log, tmp_path):
    run = tmp_path / "run"
    result = train(small_config(), [cached_log], run, progress=False)
    assert result.steps >= 4 and result.frames >= 8
    for name in (
        "model.safetensors",
        "model.yaml",
        "config.yaml",
        "metrics.jsonl",
        "train_summary.json",
    ):
        assert (run / name).is_file(), name
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, result.steps + 1))
    assert all(torch.isfinite(torch.tensor(x["loss"])) for x in lines)
    assert load_run_config(run) == small_config()
    w = weights(run)
    assert abs(float(w["z"].norm()) - 1.0) < 1e-5


def test_resume_equals_uninterrupted(cached_log, tmp_path):
    cfg = small_config()
    cfg.optim.epochs = 2
    full = tmp_path / "full"
    train(cfg, [cached_log], full, progress=False)
    part = tmp_path / "part"
    with pytest.raises(StopTraining):
        train(cfg, [cached_log], part, progress=False, stop_after=4)
    assert not (part / "model.safetensors").exists()
    resumed = train(cfg, [cached_log], part, progress=False)
    assert resumed.resumed_from == 4
    a, b = weights(full), weights(part)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    steps = [json.loads(x)["step"] for x in (part / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, len(steps) + 1))


def test_resume_refuses_other_config(cached_log, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(StopTraining):
        train(small_config(), [cached_log], run, progress=False, stop_after=3)
    other = small_config()
    other.loss.mask_weight = 0.5
    with pytest.raises(ValueError, match="different config"):
        train(other, [cached_log], run, progress=False)


def test_feature_cache_is_reused(cached_log, tmp_path, monkeypatch):
    from vstrong.models.encoders import Encoder

    calls = []
    original = Encoder.__call__

    def counting(self, *a, **k):
        calls.append(1)
        return original(self, *a, **k)

    monkeypatch.setattr(Encoder, "__call__", counting)
    train(small_config(), [cached_log], tmp_path / "again", progress=False)
    assert calls == []


def test_adapt_few_shot(cached_log, tmp_path, tiny_forest_log):
    base = tmp_path / "base"
    train(small_config(), [cached_log], base, progress=False)
    res = adapt(base, cached_log, tmp_path / "fs", frames=4, epochs=2, progress=False)
    assert res.frames == 4 and res.steps == 4
    a, b = weights(base), weights(tmp_path / "fs")
    assert any(not torch.equal(a[k], b[k]) for k in a if k != "z_initialised")
    with pytest.raises(ValueError, match="positive"):
        adapt(base, cached_log, tmp_path / "bad", frames=0, progress=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, log, run, cfg_dict):
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
    )
    torch.set_num_threads(1)
    from vstrong.training import config_from_dict as build
    from vstrong.training import train as run_train

    try:
        run_train(build(cfg_dict), [log], run, progress=False)
    finally:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def test_ddp_two_gloo_processes_equal_one_process(cached_log, tmp_path):
    cfg = small_config()
    single = tmp_path / "single"
    train(cfg, [cached_log], single, progress=False)
    ddp = tmp_path / "ddp"
    mp.start_processes(
        _ddp_worker,
        args=(2, _free_port(), cached_log, ddp, cfg.to_dict()),
        nprocs=2,
        join=True,
        start_method="spawn",
    )
    a, b = weights(single), weights(ddp)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_update_z_alpha_override_and_warmup_config(cached_log, tmp_path):
    from vstrong.models.model import TraversabilityModel

    m = TraversabilityModel(small_config().model)
    a = torch.nn.functional.normalize(torch.tensor([[1.0] + [0.0] * 15]), dim=1)
    b = torch.nn.functional.normalize(torch.tensor([[0.0, 1.0] + [0.0] * 14]), dim=1)
    m.update_z(a)
    m.update_z(b)  # paper alpha 0.999: z barely moves
    assert float(m.z @ a[0]) > 0.99
    m.update_z(b, alpha=0.0)  # a warm-up step with alpha 0 takes the new mean
    torch.testing.assert_close(m.z, b[0])

    def z_changes(run, warmup):
        cfg = small_config()
        cfg.ema_warmup_steps = warmup
        train(cfg, [cached_log], run, progress=False)
        lines = (run / "metrics.jsonl").read_text().splitlines()
        return [json.loads(x)["z_change"] for x in lines]

    warm, paper = z_changes(tmp_path / "warm", 10), z_changes(tmp_path / "paper", 0)
    # Step 2 is the first EMA update: alpha 2/11 with warm-up vs 0.999 without.
    assert warm[1] > 50 * paper[1]
    assert abs(float(weights(tmp_path / "warm")["z"].norm()) - 1) < 1e-5


def test_adapt_reinitialises_z_unless_kept(cached_log, tmp_path):
    base = tmp_path / "base"
    train(small_config(), [cached_log], base, progress=False)

    def first_z_change(out, reset):
        adapt(base, cached_log, out, frames=4, epochs=1, progress=False, reset_z=reset)
        return json.loads((out / "metrics.jsonl").read_text().splitlines()[0])["z_change"]

    kept = first_z_change(tmp_path / "kept", reset=False)
    fresh = first_z_change(tmp_path / "fresh", reset=True)
    assert kept < 0.01  # one EMA step with alpha 0.999
    assert fresh > 10 * kept  # z replaced by the new log's first-batch mean


def test_encode_images_is_the_encoder_on_prepared_images(cached_log):
    from vstrong.logs import Log
    from vstrong.models.encoders import create_encoder
    from vstrong.models.preprocess import prepare_images
    from vstrong.training.features import encode_images

    log = Log.open(cached_log)
    images = [log.load_image(0), log.load_image(1)]
    encoder = create_encoder("efficientnet-lite0")
    with torch.no_grad():
        reference = encoder(prepare_images(images, (128, 96), encoder.meta.mean, encoder.meta.std))
    out = encode_images(encoder, images, (128, 96))
    assert [f.shape for f in out] == [f.shape for f in reference]
    for f, r in zip(out, reference, strict=True):
        assert f.is_contiguous()  # stored as-is in the cache
        torch.testing.assert_close(f, r, rtol=1e-4, atol=1e-4)  # only the memory layout differs
    (finest,) = encode_images(encoder, images, (128, 96), levels=1)
    torch.testing.assert_close(finest, reference[0], rtol=1e-4, atol=1e-4)


def test_decoder_step_is_the_mean_frame_loss_and_moves_only_the_decoder(cached_log):
    from vstrong.logs import Log
    from vstrong.models.model import TraversabilityModel
    from vstrong.training.data import prepare_log
    from vstrong.training.distributed import DistContext
    from vstrong.training.features import feature_key
    from vstrong.training.trainer import decoder_step, frame_loss

    cfg = small_config()
    mc = cfg.model
    torch.manual_seed(0)
    model = TraversabilityModel(mc)
    key = feature_key(mc.encoder, mc.encoder_weights, 128, 96)
    samples = prepare_log(Log.open(cached_log), cfg.labels, key, 128, 96, model.encoder, "cpu",
                          None, DistContext(), progress=False).samples[:2]
    feats = [torch.stack(x) for x in zip(*(s.cache.load(s.position) for s in samples), strict=True)]
    with torch.no_grad():
        dense = model.decoder(feats)
        expected = torch.stack([frame_loss(dense[j : j + 1], s, 128, 96, 0.05, 0.05).total
                                for j, s in enumerate(samples)]).mean()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.Adam(model.decoder.parameters(), lr=1e-3)
    loss, losses = decoder_step(model.decoder, opt, feats, samples, 128, 96, 0.05, 0.05)
    torch.testing.assert_close(loss, expected)
    assert not loss.requires_grad and len(losses) == 2
    assert losses[0].traj_features.shape == (samples[0].traj_pos.shape[0], 16)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("encoder."))
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("decoder."))

import json
import os
import re
import shutil
import socket
from dataclasses import replace

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file

from tests.support.training import small_config
from vstrong.labels import FootprintConfig
from vstrong.training import (
    StopTraining,
    TrainConfig,
    adapt,
    config_from_dict,
    load_run_config,
    train,
)
from vstrong.training.trainer import Trainer, batches, epoch_order, stop_after


def interrupted(cfg: TrainConfig, log, run, steps: int) -> None:
    """Train into ``run`` until the :func:`stop_after` hook interrupts it after ``steps``."""
    trainer = Trainer(cfg, [log], run, progress=False)
    trainer.after_step = stop_after(steps)
    trainer.run()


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


def test_loss_form_config_validates_round_trips_and_defaults_for_old_files():
    import yaml

    from vstrong.utils.errors import ConfigError

    cfg = small_config()
    assert cfg.loss.form == "infonce"
    cfg.loss.form = "paper"
    cfg.validate()
    assert "form: paper" in cfg.to_yaml()
    again = config_from_dict(yaml.safe_load(cfg.to_yaml()))
    assert again == cfg and again.loss.form == "paper"
    # a config.yaml written before the setting existed has no key: the default applies
    old = small_config().to_dict()
    del old["loss"]["form"]
    assert config_from_dict(old).loss.form == "infonce"
    bad = small_config().to_dict()
    bad["loss"]["form"] = "nope"
    with pytest.raises(ConfigError, match=r"config\.yaml: loss\.form: expected one of"):
        config_from_dict(bad, source="config.yaml")
    cfg.loss.form = "nope"  # type: ignore[assignment]
    with pytest.raises(ConfigError, match=r"^--config\.loss\.form must be one of infonce, paper"):
        cfg.validate()


def test_epoch_order_and_batches():
    assert sorted(epoch_order(10, 0, 0)) == list(range(10))
    assert epoch_order(10, 0, 0) == epoch_order(10, 0, 0)
    assert epoch_order(10, 0, 0) != epoch_order(10, 0, 1)
    assert batches(list(range(5)), 2, 1) == [[0, 1], [2, 3], [4]]
    assert batches(list(range(5)), 2, 2) == [[0, 1], [2, 3]]


@pytest.mark.parametrize(
    ("epochs", "min_steps", "per_epoch", "expected"),
    [
        (1, 0, 30, 1),  # the paper: one pass, however short
        (1, 100, 30, 4),  # 3 passes give 90 < 100 steps: a fourth
        (1, 100, 50, 2),  # exactly reached
        (1, 100, 200, 1),  # a long log is one pass, as before
        (3, 100, 30, 4),  # epochs is a floor too
        (3, 100, 40, 3),  # 120 >= 100: the epochs asked for
        (2, 100, 0, 2),  # no step at all: nothing to repeat
    ],
)
def test_epochs_for_reaches_min_steps_in_whole_passes(epochs, min_steps, per_epoch, expected):
    from vstrong.training.config import OptimConfig

    o = OptimConfig(epochs=epochs, min_steps=min_steps)
    assert o.epochs_for(per_epoch) == expected
    if per_epoch:
        # a naive reference: the fewest whole passes, at least epochs, reaching min_steps
        n = epochs
        while n * per_epoch < min_steps:
            n += 1
        assert o.epochs_for(per_epoch) == n


def test_min_steps_repeats_passes_over_a_short_log_and_adapt_ignores_it(cached_log, tmp_path):
    run = tmp_path / "run"
    cfg = small_config()
    cfg.optim.min_steps = 11
    result = train(cfg, [cached_log], run, progress=False)
    per_epoch = len(batches(list(range(result.frames)), cfg.optim.batch_size, 1))
    passes = -(-11 // per_epoch)
    assert per_epoch < 11 and result.steps == passes * per_epoch
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["epochs"] == passes and summary["steps"] == result.steps
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert sorted({x["epoch"] for x in lines}) == list(range(passes))
    # few-shot adaptation is the paper's protocol (frames x epochs), not a step budget
    res = adapt(run, cached_log, tmp_path / "fs", frames=4, epochs=2, progress=False)
    assert res.steps == 4


def test_a_config_written_before_min_steps_keeps_its_one_pass_schedule():
    data = TrainConfig().to_dict()
    assert data["optim"]["min_steps"] == 100
    del data["optim"]["min_steps"]
    assert config_from_dict(data).optim.min_steps == 0
    assert config_from_dict(TrainConfig().to_dict()).optim.min_steps == 100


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


@pytest.mark.slow
def test_resume_equals_uninterrupted(cached_log, tmp_path):
    cfg = small_config()
    cfg.optim.epochs = 2
    full = tmp_path / "full"
    train(cfg, [cached_log], full, progress=False)
    part = tmp_path / "part"
    with pytest.raises(StopTraining):
        interrupted(cfg, cached_log, part, 4)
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
        interrupted(small_config(), cached_log, run, 3)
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


@pytest.mark.slow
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
    # Equal up to float rounding: one process sums the batch's gradients in one pass, two
    # processes all-reduce their halves, and Adam's 1 / sqrt(v) scales the last-bit
    # difference of a weight whose gradient is nearly zero (seen: one of 3584 stride-16
    # lateral weights 3e-6 apart after 8 steps).
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-5, msg=k)


@pytest.mark.slow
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


@pytest.mark.slow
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
    from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
    from vstrong.models.preprocess import prepare_images
    from vstrong.training.features import encode_images

    log = Log.open(cached_log)
    images = [log.load_image(0), log.load_image(1)]
    encoder = create_encoder(DEFAULT_ENCODER)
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
    samples = prepare_log(
        Log.open(cached_log),
        cfg.labels,
        key,
        128,
        96,
        model.encoder,
        "cpu",
        None,
        DistContext(),
        progress=False,
    ).samples[:2]
    feats = [torch.stack(x) for x in zip(*(s.cache.load(s.position) for s in samples), strict=True)]
    with torch.no_grad():
        dense = model.decoder(feats)
        expected = torch.stack(
            [
                frame_loss(dense[j : j + 1], s, 128, 96, 0.05, 0.05).total
                for j, s in enumerate(samples)
            ]
        ).mean()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.Adam(model.decoder.parameters(), lr=1e-3)
    loss, losses = decoder_step(model.decoder, opt, feats, samples, 128, 96, 0.05, 0.05)
    torch.testing.assert_close(loss, expected)
    assert not loss.requires_grad and len(losses) == 2
    assert losses[0].traj_features.shape == (samples[0].traj_pos.shape[0], 16)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("encoder."))
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("decoder."))


# --- refusing nonsense hyper-parameters and stopping on divergence ---------------------


@pytest.mark.parametrize(
    ("edit", "flag"),
    [
        (lambda c: setattr(c.optim, "lr", float("nan")), "--lr"),
        (lambda c: setattr(c.optim, "lr", -1.0), "--lr"),
        (lambda c: setattr(c.optim, "lr", float("inf")), "--lr"),
        (lambda c: setattr(c.optim, "weight_decay", -1.0), "--config.optim.weight-decay"),
        (lambda c: setattr(c.optim, "epochs", 0), "--epochs"),
        (lambda c: setattr(c.optim, "epochs", -1), "--epochs"),
        (lambda c: setattr(c.optim, "min_steps", -1), "--config.optim.min-steps"),
        (lambda c: setattr(c.optim, "min_steps", 2.5), "--config.optim.min-steps"),
        (lambda c: setattr(c.optim, "batch_size", 0), "--batch-size"),
        (lambda c: setattr(c.optim, "batch_size", -2), "--batch-size"),
        (lambda c: setattr(c.loss, "tau", 0.0), "--config.loss.tau"),
        (lambda c: setattr(c.loss, "tau", -0.05), "--config.loss.tau"),
        (lambda c: setattr(c.loss, "mask_weight", float("nan")), "--mask-weight"),
        (lambda c: setattr(c.loss, "mask_weight", 1.5), "--mask-weight"),
        (lambda c: setattr(c.loss, "mask_weight", -0.1), "--mask-weight"),
        (lambda c: setattr(c.loss, "form", "nope"), "--config.loss.form"),
        (lambda c: setattr(c, "checkpoint_every", 0), "--config.checkpoint-every"),
        (
            lambda c: setattr(c, "labels", replace(c.labels, footprint=FootprintConfig(horizon=0))),
            "--config.labels.footprint.horizon",
        ),
        (
            lambda c: setattr(
                c, "labels", replace(c.labels, footprint=FootprintConfig(min_depth_m=-1.0))
            ),
            "--config.labels.footprint.min-depth-m",
        ),
        (lambda c: setattr(c, "max_frames", 0), "--max-frames"),
        (lambda c: setattr(c, "ema_warmup_steps", -1), "--config.ema-warmup-steps"),
        (lambda c: setattr(c, "device", "banana"), "--device"),
        (lambda c: setattr(c, "device", "meta"), "--device"),
    ],
)
def test_train_refuses_nonsense_config_before_any_work(edit, flag, tmp_path, monkeypatch):
    from vstrong.training import trainer
    from vstrong.utils.errors import ConfigError

    def no_work(*a, **k):
        raise AssertionError("a bad config must be refused before the logs are opened")

    monkeypatch.setattr(trainer.Log, "open", no_work)
    cfg = small_config()
    edit(cfg)
    with pytest.raises(ConfigError, match=re.escape(flag)) as err:
        train(cfg, [tmp_path / "log"], tmp_path / "run", progress=False)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "run").exists()


def test_train_refuses_unknown_proposer_and_missing_cuda(tmp_path):
    import dataclasses

    from vstrong.training.config import check_can_train
    from vstrong.utils.errors import ConfigError

    cfg = small_config()
    cfg.labels = dataclasses.replace(
        cfg.labels, proposer=dataclasses.replace(cfg.labels.proposer, name="nope")
    )
    with pytest.raises(ConfigError, match=r"--proposer .*classical.*'nope'"):
        check_can_train(cfg)
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="--device cuda: CUDA is not available"):
            check_can_train(small_config(device="cuda"))
    check_can_train(small_config())  # the defaults are fine


def test_train_without_logs_or_labelled_frames_is_a_user_error(cached_log, tmp_path):
    from vstrong.training.errors import NoTrainingDataError
    from vstrong.utils.errors import UserError

    assert issubclass(NoTrainingDataError, UserError)
    with pytest.raises(NoTrainingDataError, match="at least one log"):
        train(small_config(), [], tmp_path / "run", progress=False)
    with pytest.raises(NoTrainingDataError, match="no labelled frames"):
        train(small_config(), [cached_log], tmp_path / "run", frames={0: []}, progress=False)


def _nan_at_step(monkeypatch, bad_step: int, what: str) -> None:
    """Make step ``bad_step`` of the next training produce a NaN loss or weight."""
    from vstrong.training import trainer

    real = trainer.decoder_step
    calls = []

    def step(decoder, optimizer, *a, **k):
        loss, losses = real(decoder, optimizer, *a, **k)
        calls.append(1)
        if len(calls) == bad_step:
            if what == "loss":
                loss = torch.full_like(loss, float("nan"))
            else:
                with torch.no_grad():
                    next(decoder.parameters()).view(-1)[0] = float("inf")
        return loss, losses

    monkeypatch.setattr(trainer, "decoder_step", step)


@pytest.mark.parametrize("what", ["loss", "weight"])
def test_train_stops_at_the_first_non_finite_step_and_saves_nothing_of_it(
    cached_log, tmp_path, monkeypatch, what
):
    from vstrong.training.errors import TrainingDivergedError

    # Step 3 is a checkpoint step (checkpoint_every=3): the broken model must not reach
    # state/ either, and the step-3 checkpoint must not be written.
    _nan_at_step(monkeypatch, 3, what)
    run = tmp_path / "run"
    with pytest.raises(TrainingDivergedError) as err:
        train(small_config(), [cached_log], run, progress=False)
    msg = str(err.value)
    assert err.value.step == 3 and "step 3 of" in msg and "\n" not in msg
    assert ("loss is nan" if what == "loss" else "decoder weight") in msg
    assert "--lr" in msg and "--config.loss.tau" in msg and "--mask-weight" in msg
    assert not (run / "model.safetensors").exists()
    assert not (run / "train_summary.json").exists()
    assert not (run / "state").exists()


def test_train_with_a_huge_learning_rate_diverges_with_a_hint(cached_log, tmp_path):
    from vstrong.training.errors import TrainingDivergedError

    cfg = small_config()
    cfg.optim.lr = 1e12
    cfg.checkpoint_every = 1  # a checkpoint after every good step: none may be broken
    run = tmp_path / "run"
    with pytest.raises(TrainingDivergedError, match=r"--lr 1e\+12 is far above") as err:
        train(cfg, [cached_log], run, progress=False)
    assert not (run / "model.safetensors").exists()
    if (run / "state" / "model.safetensors").exists():
        w = load_file(str(run / "state" / "model.safetensors"))
        assert all(torch.isfinite(v).all() for v in w.values() if v.is_floating_point())
        assert err.value.step > 1


def test_adapt_refuses_a_broken_checkpoint_and_stops_on_divergence(cached_log, tmp_path):
    from safetensors.torch import save_file

    from vstrong.models import CheckpointError
    from vstrong.training.errors import TrainingDivergedError
    from vstrong.utils.errors import ConfigError

    base = tmp_path / "base"
    train(small_config(), [cached_log], base, progress=False)
    with pytest.raises(TrainingDivergedError):
        adapt(base, cached_log, tmp_path / "fs", frames=4, lr=1e12, progress=False)
    assert not (tmp_path / "fs" / "model.safetensors").exists()
    with pytest.raises(ConfigError, match="--epochs"):
        adapt(base, cached_log, tmp_path / "fs0", frames=4, epochs=0, progress=False)
    with pytest.raises(ConfigError, match="--frames"):
        adapt(base, cached_log, tmp_path / "fs0", frames=0, progress=False)

    broken = tmp_path / "broken"
    shutil.copytree(base, broken)
    w = load_file(str(broken / "model.safetensors"))
    w["z"] = torch.full_like(w["z"], float("nan"))
    save_file(w, str(broken / "model.safetensors"), metadata=_metadata(base))
    with pytest.raises(CheckpointError, match=r"broken.*model\.safetensors.*'z'.*NaN"):
        adapt(broken, cached_log, tmp_path / "fs2", frames=4, progress=False)
    assert not (tmp_path / "fs2").exists()


def _metadata(run):
    from safetensors import safe_open

    with safe_open(str(run / "model.safetensors"), framework="pt") as f:
        return f.metadata()


def test_step_stats_reduce_every_field_in_one_collective():
    from vstrong.training.trainer import FrameLoss, StepStats

    class Twice:
        """A fake two-rank group whose other rank holds the same numbers."""

        calls = 0

        def all_reduce_sum(self, t):
            Twice.calls += 1
            return t.mul_(2)

    f = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), dim=1)
    frames = [
        FrameLoss(torch.tensor(1.0), torch.tensor(0.5), None, f[:2]),
        FrameLoss(torch.tensor(3.0), torch.tensor(1.5), torch.tensor(2.0), f[2:]),
    ]
    stats = StepStats.of(torch.tensor(2.0), frames, 2).all_reduced(Twice())
    assert Twice.calls == 1
    torch.testing.assert_close(stats.positive_sum, 2 * f.sum(0))
    assert float(stats.positive_count) == 6 and float(stats.loss) == 4.0
    assert float(stats.loss_traj) == 2.0  # twice the mean of 0.5 and 1.5
    torch.testing.assert_close(stats.positive_mean(), f.sum(0) / 3)
    assert bool(stats.finite())


def test_frame_loss_weighs_its_terms_as_the_paper():
    from vstrong.training.data import Sample
    from vstrong.training.trainer import frame_loss

    torch.manual_seed(0)
    dense = torch.nn.functional.normalize(torch.randn(1, 16, 12, 16), dim=1)
    uv = torch.rand(24, 2) * torch.tensor([127.0, 95.0])
    with_mask = Sample(None, 0, uv[:8], uv[8:16], uv[16:20], uv[20:])  # type: ignore[arg-type]
    fl = frame_loss(dense, with_mask, 128, 96, 0.05, 0.3)
    assert fl.mask is not None
    torch.testing.assert_close(fl.total, 0.7 * fl.traj + 0.3 * fl.mask)
    # no accepted mask: the mask term is absent, the trajectory term keeps its (1 - w)
    none = torch.zeros(0, 2)
    no_mask = Sample(None, 0, uv[:8], uv[8:16], none, none)  # type: ignore[arg-type]
    fl = frame_loss(dense, no_mask, 128, 96, 0.05, 0.3)
    assert fl.mask is None
    torch.testing.assert_close(fl.total, 0.7 * fl.traj)


def test_train_with_the_paper_loss_form(cached_log, tmp_path):
    """``loss.form: paper`` trains, stays finite, and is the loss the steps used: its per-pair
    term ``d`` is below InfoNCE's ``softplus(d)``, so from the same start (seed, data,
    initial decoder) its first loss is lower."""
    from vstrong.evaluation.stages import train_stage

    first = {}
    for form in ("infonce", "paper"):
        cfg = small_config()
        cfg.loss.form = form
        run = tmp_path / form
        result = train(cfg, [cached_log], run, progress=False)
        assert load_run_config(run).loss.form == form
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert len(lines) == result.steps >= 4
        for x in lines:
            assert all(torch.isfinite(torch.tensor(x[k])) for k in ("loss", "loss_traj"))
        assert all(torch.isfinite(v).all() for v in weights(run).values())
        first[form] = lines[0]["loss_traj"]
    assert first["paper"] < first["infonce"]
    # every cached stage that trains is keyed by the whole TrainConfig, so by the form too
    paper = small_config()
    paper.loss.form = "paper"
    keys = {train_stage(tmp_path / "s", "vstrong", c, []).key for c in (small_config(), paper)}
    assert len(keys) == 2


def test_without_mask_means_no_mask_anywhere(cached_log, tmp_path):
    """w = 0 trains with the proposer off: with masks computed, the trajectory term would
    still draw its negatives outside them, and "w/o mask" would use the mask."""
    from vstrong.training.config import without_unused_masks

    cfg = small_config()
    assert cfg.labels.proposer.name != "none"
    assert without_unused_masks(cfg) is cfg
    cfg.loss.mask_weight = 0.0
    off = without_unused_masks(cfg)
    assert off.labels.proposer.name == "none" and cfg.labels.proposer.name != "none"
    assert off.labels.sampling == cfg.labels.sampling and off.model == cfg.model
    run = tmp_path / "run"
    train(cfg, [cached_log], run, progress=False)
    assert load_run_config(run).labels.proposer.name == "none"
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["frames"] >= 8
    # Every frame trained without a mask term: the loss is (1 - 0) * L_traj.
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert all(x["loss_mask"] is None for x in lines)
    assert all(abs(x["loss"] - x["loss_traj"]) < 1e-5 for x in lines)

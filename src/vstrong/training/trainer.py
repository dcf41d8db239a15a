"""The V-STRONG training loop: frozen encoder (cached features), trainable decoder, pixel
contrastive loss on trajectory and mask samples, EMA traversability vector.

One process or many (torchrun / gloo / NCCL) run the same code: labels and features are
computed sharded across ranks, each optimiser step sees ``batch_size`` frames in total,
split evenly over the ranks, and the EMA update uses the all-reduced positive features, so
N processes give the same weights as one process with the same global batch.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from vstrong.logs import Log
from vstrong.losses import pixel_contrastive_loss
from vstrong.models.checkpoint import check_model, load_model, save_model
from vstrong.models.decoder import sample_points
from vstrong.models.errors import CheckpointError
from vstrong.models.model import TraversabilityModel
from vstrong.training.config import TrainConfig, check_can_train, config_from_dict
from vstrong.training.data import PreparedLog, Sample, prepare_log
from vstrong.training.distributed import DistContext, init_distributed
from vstrong.training.errors import (
    NoTrainingDataError,
    TrainingDivergedError,
    TrainingStateError,
)
from vstrong.training.features import feature_key
from vstrong.training.runfolder import (
    check_resumable,
    claim_run_folder,
    new_run_id,
    precheck_state,
    prepare_state,
    safetensors_metadata,
    stamp_safetensors,
    training_data,
    write_manifest,
    write_state,
)
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text
from vstrong.utils.errors import ConfigError

STATE_DIR = "state"


@dataclass
class TrainResult:
    run: Path
    steps: int
    frames: int
    skipped: dict[str, int] = field(default_factory=dict)
    final_loss: float = float("nan")
    resumed_from: int = 0
    seconds: float = 0.0


class StopTraining(Exception):  # noqa: N818 - control flow for tests of interruption
    """Raised by ``stop_after`` to simulate an interruption after a checkpoint."""


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The frame order of an epoch: a permutation fixed by (seed, epoch)."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(n, generator=g).tolist()


def batches(order: list[int], batch_size: int, world_size: int) -> list[list[int]]:
    """Global batches; a last batch that cannot be split evenly over ranks is dropped."""
    out = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
    if world_size > 1 and out and len(out[-1]) % world_size:
        out.pop()
    return out


@dataclass
class FrameLoss:
    """The loss terms of one frame, and what the EMA update of z needs from it."""

    total: torch.Tensor
    traj: torch.Tensor
    mask: torch.Tensor | None
    """None when the frame has no accepted mask proposal."""
    traj_features: torch.Tensor
    """(N, D) unit features of the trajectory positives (detached)."""


def frame_loss(
    dense: torch.Tensor, s: Sample, width: int, height: int, tau: float, mask_weight: float
) -> FrameLoss:
    """Loss of one frame from its decoded (1, D, h, w) map."""
    parts = [s.traj_pos, s.traj_neg, s.mask_pos, s.mask_neg]
    uv = torch.cat(parts).to(dense.device)
    feats = sample_points(dense, uv[None], (width, height))[0]
    f_tp, f_tn, f_mp, f_mn = torch.split(feats, [p.shape[0] for p in parts])
    l_traj = pixel_contrastive_loss(f_tp, f_tn, tau)
    l_mask = pixel_contrastive_loss(f_mp, f_mn, tau) if s.has_mask else None
    # A frame without an accepted mask contributes no mask term (DESIGN.md step 3).
    total = (1 - mask_weight) * l_traj + (mask_weight * l_mask if l_mask is not None else 0.0)
    return FrameLoss(total, l_traj, l_mask, f_tp.detach())


def decoder_step(
    decoder: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    features: list[torch.Tensor],
    batch: Sequence[Sample],
    width: int,
    height: int,
    tau: float,
    mask_weight: float,
) -> tuple[torch.Tensor, list[FrameLoss]]:
    """One optimiser step of the decoder on a batch of encoder features.

    Args:
        features: one ``(B, C_i, h_i, w_i)`` tensor per encoder scale, B = ``len(batch)``.
        batch: the frames' label samples, in the order of the feature batch.

    Returns:
        The (detached) mean loss over the frames and each frame's :class:`FrameLoss`.
    """
    dense = decoder(features)
    losses = [
        frame_loss(dense[j : j + 1], s, width, height, tau, mask_weight)
        for j, s in enumerate(batch)
    ]
    loss = torch.stack([fl.total for fl in losses]).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach(), losses


def _state_bytes(optimizer: torch.optim.Optimizer, step: int, run_id: str = "") -> bytes:
    """The optimiser state as safetensors; the step and run id go in the metadata so a
    resume can check this file belongs with ``state/model.safetensors``."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, float]] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v) and v.ndim > 0:
                tensors[f"{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[k] = float(v)
    meta = {
        "step": str(step),
        "run_id": run_id,
        "scalars": json.dumps(scalars),
        "param_groups": json.dumps(sd["param_groups"]),
    }
    return st_save(tensors, metadata=meta)


def _load_state(path: Path, optimizer: torch.optim.Optimizer) -> int:
    """Load the optimiser state written by :func:`_state_bytes`; returns its step.

    Raises:
        TrainingStateError: naming the file, for anything that is not such a file.
    """

    def unreadable(why: str) -> TrainingStateError:
        return TrainingStateError(
            f"{path}: unreadable training state ({why}); rerun with --no-resume to start "
            "over, or use another --out"
        )

    try:
        data = st_load(path.read_bytes())
    except (OSError, SafetensorError, ValueError) as e:
        raise unreadable((str(e).splitlines() or [type(e).__name__])[0]) from None
    meta = safetensors_metadata(path)
    try:
        scalars = json.loads(meta["scalars"])
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, v in data.items():
            pid, name = key.split(".", 1)
            state.setdefault(int(pid), {})[name] = v
        for pid, st in scalars.items():
            for k, v in st.items():
                state.setdefault(int(pid), {})[k] = torch.tensor(v)
        groups = json.loads(meta["param_groups"])
        optimizer.load_state_dict({"state": state, "param_groups": groups})
        return int(meta["step"])
    except KeyError as e:
        raise unreadable(f"missing {e}") from None
    except (ValueError, TypeError, AttributeError) as e:
        raise unreadable((str(e).splitlines() or [type(e).__name__])[0]) from None


def _non_finite(stats: torch.Tensor, model: TraversabilityModel) -> str | None:
    """What of a training step is NaN / infinite (the loss, a weight, z), or None.

    ``stats`` holds the step's reduced positive-feature sum, count, loss and trajectory
    loss. One device sync when everything is finite, which is every step of a sane run.
    """
    weights = list(model.decoder.parameters())
    finite = torch.stack(
        [torch.isfinite(stats).all(), torch.isfinite(model.z).all()]
        + [torch.isfinite(p).all() for p in weights]
    )
    if bool(finite.all()):
        return None
    if not bool(torch.isfinite(stats[-2:]).all()):
        return f"the loss is {float(stats[-2]):g}"
    if not bool(finite[0]):
        return "the decoder's features are NaN / infinite"
    for name, p in model.decoder.named_parameters():
        if not bool(torch.isfinite(p).all()):
            return f"the decoder weight {name} is NaN / infinite after the update"
    return "the traversability vector z is NaN / infinite"


def _diverged(problem: str, step: int, total: int, config: TrainConfig) -> TrainingDivergedError:
    lr, tau, w = config.optim.lr, config.loss.tau, config.loss.mask_weight
    hints = []
    if lr > 1e-2:
        hints.append(f"--lr {lr:g} is far above the paper's 1e-3")
    if tau < 1e-2:
        hints.append(f"--config.loss.tau {tau:g} is far below the paper's 0.05")
    cause = "; ".join(hints) or (
        f"the learning rate is too high for this data (--lr {lr:g}; try 10x lower), or "
        f"check --config.loss.tau ({tau:g}) and --mask-weight ({w:g})"
    )
    return TrainingDivergedError(
        f"training diverged at step {step} of {total}: {problem}. Likely cause: {cause}. "
        "Nothing of the diverged model was saved; fix the cause and rerun into a new --out",
        step,
    )


def _read_metrics(path: Path, upto: int) -> list[str]:
    if not path.is_file():
        return []
    lines = []
    for text in path.read_text().splitlines():
        if text.strip() and json.loads(text).get("step", 0) <= upto:
            lines.append(text)
    return lines


def train(
    config: TrainConfig,
    logs: Sequence[str | Path | Log],
    out: str | Path,
    model: TraversabilityModel | None = None,
    frames: dict[int, list[int]] | None = None,
    resume: bool = True,
    progress: bool = True,
    stop_after: int | None = None,
    ctx: DistContext | None = None,
) -> TrainResult:
    """Train (or continue training) a traversability model and write the run folder.

    The run folder is locked for the whole run (rank 0 holds ``out/.lock``; a second run
    into it fails at once), and refused if it holds files a run does not write
    (:mod:`vstrong.training.runfolder`).

    Args:
        config: the run's configuration (paper defaults).
        logs: log folders (or opened logs) to train on, together.
        out: the run folder: ``model.safetensors`` + ``model.yaml`` (the model),
            ``config.yaml``, ``metrics.jsonl``, ``state/`` (resumable checkpoint).
        model: start from this model (few-shot adaptation) instead of a fresh decoder.
        frames: per log (by position in ``logs``), the frame positions to use.
        resume: continue from ``out/state`` when present (refused unless it was made
            with the same config and data, see :func:`runfolder.check_resumable`);
            False starts over, deleting ``out/state`` only if vstrong wrote it.
        progress: show progress bars.
        stop_after: stop (raising StopTraining) after this many steps, right after a
            checkpoint; used to test interruption.
        ctx: distributed context (default: from the environment, torchrun style).

    Returns:
        A :class:`TrainResult`.

    Raises:
        ConfigError: a value that makes no sense (``check_can_train``), before any work.
        NoTrainingDataError: no logs, or no labelled frame in them.
        TrainingDivergedError: the loss, a decoder weight or z became NaN / infinite; the
            run stops at that step and saves nothing of it (no model, no checkpoint).
    """
    # Before any work and before the run folder is claimed: a bad flag must cost neither
    # a label / feature pass nor leave a run folder behind.
    check_can_train(config)
    if not logs:
        raise NoTrainingDataError("train needs at least one log (--log LOG [LOG ...])")
    ctx = ctx or init_distributed(config.device)
    if config.optim.batch_size % ctx.world_size:
        raise ConfigError(
            f"--batch-size {config.optim.batch_size} cannot be split evenly over "
            f"{ctx.world_size} processes; use a multiple of {ctx.world_size}"
        )
    with claim_run_folder(Path(out), main=ctx.is_main):
        # What can be checked of state/ without the data, before the label / feature pass.
        precheck_state(Path(out) / STATE_DIR, resume, yaml.safe_load(config.to_yaml()))
        return _train(config, logs, out, model, frames, resume, progress, stop_after, ctx)


def _train(
    config: TrainConfig,
    logs: Sequence[str | Path | Log],
    out: str | Path,
    model: TraversabilityModel | None = None,
    frames: dict[int, list[int]] | None = None,
    resume: bool = True,
    progress: bool = True,
    stop_after: int | None = None,
    ctx: DistContext | None = None,
) -> TrainResult:
    """:func:`train` itself, run while the run folder is locked."""
    t_start = time.perf_counter()
    out = Path(out)
    ctx = ctx or init_distributed(config.device)
    opened = [lg if isinstance(lg, Log) else Log.open(lg) for lg in logs]
    torch.manual_seed(config.seed)
    if model is None:
        model = TraversabilityModel(config.model)
    model = model.to(config.device)
    mc = config.model
    width, height = mc.input_width, mc.input_height
    key = feature_key(mc.encoder, mc.encoder_weights, width, height)

    prepared: list[PreparedLog] = []
    for li, log in enumerate(opened):
        prepared.append(
            prepare_log(
                log,
                config.labels,
                key,
                width,
                height,
                model.encoder,
                config.device,
                config.cache_dir,
                ctx,
                max_frames=config.max_frames,
                frames=None if frames is None else frames.get(li),
                progress=progress,
            )
        )
    samples = [s for p in prepared for s in p.samples]
    skipped: dict[str, int] = {}
    for p in prepared:
        for k, v in p.skipped.items():
            skipped[k] = skipped.get(k, 0) + v
    if not samples:
        raise NoTrainingDataError(
            f"no labelled frames to train on (skipped: {skipped or 'none'}); check the logs' "
            "poses and depth with `vstrong labels`"
        )

    params = [p for p in model.decoder.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    decoder: torch.nn.Module = model.decoder
    if ctx.enabled:
        decoder = DistributedDataParallel(model.decoder)

    state_dir = out / STATE_DIR
    metrics_path = out / "metrics.jsonl"
    config_text = config.to_yaml()
    start_step = 0
    # What this run trains on, recorded in the state: resuming on other data would give a
    # model of two data sets that its summary calls one.
    data = training_data(prepared)
    run_id = new_run_id()
    if ctx.is_main:
        prepare_state(out, resume)
    ctx.barrier()
    if resume and (state_dir.exists() or state_dir.is_symlink()):
        manifest = check_resumable(state_dir, yaml.safe_load(config_text), data)
        try:
            restored = load_model(
                state_dir, encoder_weights=mc.encoder_weights, expect_encoder=mc.encoder
            )
        except CheckpointError as e:
            raise TrainingStateError(
                f"{e}; rerun with --no-resume to start over, or use another --out"
            ) from None
        model.decoder.load_state_dict(restored.decoder.state_dict())
        model.z.copy_(restored.z)
        model.z_initialised.copy_(restored.z_initialised)
        start_step = _load_state(state_dir / "trainer.safetensors", optimizer)
        run_id = str(manifest["run_id"])
    metric_lines = _read_metrics(metrics_path, start_step) if start_step else []

    plan: list[tuple[int, list[int]]] = []
    for epoch in range(config.optim.epochs):
        for b in batches(
            epoch_order(len(samples), config.seed, epoch), config.optim.batch_size, ctx.world_size
        ):
            plan.append((epoch, b))
    total_steps = len(plan)

    def fill_state(folder: Path, step: int) -> None:
        save_model(model, folder, config.to_dict())
        stamp_safetensors(folder / "model.safetensors", run_id, step)
        atomic_write_bytes(folder / "trainer.safetensors", _state_bytes(optimizer, step, run_id))
        atomic_write_text(folder / "config.yaml", config_text)
        write_manifest(folder, run_id, step, data)  # last: it marks the folder complete

    def checkpoint(step: int) -> None:
        if ctx.is_main:
            # Metrics first: lines past the state's step are dropped on resume, while lines
            # missing up to it would be lost.
            atomic_write_text(metrics_path, "".join(line + "\n" for line in metric_lines))
            # The whole state as one unit, so its files always belong to one step.
            write_state(out, lambda folder: fill_state(folder, step))
        ctx.barrier()

    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "config.yaml", config_text)
    bar = tqdm(
        total=total_steps,
        initial=start_step,
        desc="train",
        unit="step",
        disable=not progress or not ctx.is_main,
    )
    last_loss = float("nan")
    model.decoder.train()
    for step in range(start_step, total_steps):
        epoch, batch = plan[step]
        local = [samples[i] for i in batch[ctx.rank :: ctx.world_size]]
        feats = [
            torch.stack(level).to(config.device)
            for level in zip(*(s.cache.load(s.position) for s in local), strict=True)
        ]
        loss, losses = decoder_step(
            decoder,
            optimizer,
            feats,
            local,
            width,
            height,
            config.loss.tau,
            config.loss.mask_weight,
        )

        with torch.no_grad():
            # EMA input: the mean of the (normalised) trajectory-positive features of the
            # whole global batch, from the decoder as it was for this step's loss.
            pos_sum = torch.zeros(model.z.shape[0], device=loss.device)
            count = torch.zeros((), device=loss.device)
            for fl in losses:
                pos_sum += fl.traj_features.sum(0)
                count += fl.traj_features.shape[0]
            stats = torch.cat(
                [
                    pos_sum,
                    count[None],
                    torch.stack([loss, torch.stack([fl.traj for fl in losses]).mean().detach()]),
                ]
            )
            ctx.all_reduce_sum(stats)
            z_before = model.z.clone()
            alpha = mc.ema_alpha
            if config.ema_warmup_steps > 0:
                alpha = min(alpha, (1 + step) / (config.ema_warmup_steps + step))
            model.update_z((stats[:-3] / stats[-3].clamp_min(1))[None], alpha=alpha)
            last_loss = float(stats[-2] / ctx.world_size)
            # Checked on the all-reduced stats and the (replicated) weights, so every rank
            # stops at the same step instead of one waiting for the others in a barrier.
            problem = _non_finite(stats, model)
        if problem is not None:
            bar.close()
            raise _diverged(problem, step + 1, total_steps, config)
        masks = [fl.mask for fl in losses if fl.mask is not None]
        record = {
            "step": step + 1,
            "epoch": epoch,
            "loss": round(last_loss, 6),
            "loss_traj": round(float(stats[-1] / ctx.world_size), 6),
            "loss_mask": round(float(torch.stack(masks).detach().mean()), 6) if masks else None,
            "frames": len(batch),
            "z_change": round(float((model.z - z_before).norm()), 8),
        }
        metric_lines.append(json.dumps(record))
        bar.update(1)
        bar.set_postfix(loss=f"{last_loss:.4f}")
        done = step + 1
        if done % config.checkpoint_every == 0 or done == total_steps:
            checkpoint(done)
        if stop_after is not None and done >= stop_after and done < total_steps:
            if done % config.checkpoint_every:
                checkpoint(done)
            bar.close()
            raise StopTraining(f"stopped after step {done}")
    bar.close()
    if start_step >= total_steps and ctx.is_main:
        atomic_write_text(metrics_path, "".join(line + "\n" for line in metric_lines))
    if not bool(model.z_initialised):
        raise NoTrainingDataError(
            f"no batch had a trajectory-positive pixel, so the traversability vector z was "
            f"never set and nothing was saved to {out}; check the logs with `vstrong labels`"
        )
    # The step loop stops on the first non-finite value; this guards the resumed and
    # adapted paths too, so a broken model never reaches model.safetensors.
    check_model(model, str(out))
    model.decoder.eval()
    n_frames = len(samples)
    result = TrainResult(
        out, total_steps, n_frames, skipped, last_loss, start_step, time.perf_counter() - t_start
    )
    if ctx.is_main:
        save_model(model, out, config.to_dict())
        summary = {
            "steps": total_steps,
            "frames": n_frames,
            "skipped": skipped,
            "final_loss": last_loss,
            "resumed_from": start_step,
            "seconds": round(result.seconds, 2),
            "logs": [str(lg.root) for lg in opened],
            "world_size": ctx.world_size,
        }
        atomic_write_text(out / "train_summary.json", json.dumps(summary, indent=2))
    ctx.barrier()
    return result


def load_run_config(run: str | Path) -> TrainConfig:
    """The TrainConfig a run folder was trained with."""
    path = Path(run) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a vstrong run folder (config.yaml is missing)")
    return config_from_dict(yaml.safe_load(path.read_text()), source=path)


def adapt(
    checkpoint: str | Path,
    log: str | Path | Log,
    out: str | Path,
    frames: int = 10,
    epochs: int = 2,
    lr: float | None = None,
    progress: bool = True,
    reset_z: bool = True,
) -> TrainResult:
    """Few-shot adaptation (paper: 10 frames, 2 epochs): continue training a model on a
    few evenly spaced labelled frames of a new log, with a fresh optimiser.

    With ``reset_z`` (default) the traversability vector is re-initialised from the new
    log's first batch: with alpha 0.999, the handful of adaptation steps cannot move the
    old environment's z, while the decoder does move, and the scores drift (measured on
    forest-trail -> desert / grass-hills: AUROC 0.788 / 0.405 keeping z, see the closing
    note of issue 5). ``reset_z=False`` continues the checkpoint's EMA.
    """
    if isinstance(frames, bool) or not isinstance(frames, int) or frames <= 0:
        raise ConfigError(f"--frames must be a positive integer, got {frames!r}")
    config = load_run_config(checkpoint)
    config.optim.epochs = epochs
    if lr is not None:
        config.optim.lr = lr
    config.max_frames = frames
    # Refuse bad --epochs / --lr before the checkpoint's encoder is built; train() checks
    # again (a broken checkpoint is refused by load_model, divergence by the step loop).
    check_can_train(config)
    model = load_model(
        Path(checkpoint),
        encoder_weights=config.model.encoder_weights,
        expect_encoder=config.model.encoder,
    )
    if reset_z:
        model.z_initialised.fill_(False)
    else:
        # Continuing the checkpoint's EMA means its constant alpha: a warm-up would let the
        # first adaptation steps overwrite the z that was asked to be kept.
        config.ema_warmup_steps = 0
    return train(config, [log], out, model=model, resume=True, progress=progress)

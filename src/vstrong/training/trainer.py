"""The V-STRONG training loop: frozen encoder (cached features), trainable decoder, pixel
contrastive loss on trajectory and mask samples, EMA traversability vector.

One process or many (torchrun / gloo / NCCL) run the same code: labels and features are
computed sharded across ranks, each optimiser step sees ``batch_size`` frames in total,
split evenly over the ranks, and the EMA update uses the all-reduced positive features, so
N processes give the same weights as one process with the same global batch.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch.nn.parallel import DistributedDataParallel

from vstrong.logs import Log, open_cameras
from vstrong.losses import LossForm, combined_loss, pixel_contrastive_loss
from vstrong.models.calibration import LEGACY, Calibration, model_calibration
from vstrong.models.checkpoint import (
    check_model,
    load_model,
    load_tensors,
    read_checkpoint_files,
    save_model,
)
from vstrong.models.decoder import sample_points
from vstrong.models.errors import CheckpointError
from vstrong.models.model import TraversabilityModel
from vstrong.training.calibrate import CalibrationConfig, calibration_frames, fit_model_calibration
from vstrong.training.config import (
    TrainConfig,
    check_can_train,
    config_from_dict,
    without_unused_masks,
)
from vstrong.training.data import PreparedLog, Sample, prepare_log
from vstrong.training.distributed import DistContext, init_distributed
from vstrong.training.errors import (
    NoTrainingDataError,
    TrainingDivergedError,
    TrainingStateError,
)
from vstrong.training.features import FeatureEncoder, feature_key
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
from vstrong.training.uncertainty import fit_model_memory
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text
from vstrong.utils.errors import ConfigError
from vstrong.utils.progress import progress as progress_bar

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
    already_complete: bool = False
    """The run folder held a finished run: nothing was trained, ``final_loss`` is the
    finished run's."""


class StopTraining(Exception):  # noqa: N818 - control flow for tests of interruption
    """Raised by the :func:`stop_after` hook to simulate an interruption after a checkpoint."""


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
    dense: torch.Tensor,
    s: Sample,
    width: int,
    height: int,
    tau: float,
    mask_weight: float,
    form: LossForm = "infonce",
) -> FrameLoss:
    """Loss of one frame from its decoded (1, D, h, w) map (``form``: ``LossConfig.form``)."""
    parts = [s.traj_pos, s.traj_neg, s.mask_pos, s.mask_neg]
    uv = torch.cat(parts).to(dense.device)
    feats = sample_points(dense, uv[None], (width, height))[0]
    f_tp, f_tn, f_mp, f_mn = torch.split(feats, [p.shape[0] for p in parts])
    l_traj = pixel_contrastive_loss(f_tp, f_tn, tau, form)
    # A frame without an accepted mask proposal has no mask term; combined_loss keeps the
    # (1 - w) weight of the trajectory term, so w means the same on every frame.
    l_mask = pixel_contrastive_loss(f_mp, f_mn, tau, form) if s.has_mask else None
    total = combined_loss(l_traj, l_mask, mask_weight)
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
    form: LossForm = "infonce",
) -> tuple[torch.Tensor, list[FrameLoss]]:
    """One optimiser step of the decoder on a batch of encoder features.

    Args:
        features: one ``(B, C_i, h_i, w_i)`` tensor per encoder scale, B = ``len(batch)``.
        batch: the frames' label samples, in the order of the feature batch.
        form: the contrastive loss's form (``LossConfig.form``).

    Returns:
        The (detached) mean loss over the frames and each frame's :class:`FrameLoss`.
    """
    dense = decoder(features)
    losses = [
        frame_loss(dense[j : j + 1], s, width, height, tau, mask_weight, form)
        for j, s in enumerate(batch)
    ]
    loss = torch.stack([fl.total for fl in losses]).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach(), losses


_RNG_PREFIX = "rng."
"""Trainer-state tensors holding a random generator's state (not optimiser state)."""


def _state_bytes(
    optimizer: torch.optim.Optimizer,
    step: int,
    run_id: str = "",
    generators: dict[str, torch.Generator] | None = None,
) -> bytes:
    """The optimiser state (and the states of the step's random generators) as
    safetensors; the step and run id go in the metadata so a resume can check this file
    belongs with ``state/model.safetensors``."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {
        _RNG_PREFIX + name: g.get_state() for name, g in (generators or {}).items()
    }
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


def _load_state(
    path: Path,
    optimizer: torch.optim.Optimizer,
    generators: dict[str, torch.Generator] | None = None,
) -> int:
    """Load the optimiser (and generator) state written by :func:`_state_bytes`; returns
    its step.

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
        for name, g in (generators or {}).items():
            g.set_state(data.pop(_RNG_PREFIX + name))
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


@dataclass
class StepStats:
    """What one V-STRONG step sums over all ranks (one all-reduce for all of it)."""

    positive_sum: torch.Tensor
    """(D,) sum of the trajectory-positive unit features of the batch."""
    positive_count: torch.Tensor
    """() how many features that sum holds."""
    loss: torch.Tensor
    """() the (rank-local) mean loss."""
    loss_traj: torch.Tensor
    """() the (rank-local) mean trajectory term."""

    @classmethod
    def of(cls, loss: torch.Tensor, losses: Sequence[FrameLoss], dim: int) -> StepStats:
        pos_sum = torch.zeros(dim, device=loss.device)
        count = torch.zeros((), device=loss.device)
        for fl in losses:
            pos_sum += fl.traj_features.sum(0)
            count += fl.traj_features.shape[0]
        traj = torch.stack([fl.traj for fl in losses]).mean().detach()
        return cls(pos_sum, count, loss, traj)

    def all_reduced(self, ctx: DistContext) -> StepStats:
        """The sums over all ranks, in one collective (every field packed in one tensor)."""
        flat = torch.cat(
            [self.positive_sum, self.positive_count[None], torch.stack([self.loss, self.loss_traj])]
        )
        ctx.all_reduce_sum(flat)
        d = self.positive_sum.shape[0]
        return StepStats(flat[:d], flat[d], flat[d + 1], flat[d + 2])

    def positive_mean(self) -> torch.Tensor:
        """(D,) the EMA input: the mean trajectory-positive feature of the global batch."""
        return self.positive_sum / self.positive_count.clamp_min(1)

    def losses_finite(self) -> torch.Tensor:
        return torch.isfinite(torch.stack([self.loss, self.loss_traj])).all()

    def finite(self) -> torch.Tensor:
        return self.losses_finite() & torch.isfinite(self.positive_sum).all()


def _non_finite(stats: StepStats, model: TraversabilityModel) -> str | None:
    """What of a training step is NaN / infinite (the loss, a weight, z), or None.

    One device sync when everything is finite, which is every step of a sane run.
    """
    weights = list(model.decoder.parameters())
    finite = torch.stack(
        [stats.finite(), torch.isfinite(stats.positive_count), torch.isfinite(model.z).all()]
        + [torch.isfinite(p).all() for p in weights]
    )
    if bool(finite.all()):
        return None
    if not bool(stats.losses_finite()):
        return f"the loss is {float(stats.loss):g}"
    if not bool(finite[0] & finite[1]):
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


def _finished_loss(out: Path, metric_lines: Sequence[str], steps: int) -> tuple[float, bool]:
    """The final loss of a run already finished in ``out`` (a rerun trains no step, so
    it has no loss of its own) and whether its ``train_summary.json`` says so: that file's
    full-precision loss when it is of these ``steps``, else the last metrics line's."""
    try:
        doc = json.loads((out / "train_summary.json").read_text(encoding="utf-8"))
        loss = float(doc["final_loss"])
        if doc.get("steps") == steps and math.isfinite(loss):
            return loss, True
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for text in reversed(metric_lines):
        with contextlib.suppress(ValueError, KeyError, TypeError):
            return float(json.loads(text)["loss"]), False
    return float("nan"), False


def plan_steps(n: int, seed: int, epochs: int, batch_size: int, world_size: int) -> list[Step]:
    """Every step of a run, in order: ``(epoch, global batch of sample indices)``."""
    return [
        (epoch, b)
        for epoch in range(epochs)
        for b in batches(epoch_order(n, seed, epoch), batch_size, world_size)
    ]


Step = tuple[int, list[int]]
StepHook = Callable[["Trainer", int], None]


def stop_after(steps: int) -> StepHook:
    """A :attr:`Trainer.after_step` hook that interrupts a run after ``steps`` steps, right
    after a checkpoint (raising :class:`StopTraining`), as a kill there would; for tests
    of resuming."""

    def hook(trainer: Trainer, done: int) -> None:
        if done >= steps and done < trainer.total_steps:
            if done % trainer.checkpoint_every:
                trainer.checkpoint(done)
            raise StopTraining(f"stopped after step {done}")

    return hook


class Trainer:
    """One training run in its run folder, in phases: :meth:`check` (before any work),
    then with the run folder locked :meth:`setup` (model, data, optimiser, step plan),
    :meth:`resume` (from ``out/state``), the step loop (:meth:`step`, and
    :meth:`checkpoint` every ``checkpoint_every`` steps and at the end) and
    :meth:`summary` (model file, ``train_summary.json``).

    This class trains V-STRONG; a method with another model overrides :meth:`check`,
    :meth:`setup`, :meth:`step`, :meth:`save_model` and :meth:`finish` and reuses the rest
    (run folder, resume, checkpoints, metrics, summary), as the baselines do.

    Attributes:
        after_step: called as ``after_step(trainer, steps_done)`` after every step (and
            its checkpoint, if one was due); tests set it to :func:`stop_after`.
    """

    desc = "train"

    def __init__(
        self,
        config: TrainConfig,
        logs: Sequence[str | Path | Log],
        out: str | Path,
        model: TraversabilityModel | None = None,
        frames: dict[int, list[int]] | None = None,
        resume: bool = True,
        progress: bool = True,
        ctx: DistContext | None = None,
    ) -> None:
        self.config = config
        self.logs = list(logs)
        self.out = Path(out)
        self.model: torch.nn.Module | None = model
        self.frames = frames
        self.epochs = config.optim.epochs
        """Passes over the frames: ``optim.epochs``, raised to reach ``optim.min_steps``."""
        self.resume_wanted = resume
        self.progress = progress
        self.ctx = ctx
        self.after_step: StepHook | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.generators: dict[str, torch.Generator] = {}
        """Random generators the steps draw from; saved with the optimiser state."""
        self.plan: list[Step] = []
        self.prepared: list[PreparedLog] = []
        self.samples: list[Sample] = []
        self.data: list[dict[str, object]] = []
        """What the run trains on, as recorded in its state (``runfolder.training_data``)."""
        self._ctx = DistContext()
        self.skipped: dict[str, int] = {}
        self.frame_count = 0
        self.start_step = 0
        self.run_id = new_run_id()
        self.metric_lines: list[str] = []
        self.last_loss = float("nan")
        self._summary_kept = False
        """A rerun found the run finished and its train_summary.json sound (kept as is)."""
        self._t0 = time.perf_counter()

    # --- the method's parts (V-STRONG here) ------------------------------------------

    @property
    def checkpoint_every(self) -> int:
        return self.config.checkpoint_every

    @property
    def calibration_config(self) -> CalibrationConfig:
        """How this run fits its score -> cost calibration."""
        return self.config.calibration

    @property
    def holdout_every(self) -> int:
        """Labelled frames held back from training for the calibration fit."""
        cal = self.calibration_config
        return cal.holdout_every if cal.enabled else 0

    @property
    def total_steps(self) -> int:
        return len(self.plan)

    def config_text(self) -> str:
        """The run's config as written to ``config.yaml`` (and compared on resume)."""
        return self.config.to_yaml()

    def check(self) -> DistContext:
        """Refuse bad settings before any work and before the run folder is claimed: a bad
        flag must cost neither a label / feature pass nor leave a run folder behind."""
        config = self.config
        check_can_train(config)
        self.config = config = without_unused_masks(config)
        if not self.logs:
            raise NoTrainingDataError("train needs at least one log (--log LOG [LOG ...])")
        ctx = self.ctx or init_distributed(config.device)
        if config.optim.batch_size % ctx.world_size:
            raise ConfigError(
                f"--batch-size {config.optim.batch_size} cannot be split evenly over "
                f"{ctx.world_size} processes; use a multiple of {ctx.world_size}"
            )
        return ctx

    def setup(self) -> None:
        """Model, labelled samples (labels and features cached), optimiser, step plan."""
        config, ctx, mc = self.config, self._ctx, self.config.model
        opened = open_cameras(self.logs)  # a rig trains on every camera
        torch.manual_seed(config.seed)
        model = self.model if self.model is not None else TraversabilityModel(mc)
        self.model = model = model.to(config.device)
        key = feature_key(mc.encoder, mc.encoder_weights, mc.input_width, mc.input_height)
        # One for every log (and the calibration's held-out frames): an OpenVINO graph is
        # compiled once, on the first missing frame, with every level the cache stores.
        encoder = FeatureEncoder(
            model.encoder, (mc.input_width, mc.input_height), config.backend, config.device
        )
        self.prepared = [
            prepare_log(
                log,
                config.labels,
                key,
                mc.input_width,
                mc.input_height,
                encoder,
                config.device,
                config.cache_dir,
                ctx,
                max_frames=config.max_frames,
                frames=None if self.frames is None else self.frames.get(li),
                progress=self.progress,
                holdout_every=self.holdout_every,
                holdout_block=self.calibration_config.holdout_block,
            )
            for li, log in enumerate(opened)
        ]
        self.samples = self._samples()
        params = [p for p in model.decoder.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(
            params, lr=config.optim.lr, weight_decay=config.optim.weight_decay
        )
        self.decoder: torch.nn.Module = model.decoder
        if ctx.enabled:
            self.decoder = DistributedDataParallel(model.decoder)
        o = config.optim
        n = len(self.samples)
        per_epoch = len(batches(list(range(n)), o.batch_size, ctx.world_size))
        self.epochs = o.epochs_for(per_epoch)
        self.plan = plan_steps(n, config.seed, self.epochs, o.batch_size, ctx.world_size)

    def _samples(self) -> list[Sample]:
        """All prepared samples in one list (skipped frames counted); refuses none."""
        samples = [s for p in self.prepared for s in p.samples]
        for p in self.prepared:
            for k, v in p.skipped.items():
                self.skipped[k] = self.skipped.get(k, 0) + v
        if not samples:
            raise NoTrainingDataError(
                f"no labelled frames to train on (skipped: {self.skipped or 'none'}); check "
                "the logs' poses and depth with `vstrong labels`"
            )
        self.frame_count = len(samples)
        return samples

    def step(self, step: int) -> dict[str, object]:
        """One optimiser step and EMA update of z; returns its ``metrics.jsonl`` record.

        Raises:
            TrainingDivergedError: the loss, a decoder weight or z is NaN / infinite.
        """
        config, ctx, model = self.config, self._ctx, self.model
        assert isinstance(model, TraversabilityModel) and self.optimizer is not None
        mc = config.model
        epoch, batch = self.plan[step]
        local = [self.samples[i] for i in batch[ctx.rank :: ctx.world_size]]
        feats = [
            torch.stack(level).to(config.device)
            for level in zip(*(s.cache.load(s.position) for s in local), strict=True)
        ]
        loss, losses = decoder_step(
            self.decoder,
            self.optimizer,
            feats,
            local,
            mc.input_width,
            mc.input_height,
            config.loss.tau,
            config.loss.mask_weight,
            config.loss.form,
        )
        with torch.no_grad():
            # EMA input: the trajectory positives of the whole global batch, from the
            # decoder as it was for this step's loss.
            stats = StepStats.of(loss, losses, model.z.shape[0]).all_reduced(ctx)
            z_before = model.z.clone()
            alpha = mc.ema_alpha
            if config.ema_warmup_steps > 0:
                alpha = min(alpha, (1 + step) / (config.ema_warmup_steps + step))
            model.update_z(stats.positive_mean()[None], alpha=alpha)
            self.last_loss = float(stats.loss / ctx.world_size)
            # Checked on the all-reduced stats and the (replicated) weights, so every rank
            # stops at the same step instead of one waiting for the others in a barrier.
            problem = _non_finite(stats, model)
        if problem is not None:
            raise _diverged(problem, step + 1, self.total_steps, config)
        masks = [fl.mask for fl in losses if fl.mask is not None]
        return {
            "step": step + 1,
            "epoch": epoch,
            "loss": round(self.last_loss, 6),
            "loss_traj": round(float(stats.loss_traj / ctx.world_size), 6),
            "loss_mask": round(float(torch.stack(masks).detach().mean()), 6) if masks else None,
            "frames": len(batch),
            "z_change": round(float((model.z - z_before).norm()), 8),
        }

    def train_mode(self, on: bool) -> None:
        """Put the trained parts in train (or eval) mode."""
        assert isinstance(self.model, TraversabilityModel)
        self.model.decoder.train(on)

    def save_model(self, folder: Path) -> None:
        """Write the model's checkpoint files into ``folder``."""
        assert isinstance(self.model, TraversabilityModel)
        save_model(self.model, folder, self.config.to_dict())

    def calibrate(self) -> dict[str, object]:
        """Fit the trained model's score -> cost calibration on the held-back frames
        (:mod:`vstrong.training.calibrate`), store it on the model (the checkpoint writes
        it) and return the ``calibration`` summary entry."""
        cfg, model = self.calibration_config, self.model
        assert model is not None
        if not cfg.enabled:
            model.calibration = Calibration(  # type: ignore[assignment]
                LEGACY.scores, LEGACY.costs, 0.0, "legacy", {"reason": "calibration disabled"}
            )
        else:
            sources = [calibration_frames(p, cfg.max_frames) for p in self.prepared]
            cal = fit_model_calibration(
                model,
                sources,
                cfg,
                progress=self.progress and self._ctx.is_main,
                seed=0,
                ctx=self._ctx,
            )
            model.calibration = cal  # type: ignore[assignment]
            if cal.is_legacy and self._ctx.is_main:
                print(f"warning: costs left uncalibrated: {cal.info['reason']}", file=sys.stderr)
        cal = model_calibration(model)
        return {"calibration": {"source": cal.source, **dict(cal.info)}}

    def fit_uncertainty(self) -> dict[str, object]:
        """Fit the trained model's feature memory (:mod:`vstrong.training.uncertainty`),
        store it on the model (the checkpoint writes it) and return the ``uncertainty``
        summary entry; a model that is not V-STRONG's, or ``uncertainty.enabled`` off,
        gets none."""
        model = self.model
        cfg = getattr(self.config, "uncertainty", None)
        if not isinstance(model, TraversabilityModel) or cfg is None:
            return {}
        if not cfg.enabled:
            model.memory = None
            return {"uncertainty": {"enabled": False}}
        memory = fit_model_memory(
            model, self.prepared, cfg, progress=self.progress and self._ctx.is_main
        )
        model.memory = memory
        return {"uncertainty": memory.to_dict() | {"info": dict(memory.info)}}

    def finish(self) -> dict[str, object]:
        """Check the trained model before it is saved; returns extra summary entries.

        A broken model never reaches ``model.safetensors``: the step loop stops on the
        first non-finite value, and this guards the resumed and adapted paths too.
        """
        model = self.model
        assert isinstance(model, TraversabilityModel)
        if not bool(model.z_initialised):
            raise NoTrainingDataError(
                "no batch had a trajectory-positive pixel, so the traversability vector z was "
                f"never set and nothing was saved to {self.out}; check the logs with "
                "`vstrong labels`"
            )
        check_model(model, str(self.out))
        return {}

    def summary_head(self) -> dict[str, object]:
        """Entries that open ``train_summary.json`` (a baseline names its method)."""
        return {}

    # --- the shared phases -------------------------------------------------------------

    def run(self) -> TrainResult:
        """Check, claim the run folder, set up, resume, train, save; see the class."""
        self._ctx = ctx = self.check()
        self._t0 = time.perf_counter()
        with claim_run_folder(self.out, main=ctx.is_main):
            # What can be checked of state/ without the data, before the label / feature
            # pass.
            precheck_state(self.out / STATE_DIR, self.resume_wanted, self._config_plain())
            self.setup()
            self.resume()
            self.loop()
            return self.summary()

    def _config_plain(self) -> dict[str, object]:
        return yaml.safe_load(self.config_text())

    def resume(self) -> None:
        """Tidy ``out/state`` and continue from it when asked to and when it is there
        (refused unless made with the same config and data: ``check_resumable``)."""
        ctx, state_dir = self._ctx, self.out / STATE_DIR
        # What this run trains on, recorded in the state: resuming on other data would give
        # a model of two data sets that its summary calls one.
        self.data = training_data(self.prepared)
        if ctx.is_main:
            prepare_state(self.out, self.resume_wanted)
        ctx.barrier()
        if self.resume_wanted and (state_dir.exists() or state_dir.is_symlink()):
            manifest = check_resumable(state_dir, self._config_plain(), self.data)
            try:
                files = read_checkpoint_files(state_dir)
                assert self.model is not None
                load_tensors(self.model, files)
            except CheckpointError as e:
                raise TrainingStateError(
                    f"{e}; rerun with --no-resume to start over, or use another --out"
                ) from None
            assert self.optimizer is not None
            self.start_step = _load_state(
                state_dir / "trainer.safetensors", self.optimizer, self.generators
            )
            self.run_id = str(manifest["run_id"])
        if self.start_step:
            self.metric_lines = _read_metrics(self.out / "metrics.jsonl", self.start_step)
        if self.start_step and self.start_step >= self.total_steps:
            self.last_loss, self._summary_kept = _finished_loss(
                self.out, self.metric_lines, self.total_steps
            )

    def _fill_state(self, folder: Path, step: int) -> None:
        assert self.optimizer is not None
        self.save_model(folder)
        stamp_safetensors(folder / "model.safetensors", self.run_id, step)
        state = _state_bytes(self.optimizer, step, self.run_id, self.generators)
        atomic_write_bytes(folder / "trainer.safetensors", state)
        atomic_write_text(folder / "config.yaml", self.config_text())
        write_manifest(folder, self.run_id, step, self.data)  # last: it marks the folder complete

    def _write_metrics(self) -> None:
        text = "".join(line + "\n" for line in self.metric_lines)
        atomic_write_text(self.out / "metrics.jsonl", text)

    def checkpoint(self, step: int) -> None:
        """Write ``metrics.jsonl`` and ``state/`` for ``step`` (rank 0; all ranks wait)."""
        if self._ctx.is_main:
            # Metrics first: lines past the state's step are dropped on resume, while lines
            # missing up to it would be lost.
            self._write_metrics()
            # The whole state as one unit, so its files always belong to one step.
            write_state(self.out, lambda folder: self._fill_state(folder, step))
        self._ctx.barrier()

    def loop(self) -> None:
        """Every step from ``start_step`` on, with its checkpoints and the hook."""
        ctx = self._ctx
        if ctx.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out / "config.yaml", self.config_text())
        total = self.total_steps
        bar = progress_bar(
            total=total,
            initial=self.start_step,
            desc=self.desc,
            unit="step",
            enabled=self.progress and ctx.is_main,
        )
        self.train_mode(True)
        try:
            for step in range(self.start_step, total):
                self.metric_lines.append(json.dumps(self.step(step)))
                bar.update(1)
                bar.set_postfix(loss=f"{self.last_loss:.4f}")
                done = step + 1
                if done % self.checkpoint_every == 0 or done == total:
                    self.checkpoint(done)
                if self.after_step is not None:
                    self.after_step(self, done)
        finally:
            bar.close()
        if self.start_step >= total and ctx.is_main:
            self._write_metrics()

    def _camera_frames(self) -> dict[str, object]:
        """Training frames per rig camera (``cameras``), for runs on rig logs only."""
        if not any(p.log.meta.is_rig for p in self.prepared):
            return {}
        counts: dict[str, int] = {}
        for p in self.prepared:
            counts[p.log.camera_name] = counts.get(p.log.camera_name, 0) + len(p.samples)
        return {"cameras": counts}

    def summary(self) -> TrainResult:
        """Check and save the model, write ``train_summary.json``."""
        ctx = self._ctx
        self.train_mode(False)
        extra = self.finish()
        extra.update(self.calibrate())
        extra.update(self.fit_uncertainty())
        result = TrainResult(
            self.out,
            self.total_steps,
            self.frame_count,
            self.skipped,
            self.last_loss,
            self.start_step,
            time.perf_counter() - self._t0,
            already_complete=bool(self.start_step) and self.start_step >= self.total_steps,
        )
        # A rerun of a finished run keeps the summary of the run that trained.
        keep_summary = result.already_complete and self._summary_kept
        if ctx.is_main:
            self.save_model(self.out)
        if ctx.is_main and not keep_summary:
            summary = {
                **self.summary_head(),
                "steps": result.steps,
                "epochs": self.epochs,
                "frames": result.frames,
                "skipped": result.skipped,
                "final_loss": result.final_loss,
                "resumed_from": result.resumed_from,
                "seconds": round(result.seconds, 2),
                "logs": [str(p.log.root) for p in self.prepared],
                **self._camera_frames(),
                "world_size": ctx.world_size,
                **extra,
            }
            atomic_write_text(self.out / "train_summary.json", json.dumps(summary, indent=2))
        ctx.barrier()
        return result


def train(
    config: TrainConfig,
    logs: Sequence[str | Path | Log],
    out: str | Path,
    model: TraversabilityModel | None = None,
    frames: dict[int, list[int]] | None = None,
    resume: bool = True,
    progress: bool = True,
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
        frames: per log (by position in ``logs``, a rig counting one position per camera,
            in order), the frame positions to use.
        resume: continue from ``out/state`` when present (refused unless it was made
            with the same config and data, see :func:`runfolder.check_resumable`);
            False starts over, deleting ``out/state`` only if vstrong wrote it.
        progress: show progress bars.
        ctx: distributed context (default: from the environment, torchrun style).

    Returns:
        A :class:`TrainResult`.

    Raises:
        ConfigError: a value that makes no sense (``check_can_train``), before any work.
        NoTrainingDataError: no logs, or no labelled frame in them.
        TrainingDivergedError: the loss, a decoder weight or z became NaN / infinite; the
            run stops at that step and saves nothing of it (no model, no checkpoint).
    """
    return Trainer(config, logs, out, model, frames, resume, progress, ctx).run()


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
    note in ``docs/training.md``). ``reset_z=False`` continues the checkpoint's EMA.
    """
    if isinstance(frames, bool) or not isinstance(frames, int) or frames <= 0:
        raise ConfigError(f"--frames must be a positive integer, got {frames!r}")
    config = load_run_config(checkpoint)
    config.optim.epochs = epochs
    # The few-shot protocol is a number of passes over a few frames, not a step budget.
    config.optim.min_steps = 0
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

"""Training of the baselines on the V-STRONG :class:`~vstrong.training.trainer.Trainer`.

A baseline run reads the same label cache and feature cache as V-STRONG (via
``vstrong.training.data.prepare_log``) and gets the Trainer's run folder: the lock,
``model.safetensors`` + ``model.yaml`` (with ``method``), ``config.yaml`` (the
BaselineConfig), ``metrics.jsonl`` (one line per step), ``train_summary.json`` and a
resumable ``state/`` (optimiser and the steps' random generators included, so a resumed
run equals an uninterrupted one). Single process.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom

from vstrong.baselines.augment import augment_view
from vstrong.baselines.config import BaselineConfig
from vstrong.baselines.data import BaselineData, load_baseline_data, stack_features
from vstrong.baselines.losses import nnpu_risk, nt_xent
from vstrong.baselines.schmid import SchmidModel, fuse_scales
from vstrong.baselines.seo import SeoModel, sample_raw
from vstrong.logs import Log
from vstrong.models.checkpoint import write_checkpoint
from vstrong.models.encoders import normalise_images
from vstrong.training.config import check_can_train
from vstrong.training.distributed import DistContext
from vstrong.training.errors import NoTrainingDataError
from vstrong.training.trainer import Trainer, TrainResult, plan_steps
from vstrong.utils.plain import to_plain

BaselineModel = SchmidModel | SeoModel


def save_baseline(
    model: BaselineModel, folder: Path, config: dict[str, object] | None = None
) -> None:
    """Write a baseline model's checkpoint (the one format of every method:
    :func:`vstrong.models.checkpoint.write_checkpoint`).

    Args:
        model: a :class:`SchmidModel` or :class:`SeoModel`.
        folder: created if missing; other files are left alone.
        config: optional plain-data run config stored under ``config:``.
    """
    write_checkpoint(
        Path(folder),
        model.method,
        model.model_config,
        model.trainable_state_dict(),
        settings=to_plain(dataclasses.asdict(model.config)),
        config=config,
    )


def train_baseline(
    method: str,
    config: BaselineConfig,
    logs: Sequence[str | Path | Log],
    out: Path,
    progress: bool = True,
    resume: bool = True,
) -> TrainResult:
    """Train the baseline ``"schmid"`` or ``"seo"`` from a :class:`BaselineConfig`.

    As for V-STRONG, the run folder is locked for the whole run, refused if it holds
    files a run does not write (:mod:`vstrong.training.runfolder`), and an interrupted
    run continues from ``out/state`` (``resume=False`` starts over).
    """
    return BaselineTrainer(method, config, logs, out, resume=resume, progress=progress).run()


StepFn = Callable[[int, list[int]], dict[str, float]]


@dataclass
class Recipe:
    """How a baseline takes one step: its optimiser, the step, the random generators the
    step draws from (saved in the resumable state), and what runs on the trained model
    before it is saved (returning extra ``train_summary.json`` entries)."""

    optimizer: torch.optim.Optimizer
    step: StepFn
    generators: dict[str, torch.Generator] = field(default_factory=dict)
    finish: Callable[[], dict[str, float]] = dict


class BaselineTrainer(Trainer):
    """The Trainer with a baseline's model, data and step (see :class:`Trainer`)."""

    def __init__(
        self,
        method: str,
        config: BaselineConfig,
        logs: Sequence[str | Path | Log],
        out: str | Path,
        resume: bool = True,
        progress: bool = True,
    ) -> None:
        if method not in _BASELINES:
            raise ValueError(f"{method!r} is not a baseline (one of {', '.join(_BASELINES)})")
        super().__init__(config, logs, out, resume=resume, progress=progress)  # type: ignore[arg-type]
        self.bconfig = config
        self.method = method
        self.desc = f"train {method}"

    @property
    def checkpoint_every(self) -> int:
        return self.bconfig.checkpoint_every

    def config_text(self) -> str:
        return self.bconfig.to_yaml()

    def check(self) -> DistContext:
        check_can_train(self.bconfig.shared_train_config())
        if not self.logs:
            raise NoTrainingDataError("training needs at least one log (--log LOG [LOG ...])")
        return DistContext()

    def setup(self) -> None:
        config = self.bconfig
        torch.manual_seed(config.seed)
        model, data, recipe, epochs = _BASELINES[self.method](config, self.logs, self.progress)
        self.model = model.to(config.device)
        self.recipe = recipe
        self.optimizer, self.generators = recipe.optimizer, recipe.generators
        self.prepared, self.skipped = data.prepared, dict(data.skipped)
        self.frame_count = len(data.samples)
        bs = config.optim.batch_size
        self.plan = plan_steps(len(data.samples), config.seed, epochs, bs, 1)

    def step(self, step: int) -> dict[str, object]:
        _, batch = self.plan[step]
        record = self.recipe.step(step, batch)
        self.last_loss = record["loss"]
        return {
            "step": step + 1,
            **{k: round(v, 6) for k, v in record.items()},
            "frames": len(batch),
        }

    def train_mode(self, on: bool) -> None:
        assert self.model is not None
        self.model.train(on)

    def save_model(self, folder: Path) -> None:
        assert isinstance(self.model, SchmidModel | SeoModel)
        save_baseline(self.model, folder, self.bconfig.to_dict())

    def finish(self) -> dict[str, object]:
        return dict(self.recipe.finish())

    def summary_head(self) -> dict[str, object]:
        return {"method": self.method}


Built = tuple[BaselineModel, BaselineData, Recipe, int]
"""A baseline's model, training data, step recipe and number of epochs."""


Logs = Sequence[str | Path | Log]


def _build_schmid(config: BaselineConfig, logs: Logs, progress: bool) -> Built:
    model = SchmidModel(config.model, config.schmid)
    pixels = config.schmid.input == "pixels"
    data = load_baseline_data(
        logs, config, model.encoder, with_images=pixels, with_masks=True, progress=progress
    )
    recipe = _schmid_steps(model, data, config)
    # the error scale is calibrated on the trained model (eval mode), before it is saved
    recipe.finish = lambda: calibrate_schmid(model, data, config)
    return model, data, recipe, config.schmid.epochs


def _build_seo(config: BaselineConfig, logs: Logs, progress: bool) -> Built:
    model = SeoModel(config.model, config.seo)
    # images only feed the contrastive term's augmented views
    with_images = config.seo.contrastive_weight > 0
    data = load_baseline_data(
        logs, config, model.encoder, with_images=with_images, with_masks=False, progress=progress
    )
    return model, data, _seo_steps(model, data, config), config.seo.epochs


def _schmid_steps(model: SchmidModel, data: BaselineData, config: BaselineConfig) -> Recipe:
    """The Schmid step: masked mean squared reconstruction error over trajectory pixels."""
    sc, dev = config.schmid, config.device
    meta = model.encoder.meta
    if sc.input == "features":
        _set_feature_stats(model, data, dev)
    params = [p for n, p in model.named_parameters() if not n.startswith("encoder.")]
    opt = torch.optim.Adam(params, lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    g = torch.Generator().manual_seed(config.seed)

    def step(_: int, batch: list[int]) -> dict[str, float]:
        masks = torch.stack([data.masks[i] for i in batch]).float().to(dev)[:, None]
        if sc.input == "pixels":
            target = normalise_images(
                torch.stack([data.images[i] for i in batch]).to(dev), meta.mean, meta.std
            )
        else:
            target = model.target(features=stack_features([data.samples[i] for i in batch], dev))
            # the mask's coverage of each feature cell weighs that cell's error
            masks = F.interpolate(masks, size=target.shape[-2:], mode="area")
        if sc.flip:
            flip = torch.rand(len(batch), generator=g) < 0.5
            target = torch.where(flip.view(-1, 1, 1, 1).to(dev), target.flip(-1), target)
            masks = torch.where(flip.view(-1, 1, 1, 1).to(dev), masks.flip(-1), masks)
        err = model.raw_error(target)
        w = masks[:, 0]
        # only the traversed pixels are reconstruction targets (the method's core idea)
        loss = (err * w).sum() / w.sum().clamp_min(1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return {"loss": float(loss.detach())}

    return Recipe(opt, step, {"flip": g})


@torch.no_grad()
def _set_feature_stats(model: SchmidModel, data: BaselineData, dev: str) -> None:
    """Per-channel mean / std of the fused features over all training cells (so every
    channel counts comparably in the squared error)."""
    s1 = s2 = None
    n = 0
    for s in data.samples:
        f = fuse_scales([t[None].to(dev) for t in s.cache.load(s.position)])[0].flatten(1)
        s1 = f.sum(1) if s1 is None else s1 + f.sum(1)
        s2 = (f * f).sum(1) if s2 is None else s2 + (f * f).sum(1)
        n += f.shape[1]
    assert s1 is not None and s2 is not None
    mean = s1 / n
    model.feat_mean.copy_(mean)
    model.feat_std.copy_((s2 / n - mean * mean).clamp_min(1e-8).sqrt())


@torch.no_grad()
def calibrate_schmid(
    model: SchmidModel, data: BaselineData, config: BaselineConfig
) -> dict[str, float]:
    """Set ``error_scale`` to the configured quantile of the test-time error over the
    training trajectory pixels (pixels subsampled to bound memory)."""
    dev, sc, meta = config.device, config.schmid, model.encoder.meta
    g = np.random.default_rng(config.seed)
    errs: list[np.ndarray] = []
    for i, s in enumerate(data.samples):
        if sc.input == "pixels":
            target = normalise_images(data.images[i][None].to(dev), meta.mean, meta.std)
        else:
            target = model.target(features=stack_features([s], dev))
        e = model.error_map(target, model.input_size)[0].cpu().numpy()[data.masks[i].numpy()]
        if e.size > 4096:
            e = g.choice(e, 4096, replace=False)
        errs.append(e)
    allerr = np.concatenate(errs) if errs else np.ones(1)
    q = float(np.quantile(allerr, sc.calibration_quantile)) if allerr.size else 1.0
    model.error_scale.fill_(max(q, 1e-8))
    return {"error_scale": q, "error_median": float(np.median(allerr))}


def _seo_steps(model: SeoModel, data: BaselineData, config: BaselineConfig) -> Recipe:
    """The Seo step: flow NLL of positives (features detached) + nnPU risk on the PU
    classifier of the flow's log-likelihood + SimCLR NT-Xent on augmented images."""
    sc, dev = config.seo, config.device
    meta = model.encoder.meta
    params = [p for n, p in model.named_parameters() if not n.startswith("encoder.")]
    opt = torch.optim.Adam(params, lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    g = torch.Generator().manual_seed(config.seed + 1)
    w, h = model.input_size
    mult = meta.input_multiple
    crop = (
        max(mult, round(sc.crop_size[0] / mult) * mult),
        max(mult, round(sc.crop_size[1] / mult) * mult),
    )
    n_all = len(data.samples)

    def step(_: int, batch: list[int]) -> dict[str, float]:
        local = [data.samples[i] for i in batch]
        dense = model.project(stack_features(local, dev))
        pos = torch.cat(
            [
                sample_raw(dense[j : j + 1], s.traj_pos[None].to(dev), (w, h))[0]
                for j, s in enumerate(local)
            ]
        )
        unl = torch.cat(
            [
                sample_raw(dense[j : j + 1], s.traj_neg[None].to(dev), (w, h))[0]
                for j, s in enumerate(local)
            ]
        )
        nll = -model.log_likelihood(pos.detach()).mean()
        ll_pos, ll_unl = model.log_likelihood(pos), model.log_likelihood(unl)
        pu_loss, risk = nnpu_risk(
            model.logit(ll_pos), model.logit(ll_unl), sc.class_prior, sc.nnpu_beta, sc.nnpu_gamma
        )
        loss = sc.nll_weight * nll + sc.pu_weight * pu_loss
        con = torch.zeros(())
        if sc.contrastive_weight > 0 and sc.contrastive_images >= 2:
            ids = list(batch)
            while len(ids) < min(sc.contrastive_images, n_all):
                k = int(torch.randint(0, n_all, (1,), generator=g))
                if k not in ids:
                    ids.append(k)
            imgs = [data.images[i].float() / 255.0 for i in ids]
            views = [augment_view(im, crop, sc.crop_scale, sc.jitter, g) for im in imgs]
            views += [augment_view(im, crop, sc.crop_scale, sc.jitter, g) for im in imgs]
            x = normalise_images(torch.stack(views).to(dev), meta.mean, meta.std)
            with torch.no_grad():
                feats = model.encoder(x)
            con = nt_xent(model.embed(feats), sc.contrastive_tau)
            loss = loss + sc.contrastive_weight * con
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return {
            "loss": float(loss.detach()),
            "nll": float(nll.detach()),
            "pu_risk": float(risk),
            "contrastive": float(con.detach()),
            "ll_pos": float(ll_pos.detach().mean()),
            "ll_unl": float(ll_unl.detach().mean()),
        }

    return Recipe(opt, step, {"augment": g})


_BASELINES: dict[str, Callable[[BaselineConfig, Logs, bool], Built]] = {
    "schmid": _build_schmid,
    "seo": _build_seo,
}
"""Model, data and step of each baseline."""

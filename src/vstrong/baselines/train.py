"""Training loops of the baselines and :func:`train_method`, which trains any method.

Both loops read the same label cache and feature cache as V-STRONG (via
``vstrong.training.data.prepare_log``) and write the same run-folder layout:
``model.safetensors`` + ``model.yaml`` (with ``method``), ``config.yaml`` (the
BaselineConfig), ``metrics.jsonl`` (one line per step) and ``train_summary.json``.
Single process; no resumable state (a baseline run takes minutes: rerun it).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from tqdm import tqdm

from vstrong.baselines.augment import augment_view
from vstrong.baselines.checkpoint import check_method, save_baseline
from vstrong.baselines.config import BaselineConfig, SchmidConfig, SeoConfig
from vstrong.baselines.data import (
    BaselineData,
    load_baseline_data,
    normalise_uint8,
    stack_features,
)
from vstrong.baselines.losses import nnpu_risk, nt_xent
from vstrong.baselines.schmid import SchmidModel, fuse_scales
from vstrong.baselines.seo import SeoModel, sample_raw
from vstrong.logs import Log
from vstrong.training.config import TrainConfig, check_can_train
from vstrong.training.runfolder import claim_run_folder
from vstrong.training.trainer import TrainResult, batches, epoch_order
from vstrong.training.trainer import train as train_vstrong
from vstrong.utils.atomic import atomic_write_text


def train_method(
    method: str,
    config: TrainConfig,
    logs: Sequence[str | Path | Log],
    out: Path,
    progress: bool = True,
    schmid: SchmidConfig | None = None,
    seo: SeoConfig | None = None,
) -> TrainResult:
    """Train ``method`` (one of ``METHODS``) on ``logs`` into the run folder ``out``.

    ``"vstrong"`` is :func:`vstrong.training.train` with ``config``; the baselines take
    ``config``'s model input, labels, optimiser (lr, weight decay, batch size), seed,
    device, caches and max_frames, plus their own settings (defaults when None).
    """
    check_method(method)
    if method == "vstrong":
        return train_vstrong(config, logs, out, progress=progress)
    check_can_train(config)
    bc = BaselineConfig.from_train_config(config, schmid=schmid, seo=seo)
    return train_baseline(method, bc, logs, out, progress=progress)


def train_baseline(
    method: str,
    config: BaselineConfig,
    logs: Sequence[str | Path | Log],
    out: Path,
    progress: bool = True,
) -> TrainResult:
    """Train the baseline ``"schmid"`` or ``"seo"`` from a :class:`BaselineConfig`.

    As for V-STRONG, the run folder is locked for the whole run and refused if it holds
    files a run does not write (:mod:`vstrong.training.runfolder`).
    """
    with claim_run_folder(Path(out)):
        return _train_baseline(method, config, logs, out, progress)


def _train_baseline(
    method: str,
    config: BaselineConfig,
    logs: Sequence[str | Path | Log],
    out: Path,
    progress: bool = True,
) -> TrainResult:
    if method not in ("schmid", "seo"):
        check_method(method)
        raise ValueError(f"{method!r} is not a baseline; use train_method")
    t0 = time.perf_counter()
    out = Path(out)
    torch.manual_seed(config.seed)
    model: SchmidModel | SeoModel
    if method == "schmid":
        model = SchmidModel(config.model, config.schmid)
        pixels = config.schmid.input == "pixels"
        data = load_baseline_data(
            logs, config, model.encoder, with_images=pixels, with_masks=True, progress=progress
        )
        step_fn, epochs = _schmid_steps(model, data, config), config.schmid.epochs
    else:
        model = SeoModel(config.model, config.seo)
        # images only feed the contrastive term's augmented views
        data = load_baseline_data(
            logs,
            config,
            model.encoder,
            with_images=config.seo.contrastive_weight > 0,
            with_masks=False,
            progress=progress,
        )
        step_fn, epochs = _seo_steps(model, data, config), config.seo.epochs
    model = model.to(config.device)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", config.to_yaml())

    plan = [
        b
        for e in range(epochs)
        for b in batches(epoch_order(len(data.samples), config.seed, e), config.optim.batch_size, 1)
    ]
    lines: list[str] = []
    last = float("nan")
    model.train()
    for step, batch in enumerate(
        tqdm(plan, desc=f"train {method}", unit="step", disable=not progress)
    ):
        record = step_fn(step, batch)
        last = record["loss"]
        lines.append(
            json.dumps(
                {
                    "step": step + 1,
                    **{k: round(v, 6) for k, v in record.items()},
                    "frames": len(batch),
                }
            )
        )
    model.eval()
    calib: dict[str, float] = {}
    if isinstance(model, SchmidModel):
        calib = calibrate_schmid(model, data, config)
    atomic_write_text(out / "metrics.jsonl", "".join(line + "\n" for line in lines))
    save_baseline(model, out, config.to_dict())
    result = TrainResult(
        out, len(plan), len(data.samples), data.skipped, last, 0, time.perf_counter() - t0
    )
    summary = {
        "method": method,
        "steps": len(plan),
        "frames": len(data.samples),
        "skipped": data.skipped,
        "final_loss": last,
        "resumed_from": 0,
        "seconds": round(result.seconds, 2),
        "logs": [str(lg.root) for lg in data.logs],
        "world_size": 1,
        **calib,
    }
    atomic_write_text(out / "train_summary.json", json.dumps(summary, indent=2))
    return result


StepFn = Callable[[int, list[int]], dict[str, float]]


def _schmid_steps(model: SchmidModel, data: BaselineData, config: BaselineConfig) -> StepFn:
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
            target = normalise_uint8(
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

    return step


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
    w, h = model.input_size
    for i, s in enumerate(data.samples):
        if sc.input == "pixels":
            target = normalise_uint8(data.images[i][None].to(dev), meta.mean, meta.std)
        else:
            target = model.target(features=stack_features([s], dev))
        e = model.error_map(target, (h, w))[0].cpu().numpy()[data.masks[i].numpy()]
        if e.size > 4096:
            e = g.choice(e, 4096, replace=False)
        errs.append(e)
    allerr = np.concatenate(errs) if errs else np.ones(1)
    q = float(np.quantile(allerr, sc.calibration_quantile)) if allerr.size else 1.0
    model.error_scale.fill_(max(q, 1e-8))
    return {"error_scale": q, "error_median": float(np.median(allerr))}


def _seo_steps(model: SeoModel, data: BaselineData, config: BaselineConfig) -> StepFn:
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
            x = normalise_uint8(torch.stack(views).to(dev), meta.mean, meta.std)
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

    return step

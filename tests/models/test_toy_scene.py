"""Known-answer end to end: a few decoder steps on one toy frame separate a road from
the grass around it (encoder frozen and real, features encoded once)."""

from __future__ import annotations

import numpy as np
import torch
from skimage import data

from vstrong.losses import combined_loss, pixel_contrastive_loss
from vstrong.models import ModelConfig, TraversabilityModel


def toy_scene(h: int = 64, w: int = 96) -> tuple[np.ndarray, np.ndarray]:
    grass = data.grass()[:h, :w].astype(np.float32) / 255
    gravel = data.gravel()[:h, :w].astype(np.float32) / 255
    road = np.zeros((h, w), bool)
    for v in range(h // 3, h):  # a trapezoid widening towards the bottom, like a trail
        half = 6 + (v - h // 3) * 0.5
        road[v, int(w / 2 - half) : int(w / 2 + half)] = True
    grey = np.where(road, 0.6 + 0.3 * gravel, 0.5 * grass)
    tint = np.where(road[..., None], [1.0, 0.9, 0.8], [0.4, 1.0, 0.3])
    rgb = np.clip(grey[..., None] * tint, 0, 1)
    return (rgb * 255).astype(np.uint8), road


def test_a_few_steps_separate_road_from_grass(effnet):
    torch.manual_seed(0)
    rgb, road = toy_scene()
    model = TraversabilityModel(ModelConfig(input_width=96, input_height=64), encoder=effnet)
    feats = model.encode(model.encoder.normalise(rgb))
    g = np.random.default_rng(0)
    vs, us = np.nonzero(road)
    vn, un = np.nonzero(~road)
    ip, ineg = g.choice(len(vs), 64), g.choice(len(vn), 128)
    uv_pos = torch.tensor(np.stack([us[ip], vs[ip]], -1), dtype=torch.float32)[None]
    uv_neg = torch.tensor(np.stack([un[ineg], vn[ineg]], -1), dtype=torch.float32)[None]
    opt = torch.optim.Adam(model.decoder.parameters(), lr=1e-3)
    model.train()
    first = None
    for _ in range(15):
        pos = model.point_features(feats, uv_pos, (96, 64))[0]
        neg = model.point_features(feats, uv_neg, (96, 64))[0]
        loss = combined_loss(pixel_contrastive_loss(pos, neg), None, 0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.update_z(pos)
        first = loss.item() if first is None else first
    assert loss.item() < first
    model.eval()
    with torch.no_grad():
        s = model(model.encoder.normalise(rgb))[0].numpy()
    # AUROC via the rank statistic: P(score(road) > score(grass))
    a, b = s[road], s[~road]
    ranks = np.argsort(np.argsort(np.concatenate([a, b]))) + 1
    auroc = (ranks[: len(a)].sum() - len(a) * (len(a) + 1) / 2) / (len(a) * len(b))
    print(f"toy AUROC {auroc:.3f}")
    assert auroc > 0.95

"""Mask proposers: interface, selection rule, classical quality on a toy scene, SAM."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vstrong.labels import (
    ClassicalProposer,
    LabelConfig,
    NoneProposer,
    Proposer,
    ProposerConfig,
    ProposerWeightsError,
    check_sam_folder,
    compute_frame_labels,
    create_proposer,
    select_mask,
)
from vstrong.labels.proposers import grow_regions, superpixel_adjacency


def test_select_mask_rule():
    masks = np.zeros((3, 10, 10), dtype=bool)
    masks[0, :2] = True  # area 20
    masks[1, :5] = True  # area 50
    masks[2] = True  # area 100
    scores = np.array([0.9, 0.5, 0.99], np.float32)
    assert select_mask(masks, scores, 30, 90) == (1, "")
    assert select_mask(masks, scores, 10, 100) == (2, "")
    assert select_mask(masks, scores, 200, 300) == (None, "mask_too_small")
    assert select_mask(masks[:0], scores[:0], 1, 2) == (None, "no_proposal")


def test_grow_regions_matches_naive_flood_fill():
    rng = np.random.default_rng(0)
    seg = np.arange(36).reshape(6, 6).repeat(3, 0).repeat(3, 1)
    feats = rng.normal(0, 1, (36, 4)) * 4
    feats[[0, 1, 2, 7, 8, 14, 20]] = 0.5  # a similar connected blob around the seed
    seeds = np.zeros(36, dtype=bool)
    seeds[0] = True
    adj = superpixel_adjacency(seg)
    regions, dist = grow_regions(feats, adj, seeds, (1.0,))
    ok = (dist <= 1.0) | seeds
    # Reference: breadth-first search over the 6x6 grid of superpixels.
    seen, todo = {0}, [0]
    while todo:
        k = todo.pop()
        r, c = divmod(k, 6)
        for rr, cc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            j = rr * 6 + cc
            if 0 <= rr < 6 and 0 <= cc < 6 and ok[j] and j not in seen:
                seen.add(j)
                todo.append(j)
    assert set(np.nonzero(regions[0])[0]) == seen
    assert {0, 1, 2, 7, 8, 14, 20} <= seen


@pytest.mark.parametrize("method", ["superpixels", "grabcut"])
def test_classical_grows_the_trajectory_to_the_path(flat_log, method):
    cfg = LabelConfig(proposer=ProposerConfig(classical_method=method))
    prop = create_proposer(cfg.proposer)
    assert isinstance(prop, ClassicalProposer) and isinstance(prop, Proposer)
    fl = compute_frame_labels(flat_log, 0, cfg, prop)
    label = flat_log.load_label(0)
    trav = flat_log.meta.ontology.traversability(label) == 1
    assert fl.mask is not None
    precision = (fl.mask & trav).sum() / fl.mask.sum()
    growth = (fl.mask & trav).sum() / (fl.traj_mask & trav).sum()
    if method == "superpixels":  # the default; grabcut is the measured alternative
        assert precision > 0.95 and growth > 2.0
    else:
        assert (fl.mask & fl.traj_mask).sum() > 0.9 * fl.traj_mask.sum()


def test_none_proposer_and_unknown_name(flat_log):
    img = flat_log.load_image(0)
    m, s = NoneProposer().propose(img, np.zeros((1, 2)))
    assert m.shape == (0, *img.shape[:2]) and s.shape == (0,)
    with pytest.raises(ValueError, match="unknown proposer"):
        create_proposer(ProposerConfig(name="magic"))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ SAM
def _tiny_sam(folder):
    transformers = pytest.importorskip("transformers")
    import torch
    from transformers.models.sam.configuration_sam import (
        SamMaskDecoderConfig,
        SamPromptEncoderConfig,
        SamVisionConfig,
    )

    vc = SamVisionConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=256,
        patch_size=16,
        output_channels=32,
        global_attn_indexes=[1],
        window_size=4,
        mlp_dim=64,
        num_pos_feats=16,
    )
    pc = SamPromptEncoderConfig(
        hidden_size=32, image_size=256, patch_size=16, mask_input_channels=4
    )
    mc = SamMaskDecoderConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        mlp_dim=64,
        iou_head_hidden_dim=32,
    )
    cfg = transformers.SamConfig(
        vision_config=vc.to_dict(),
        prompt_encoder_config=pc.to_dict(),
        mask_decoder_config=mc.to_dict(),
    )
    torch.manual_seed(0)
    transformers.SamModel(cfg).eval().save_pretrained(folder)
    ip = transformers.SamImageProcessor(
        size={"longest_edge": 256}, pad_size={"height": 256, "width": 256}
    )
    transformers.SamProcessor(image_processor=ip).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def tiny_sam(tmp_path_factory):
    return _tiny_sam(tmp_path_factory.mktemp("sam") / "tiny-sam")


@pytest.mark.slow
def test_sam_proposer_from_a_local_folder(tiny_sam, flat_log):
    pc = ProposerConfig(
        name="sam", sam_weights=str(tiny_sam), min_area_fraction=0.0, max_area_fraction=1.0
    )
    prop = create_proposer(pc)
    img = flat_log.load_image(0)
    pts = np.array([[80.0, 100.0], [82.0, 110.0]])
    masks, scores = prop.propose(img, pts)
    assert masks.shape == (3, *img.shape[:2]) and masks.dtype == bool  # multimask
    assert scores.shape == (3,) and scores.dtype == np.float32
    emb = prop.embed(img)
    masks2, scores2 = prop.propose(img, pts, image_embeddings=emb)
    np.testing.assert_array_equal(masks, masks2)
    np.testing.assert_allclose(scores, scores2, rtol=1e-5)
    # Through compute_frame_labels, with and without a precomputed embedding.
    cfg = LabelConfig(proposer=pc)
    a = compute_frame_labels(flat_log, 0, cfg, prop)
    b = compute_frame_labels(flat_log, 0, cfg, prop, image_embeddings=prop.embed(img))
    assert a.mask is not None  # no area limits: the best of three is always kept
    np.testing.assert_array_equal(a.mask, b.mask)
    assert a.mask_score == pytest.approx(b.mask_score, abs=1e-5)
    assert a.mask_pos.shape == (512, 2) and a.mask_reason == ""


@pytest.mark.slow  # builds a tiny SAM (about 3 s)
def test_sam_default_folder_follows_the_weights_dir(tiny_sam, monkeypatch):
    from vstrong.labels import available_proposers

    monkeypatch.setenv("VSTRONG_WEIGHTS", str(tiny_sam.parent / "empty-weights"))
    rows = {name: (ok, why) for name, ok, why in available_proposers()}
    assert rows["classical"] == (True, "") and rows["none"] == (True, "")
    assert rows["sam"][0] is False and "sam-vit-h" in rows["sam"][1]
    import shutil

    weights = tiny_sam.parent / "weights"
    if not (weights / "sam-vit-h").exists():
        shutil.copytree(tiny_sam, weights / "sam-vit-h")
    monkeypatch.setenv("VSTRONG_WEIGHTS", str(weights))
    assert check_sam_folder(None) == weights / "sam-vit-h"
    assert dict((n, ok) for n, ok, _ in available_proposers())["sam"] is True


def test_sam_weights_errors_say_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("VSTRONG_WEIGHTS", str(tmp_path / "w"))
    with pytest.raises(ProposerWeightsError, match=r"does not exist.*sam-vit-huge"):
        check_sam_folder(tmp_path / "nowhere")
    with pytest.raises(ProposerWeightsError, match=r"needs a weights folder.*w/sam-vit-h"):
        check_sam_folder(None)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ProposerWeightsError, match=r"no config\.json"):
        check_sam_folder(empty)
    wrong = tmp_path / "dino"
    wrong.mkdir()
    (wrong / "config.json").write_text(json.dumps({"model_type": "dinov2"}))
    with pytest.raises(ProposerWeightsError, match="'dinov2' model, not SAM"):
        create_proposer(ProposerConfig(name="sam", sam_weights=str(wrong)))
    noweights = tmp_path / "cfgonly"
    noweights.mkdir()
    (noweights / "config.json").write_text(json.dumps({"model_type": "sam"}))
    with pytest.raises(ProposerWeightsError, match="no weights"):
        check_sam_folder(noweights)


@pytest.mark.parametrize("share", [0.0, 0.8, 1.0])
def test_trajectory_negatives_outside_the_mask_by_share(flat_log, share):
    from dataclasses import replace

    from vstrong.labels.footprint import pixel_index

    cfg = LabelConfig()
    cfg = replace(cfg, sampling=replace(cfg.sampling, traj_negatives_outside_mask=share))
    fl = compute_frame_labels(flat_log, 0, cfg, create_proposer(cfg.proposer))
    assert fl.mask is not None and len(fl.traj_neg) == cfg.sampling.traj_negatives
    r, c = pixel_index(fl.traj_neg)
    in_mask = fl.mask[r, c].mean()
    assert not fl.traj_mask[r, c].any()
    if share == 0.0:
        # the paper's negatives: anywhere outside the footprint, the mask included
        assert in_mask > 0.2
    else:
        # exactly the share is drawn outside the mask; the rest may land anywhere
        outside = round(share * len(fl.traj_neg))
        assert not fl.mask[r[:outside], c[:outside]].any()
        assert in_mask <= 1 - share + 1e-9


def test_negative_share_out_of_range_is_refused():
    from vstrong.labels.config import SamplingConfig, SamplingConfigError

    for bad in (-0.1, 1.5, True):
        with pytest.raises(SamplingConfigError, match="traj_negatives_outside_mask"):
            SamplingConfig(traj_negatives_outside_mask=bad)

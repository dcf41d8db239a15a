"""The feature cache is keyed on what determines the features: the encoder's weights by
content, the input size and the log's image files."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from tests.support.logs import write_small_log
from vstrong.logs import Log
from vstrong.models.encoders import create_encoder
from vstrong.training.features import FeatureCache, encode_images, feature_key

NAME = "efficientnet-lite0"
SIZE = (64, 48)


def _random_weights(path: Path, seed: int) -> Path:
    """A random EfficientNet-Lite0 state dict: the same shapes (and file size) whatever the
    seed, as a retrained or fine-tuned trunk saved over the old file would have."""
    from efficientnet_lite_pytorch import EfficientNet

    torch.manual_seed(seed)
    net = EfficientNet.from_name(NAME, image_size=None)
    torch.save(net.state_dict(), path)
    return path


@pytest.fixture
def hash_memo(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "vstrong" / "hashes"


def test_other_weights_under_the_same_name_are_not_reused(tmp_path, hash_memo):
    log = Log.open(write_small_log(tmp_path / "log", frames=3))
    weights = _random_weights(tmp_path / "trunk.pth", seed=0)
    size = weights.stat().st_size
    key_a = feature_key(NAME, str(weights), *SIZE)
    cache_a = FeatureCache(log, key_a)
    cache_a.ensure(create_encoder(NAME, weights), [0, 1, 2], *SIZE, progress=False)
    old = cache_a.load(0)

    _random_weights(weights, seed=1)  # swapped in place: same path, same size
    assert weights.stat().st_size == size
    key_b = feature_key(NAME, str(weights), *SIZE)
    assert key_b != key_a
    cache_b = FeatureCache(log, key_b)
    assert cache_b.folder != cache_a.folder and not any(cache_b.has(p) for p in range(3))
    encoder_b = create_encoder(NAME, weights)
    cache_b.ensure(encoder_b, [0, 1, 2], *SIZE, progress=False)
    got = cache_b.load(0)
    want = [f[0] for f in encode_images(encoder_b, [log.load_image(0)], SIZE)]
    # A random trunk's features are small (and vanish in float16 at the coarse scales):
    # compare the finest scale, relative to its size.
    g, w, o = got[0], want[0], old[0]
    assert float((g - w).norm() / w.norm()) < 1e-2  # the new weights' features
    assert float((g - o).norm() / o.norm()) > 0.1  # not the old weights' ones


def test_key_names_encoder_size_and_content(tmp_path, hash_memo):
    from vstrong.models.encoders.efficientnet import default_weights_file

    packaged = feature_key(NAME, None, *SIZE)
    assert packaged.startswith(f"{NAME}-") and packaged.endswith("-64x48")
    # The packaged weights are hashed by content: naming the same file gives the same key.
    assert feature_key(NAME, str(default_weights_file(NAME)), *SIZE) == packaged
    assert feature_key(NAME, None, 128, 96) != packaged
    a = _random_weights(tmp_path / "a.pth", seed=0)
    b = tmp_path / "b.pth"
    b.write_bytes(a.read_bytes())
    assert feature_key(NAME, a, *SIZE) == feature_key(NAME, str(b), *SIZE)  # same content
    assert any(hash_memo.iterdir())  # remembered: later runs do not re-read the file


def test_edited_images_get_new_features(tmp_path, hash_memo):
    root = write_small_log(tmp_path / "log", frames=2)
    key = feature_key(NAME, None, *SIZE)
    before = FeatureCache(Log.open(root), key).folder
    img = root / "images" / "000001.png"
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert FeatureCache(Log.open(root), key).folder != before
    # Depth and poses do not change features.
    poses = root / "poses.csv"
    poses.write_text(poses.read_text() + "\n")
    assert FeatureCache(Log.open(root), key).folder.parent == before.parent


def test_cache_root_that_is_a_file_is_refused(tmp_path):
    from vstrong.labels import CacheDirError

    afile = tmp_path / "afile"
    afile.write_text("x")
    log = Log.open(write_small_log(tmp_path / "log", frames=2))
    with pytest.raises(CacheDirError, match="is a file"):
        FeatureCache(log, "k", afile)

from __future__ import annotations

import numpy as np
import pytest
import torch

from vstrong.models import prepare_images, resize_images, sample_points, scale_uv
from vstrong.models.encoders import IMAGENET_MEAN, IMAGENET_STD


def test_prepare_images_resizes_and_normalises():
    g = np.random.default_rng(0)
    imgs = [
        g.integers(0, 256, (48, 64, 3), dtype=np.uint8),
        g.integers(0, 256, (96, 128, 3), dtype=np.uint8),
    ]
    x = prepare_images(imgs, (32, 24), IMAGENET_MEAN, IMAGENET_STD)
    assert x.shape == (2, 3, 24, 32) and x.dtype == torch.float32
    ref = (resize_images(imgs[:1], (32, 24))[0, ..., 2] / 255 - IMAGENET_MEAN[2]) / IMAGENET_STD[2]
    np.testing.assert_allclose(x[0, 2].numpy(), ref, rtol=1e-5, atol=1e-5)
    # an image already at the size is untouched; a 2x image is area-averaged
    same = resize_images(imgs[:1], (64, 48))
    np.testing.assert_array_equal(same[0], imgs[0])
    big = np.repeat(np.repeat(imgs[0], 2, axis=0), 2, axis=1)
    np.testing.assert_array_equal(resize_images([big], (64, 48))[0], imgs[0])
    cl = prepare_images(imgs, (32, 24), IMAGENET_MEAN, IMAGENET_STD, channels_last=True)
    assert cl.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(cl, x)
    with pytest.raises(ValueError, match="uint8"):
        resize_images([imgs[0].astype(np.float32)], (32, 24))


def test_scale_uv_maps_pixel_centres():
    uv = torch.tensor([[0.5, 0.5], [639.0, 479.0], [-0.5, -0.5]])
    out = scale_uv(uv, (640, 480), (320, 240))
    torch.testing.assert_close(out, torch.tensor([[0.0, 0.0], [319.25, 239.25], [-0.5, -0.5]]))
    # sampling a map at scaled points equals sampling it at the original points
    fmap = torch.randn(1, 3, 30, 40)
    pts = torch.rand(1, 20, 2) * torch.tensor([639.0, 479.0])
    torch.testing.assert_close(
        sample_points(fmap, pts, (640, 480)),
        sample_points(fmap, scale_uv(pts, (640, 480), (320, 240)), (320, 240)),
    )

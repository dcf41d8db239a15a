"""The allocator tuning: it removes the per-frame page faults of a CPU forward pass."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from vstrong.utils import allocator

# One default-size (320x240) torch prediction per frame, page faults counted over ten
# frames after three warm-up frames; prints the faults per frame.
_PROBE = """
import resource, sys
import numpy as np, torch
import torch.nn.functional as F
torch.set_num_threads(1)
from vstrong.inference import Predictor
from vstrong.models import ModelConfig, TraversabilityModel
m = TraversabilityModel(ModelConfig())
m.update_z(F.normalize(torch.randn(2, m.dim), dim=1))
p = Predictor(m, backend="torch")
img = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
for _ in range(3):
    p(img)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    p(img)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 10)
"""


def _faults_per_frame(tuning: str) -> float:
    env = {**os.environ, allocator.ENV: tuning, "OMP_WAIT_POLICY": "PASSIVE"}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True
    )
    return float(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
    reason="the tuning applies to glibc only",
)
def test_tuning_removes_the_per_frame_page_faults():
    untuned = _faults_per_frame("0")
    if untuned < 500:
        pytest.skip(f"this C library faults only {untuned:.0f} pages a frame untuned")
    tuned = _faults_per_frame("1")
    assert tuned < 0.05 * untuned, (tuned, untuned)


def test_the_environment_turns_it_off(monkeypatch):
    monkeypatch.setattr(allocator, "_state", {})
    monkeypatch.setenv(allocator.ENV, "off")
    assert allocator.tune_allocator() is False
    # decided once per process
    monkeypatch.setenv(allocator.ENV, "1")
    assert allocator.tune_allocator() is False
    monkeypatch.setattr(allocator, "_state", {})
    on_glibc = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
    assert allocator.tune_allocator() is on_glibc

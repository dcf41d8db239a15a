"""The renderer's numba kernels give the numpy code's bits, on inputs chosen to hit its
edges (mip-level boundaries, texel borders, points off the ground grid), and load once
per process for the types the renderer passes."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from vstrong.geometry import GridSpec
from vstrong.sim import kernels, textures
from vstrong.sim.biome import Material
from vstrong.sim.raster import numba_available
from vstrong.sim.render import HOOD_MATERIAL, Renderer, _kernel_tables
from vstrong.sim.world import EDGE_JITTER, World

needs_numba = pytest.mark.skipif(not numba_available(), reason="numba missing")

# Cheap textures (a photo and a small procedural one), with an int contrast as YAML
# gives it and odd scales.
MATERIALS = (
    Material((60, 90, 40), (120, 140, 60), "gravel", 1.6, 1.2),
    Material((70, 50, 30), (130, 100, 60), "smooth", 0.37, 2),
    HOOD_MATERIAL,
)


def _texels_on_level_edges(rng: np.random.Generator, n: int) -> np.ndarray:
    """Texels per pixel on (one ulp either side of) the mip levels' boundaries, for the
    first and the rotated second (x 0.23) sample, plus ordinary values and inf / NaN."""
    edge = 2.0 ** rng.integers(-1, 10, n) / 1.4142135
    edge /= np.where(rng.uniform(size=n) < 0.3, 0.23, 1.0)
    t = np.where(rng.uniform(size=n) < 0.6, edge, rng.uniform(0, 400, n))
    t = np.nextafter(t, np.where(rng.uniform(size=n) < 0.5, np.inf, -np.inf))
    t[:6] = [np.inf, np.nan, 0.0, -1.0, 1e300, 1.0]
    return t


@needs_numba
def test_albedo_kernel_matches_numpy_on_mip_level_edges():
    rng = np.random.default_rng(0)
    n = 60_000
    renderer = SimpleNamespace(materials=MATERIALS)
    tables = _kernel_tables(MATERIALS)
    assert tables is not None
    mat = rng.integers(0, len(MATERIALS), n)
    st = (rng.standard_normal((n, 2)) * rng.choice([0.01, 1.0, 40.0, 3000.0], (n, 1))).astype(
        np.float32
    )
    st[:200] = np.round(st[:200] * 64) / 64  # on texel borders
    texels = _texels_on_level_edges(rng, n)
    macro = rng.uniform(size=n) < 0.5
    mat_lin = tuple((rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)) for _ in MATERIALS)
    look = SimpleNamespace(
        mat_lin=tuple((a.astype(np.float32), b.astype(np.float32)) for a, b in mat_lin)
    )
    want = Renderer._albedo(renderer, mat, st, texels, macro, look)  # type: ignore[arg-type]
    got = Renderer._albedo_numba(renderer, mat, st, texels, macro, look, tables)  # type: ignore[arg-type]
    assert got.tobytes() == want.tobytes()


def _ground_world(rng: np.random.Generator) -> SimpleNamespace:
    """A World-like ground: 2 layer fields, shadow and normal x, y on a 0.25 m grid."""
    shape = (70, 90)
    fields = rng.normal(0, 0.5, (2, *shape)).astype(np.float32)
    shadow = rng.uniform(0.3, 1.0, shape).astype(np.float32)
    nxy = rng.normal(0, 0.3, (2, *shape)).astype(np.float32)
    stack = np.ascontiguousarray(np.concatenate([fields, shadow[None], nxy]).transpose(1, 2, 0))
    return SimpleNamespace(
        ground_grid=GridSpec((-3.3, 7.1), 0.25, shape),
        ground_fields=fields,
        ground_stack=stack,
        layer_class=np.array([4, 7, 2], np.int32),
        layer_material=np.array([0, 1, 2], np.int32),
    )


@needs_numba
def test_surface_kernel_samples_the_ground_as_numpy_does():
    rng = np.random.default_rng(1)
    world = _ground_world(rng)
    grid = world.ground_grid
    n = 50_000
    lo = np.array(grid.origin)
    hi = lo + np.array(grid.shape[::-1]) * grid.resolution
    xy = rng.uniform(lo - 2.0, hi + 2.0, (n, 2))  # some off the grid: clamped
    xy[:5000] = np.round(xy[:5000] * 8) / 8  # on cell centres and borders
    p_w = np.concatenate([xy, rng.normal(0, 1, (n, 1))], axis=1)
    tables = _kernel_tables(MATERIALS)
    assert tables is not None and kernels.surface_numba is not None
    out = {
        "kind": np.empty(n, np.int64),
        "layer": np.empty(n, np.int64),
        "cls": np.empty(n, np.int64),
        "mat": np.empty(n, np.int64),
        "n_w": np.empty((n, 3), np.float32),
        "tint": np.empty((n, 3), np.float32),
        "st": np.empty((n, 2), np.float32),
        "shadow": np.empty(n, np.float32),
    }
    i32 = np.zeros(1, np.int32)
    kernels.surface_numba(
        p_w, p_w, np.zeros(n, np.int64), 1, 0,
        (np.zeros(1, np.int64), np.zeros((1, 3)), i32, i32, i32, np.ones((1, 3), np.float32)),
        (world.ground_stack, 2, world.layer_class, world.layer_material,
         float(grid.origin[0]), float(grid.origin[1]), float(grid.resolution),
         np.float32(EDGE_JITTER * 2.0)),
        (tables.flat, tables.offsets, tables.sizes, tables.dirt),
        (np.zeros(3), 2, 1),
        tuple(out.values()),
    )  # fmt: skip
    layer, shadow, normal = World.ground_sample(world, xy)  # type: ignore[arg-type]
    np.testing.assert_array_equal(out["kind"], 0)
    np.testing.assert_array_equal(out["layer"], layer)
    assert out["shadow"].tobytes() == shadow.astype(np.float32).tobytes()
    assert out["n_w"].tobytes() == normal.astype(np.float32).tobytes()
    assert out["st"].tobytes() == xy.astype(np.float32).tobytes()
    np.testing.assert_array_equal(out["cls"], world.layer_class[layer])
    assert (out["tint"] == 1).all()


@needs_numba
@pytest.mark.slow
def test_warm_up_loads_the_signatures_the_renderer_uses(tiny_sim):
    kernels.warm_up()
    tiny_sim.renderer.render(tiny_sim.frame_pose(0))
    from vstrong.sim import raster

    for kernel in (
        raster.raster_camera_numba,
        kernels.surface_numba,
        kernels.albedo_numba,
        kernels.light_numba,
    ):
        assert kernel is not None
        assert len(kernel.signatures) == 1, kernel  # a second one costs a compile


def test_texture_pyramid_is_made_once_when_threads_ask_together(monkeypatch):
    made = []
    slow = textures._pyramid

    def counting(name: str) -> textures.Pyramid:
        made.append(name)
        time.sleep(0.05)  # both threads are inside before the first one finishes
        return slow(name)

    monkeypatch.setattr(textures, "_pyramids", {})
    monkeypatch.setattr(textures, "_pyramid", counting)
    got = []
    threads = [
        threading.Thread(target=lambda: got.append(textures.texture_pyramid("gravel")))
        for _ in range(3)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert made == ["gravel"]
    assert got[0] is got[1] is got[2]


@needs_numba
@pytest.mark.slow
def test_kernels_work_where_no_numba_cache_folder_is_writable(tmp_path):
    # A copy of the package whose __pycache__ folders cannot be created (a file is in the
    # way) and a user cache folder that cannot be created either: numba then refuses
    # cache=True on decoration, and the kernels must compile in memory instead.
    src = Path(__file__).resolve().parents[2] / "src" / "vstrong"
    pkg = tmp_path / "ro" / "vstrong"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    for folder in [pkg, *[p for p in pkg.rglob("*") if p.is_dir()]]:
        (folder / "__pycache__").write_text("not a folder")
    env = dict(os.environ, PYTHONPATH=str(pkg.parent), XDG_CACHE_HOME="/dev/null/cache")
    env.pop("NUMBA_CACHE_DIR", None)
    code = textwrap.dedent(
        f"""
        import numpy as np
        import vstrong.sim
        from vstrong.sim import raster
        assert vstrong.sim.__file__.startswith({str(pkg)!r}), vstrong.sim.__file__
        assert type(raster.raster_numba._cache).__name__ == "NullCache"
        uv = np.array([[[1.0, 1.0], [6.0, 1.0], [1.0, 5.0]]])
        wbuf, tri = raster.rasterise(uv, np.ones((1, 3)), 8, 6, "numba")
        assert (tri == 0).sum() > 5
        from vstrong.costmap import projection  # its BEV kernels are compiled the same way
        assert type(projection._bev_numba._cache).__name__ == "NullCache"
        print("ok")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
    assert not any(tmp_path.rglob("*.nbi"))  # nothing was cached anywhere under it


@needs_numba
@pytest.mark.slow
def test_fused_shading_matches_numpy_with_every_randomised_extra(tiny_sim):
    from vstrong.sim.randomise import Randomisation, randomise_biome

    sim = tiny_sim
    renderer = sim.renderer
    # Puddles, overgrown and two-track trail, another shadow strength, patch tint.
    rand = Randomisation(enabled=True, puddles=1.0, overgrown=1.0, two_track=1.0)
    looks = [None] + [
        renderer.look(randomise_biome(sim.spec, seed, rand, segment=1)) for seed in (1, 2)
    ]
    renderer.patch_tint = 0.15
    try:
        for i, look in enumerate(looks):
            pose = sim.frame_pose(i % len(sim.frame_times))
            renderer.backend = "numba"
            a = renderer.render(pose, frame_seed=i, look=look)
            renderer.backend = "numpy"
            b = renderer.render(pose, frame_seed=i, look=look)
            assert a.rgb.tobytes() == b.rgb.tobytes()
            assert a.depth.tobytes() == b.depth.tobytes()
            assert a.label.tobytes() == b.label.tobytes()
    finally:
        renderer.backend, renderer.patch_tint = "auto", 0.0

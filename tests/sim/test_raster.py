import numpy as np
import pytest

from vstrong.sim.raster import clip_near, numba_available, rasterise

BACKENDS = ["numpy"] + (["numba"] if numba_available() else [])


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_triangle_known_pixels(backend):
    # Right triangle with legs along the axes: covers pixel centres with u + v <= 4.
    uv = np.array([[[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]])
    w = np.full((1, 3), 0.5)
    wbuf, tri = rasterise(uv, w, 8, 6, backend)
    expect = np.zeros((6, 8), bool)
    for r in range(6):
        for c in range(8):
            expect[r, c] = c + r <= 4
    np.testing.assert_array_equal(tri >= 0, expect)
    np.testing.assert_allclose(wbuf[expect], 0.5)
    assert (wbuf[~expect] == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_inverse_depth_is_affine_and_nearest_wins(backend):
    # A far triangle covering the image and a nearer one in front of part of it.
    far = [[-10.0, -10.0], [50.0, -10.0], [-10.0, 50.0]]
    near = [[2.0, 2.0], [9.0, 2.0], [2.0, 9.0]]
    uv = np.array([far, near])
    w = np.array([[0.1, 0.2, 0.3], [1.0, 1.0, 1.0]])
    wbuf, tri = rasterise(uv, w, 12, 12, backend)
    assert tri[3, 3] == 1 and tri[0, 0] == 0 and tri[11, 11] == 0
    # On the far triangle w(u, v) = 0.1 + 0.1 (u + 10) / 60 + 0.2 (v + 10) / 60.
    r, c = 0, 7
    assert tri[r, c] == 0
    assert wbuf[r, c] == pytest.approx(0.1 + 0.1 * (c + 10) / 60 + 0.2 * (r + 10) / 60, abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_ties_go_to_the_first_triangle(backend):
    t = [[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]]
    w = np.full((3, 3), 0.5)
    _, tri = rasterise(np.array([t, t, t]), w, 8, 8, backend)
    assert set(np.unique(tri)) == {-1, 0}


@pytest.mark.parametrize("backend", BACKENDS)
def test_winding_does_not_matter(backend):
    ccw = np.array([[[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]]])
    cw = ccw[:, ::-1]
    w = np.full((1, 3), 0.5)
    np.testing.assert_array_equal(
        rasterise(ccw, w, 8, 8, backend)[1], rasterise(cw, w, 8, 8, backend)[1]
    )


@pytest.mark.skipif(not numba_available(), reason="numba missing")
def test_numba_and_numpy_agree_bit_for_bit():
    rng = np.random.default_rng(7)
    n = 1500
    centre = rng.uniform([-20, -20], [110, 90], (n, 1, 2))
    size = np.exp(rng.uniform(np.log(0.3), np.log(60), (n, 1, 1)))
    uv = centre + size * rng.normal(0, 1, (n, 3, 2))
    uv[:40] = np.round(uv[:40])  # vertices on pixel centres: edge and tie cases
    uv[40:50, 2] = uv[40:50, 1]  # degenerate
    w = rng.uniform(0.01, 2.0, (n, 3))
    w[100:200] = w[100:200, :1]  # many equal-depth overlaps
    a = rasterise(uv, w, 96, 72, "numba")
    b = rasterise(uv, w, 96, 72, "numpy")
    np.testing.assert_array_equal(a[1], b[1])
    assert a[0].tobytes() == b[0].tobytes()
    assert (a[1] >= 0).mean() > 0.5


def test_clip_near_keeps_geometry_in_front():
    near = 0.1
    tris = np.array(
        [
            [[0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0]],  # in front
            [[0, 0, -1.0], [1, 0, -1.0], [0, 1, -1.0]],  # behind
            [[0, 0, 1.0], [1, 0, -1.0], [0, 1, -1.0]],  # one vertex in front
            [[0, 0, -1.0], [1, 0, 1.0], [0, 1, 1.0]],  # two in front
        ]
    )
    out, src = clip_near(tris, near)
    assert (out[..., 2] >= near - 1e-12).all()
    assert sorted(src.tolist()) == [0, 2, 3, 3]
    # Clipping at z = near of the single-vertex case: edges cut at their midpoint-ish.
    one = out[src == 2][0]
    np.testing.assert_allclose(one[0], [0, 0, 1.0])
    np.testing.assert_allclose(one[1], [0.45, 0, 0.1])
    # Two-vertex case: the quad's area in the xy plane equals the part in front.
    two = out[src == 3]
    area = sum(0.5 * abs(np.cross(t[1] - t[0], t[2] - t[0])[2]) for t in two)
    full = 0.5
    cut = 0.5 * 0.55 * 0.55  # the corner behind the plane: edges cut at 0.55 of their length
    assert area == pytest.approx(full - cut)


def test_rasterise_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(T, 3, 2\)"):
        rasterise(np.zeros((2, 3, 3)), np.zeros((2, 3)), 4, 4)
    with pytest.raises(ValueError, match="backend"):
        rasterise(np.zeros((1, 3, 2)), np.ones((1, 3)), 4, 4, "gpu")  # type: ignore[arg-type]

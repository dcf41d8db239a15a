import numpy as np
import pytest

from vstrong.geometry import GridSpec


def test_world_to_cell_and_centres():
    g = GridSpec(origin=(-10.0, -5.0), resolution=0.5, shape=(20, 40))
    assert g.extent == (-10.0, 10.0, -5.0, 5.0)
    rc, inside = g.world_to_cell(
        np.array([[-10.0, -5.0], [-9.76, -4.6], [9.99, 4.99], [10.0, 0.0]])
    )
    assert inside.tolist() == [True, True, True, False]
    assert rc[:3].tolist() == [[0, 0], [0, 0], [19, 39]]
    centres = g.cell_centres()
    rc2, inside2 = g.world_to_cell(centres)
    assert inside2.all()
    np.testing.assert_array_equal(rc2[..., 0], np.arange(20)[:, None].repeat(40, 1))
    np.testing.assert_allclose(g.world_to_continuous(centres[3, 7]), [3, 7])
    with pytest.raises(ValueError):
        GridSpec((0, 0), 0.0, (1, 1))

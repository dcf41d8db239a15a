"""End-to-end frame conventions on a synthetic log: the ground-truth labels projected
with the log's depth, intrinsics, extrinsics and poses land on the log's BEV map."""

import numpy as np
import pytest

from vstrong.costmap import BevProjector, CostmapConfig
from vstrong.logs import Log


@pytest.mark.slow  # synthesises a log (about 3 s)
def test_projected_lethal_labels_match_bev_map(tiny_forest_log):
    log = Log.open(tiny_forest_log)
    meta, bev = log.meta, log.bev_map
    assert bev is not None
    lut = np.zeros(256, dtype=np.float32)
    for c in meta.ontology.classes:
        lut[c.id] = float(c.lethal)
    # The default height band (the terrain has relief, so a tight band around z = 0
    # would drop the ground on slopes).
    cfg = CostmapConfig(aggregation="max", max_range=25)
    proj = BevProjector(
        meta.camera.K,
        meta.T_vehicle_camera,
        bev.grid,
        (meta.camera.width, meta.camera.height),
        meta.camera.distortion or None,
        cfg,
    )
    for i in (0, 6):
        cost = lut[log.load_label(i)]
        T_world_vehicle = log.pose_at(log.records[i].timestamp)
        values, counts = proj.accumulate(cost, log.load_depth(i), T_grid_vehicle=T_world_vehicle)
        known = counts > 0
        lethal, free = known & (values >= 0.5), known & (values < 0.5)
        assert known.sum() > 500 and lethal.sum() > 10
        assert bev.lethal[lethal].mean() > 0.9
        assert (~bev.lethal[free]).mean() > 0.85

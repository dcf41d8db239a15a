"""End to end: a model trained on one synthetic forest drive, its costs calibrated on
frames held back from training, replayed with ``vstrong replay`` over another drive of
the same biome; the bag's ``/vstrong/costmap`` grids, read back with the independent
``mcap`` reader, are checked against the simulator's ground truth and read as Nav2's
StaticLayer reads them.

What the simulator's BEV map can vouch for: its lethal cells are the discs of the
objects' parts below vehicle height, padded by half a cell diagonal, so many of them are
ground the camera sees beside or under an object, and an object's back is hidden. The
perfect model (the simulator's own labels as cost, through the same runtime) publishes
only 0.32 of the observed BEV-lethal cells as 100. An obstacle cell *seen standing* is
therefore one the BEV map calls lethal and the perfect model publishes as 100 (all but
0.1 % of the perfect model's 100s are BEV-lethal).

Measured with these settings (training seed 0, replayed drive seed 1), and in brackets
the range over six combinations (training seed 0 or 1, drives of seeds 1, 2 and 3), on
which every threshold below held: seen-obstacle cells at 100: 0.62 (0.33 .. 0.76); seen
obstacles with a 100 cell: 12 / 12 (0.75 .. 1); 100-cells within 1 m of a BEV-lethal
cell: 0.91 (0.63 .. 0.91); trail cells at 100: 0.003 (at most 0.023); drivable cells at
100: 0.04 (at most 0.12). The wrong 100s are off-trail grass, ferns and dirt in streaks
behind obstacles: the stride-8 cost image blurs an obstacle's edge onto background
pixels whose depth puts them metres behind it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from numpy.typing import NDArray
from scipy import ndimage

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")
mcap_reader = pytest.importorskip("mcap.reader", reason="mcap is not installed")
mcap_ros2 = pytest.importorskip("mcap_ros2.decoder", reason="mcap-ros2-support is not installed")

from tests.runtime._helpers import Pred  # noqa: E402
from tests.runtime.test_occupancy import nav2_interpret_value  # noqa: E402
from tests.support.training import small_config  # noqa: E402
from vstrong.cli.main import main  # noqa: E402
from vstrong.costmap.export import nav2_static_layer_cost  # noqa: E402
from vstrong.logs import Log  # noqa: E402
from vstrong.runtime import Runtime, RuntimeConfig  # noqa: E402
from vstrong.runtime.replay import COSTMAP_TOPIC, merged_events, open_source, run_loop  # noqa: E402

# 256x192 images and model input, 200 steps: with 160x120 images, a 128x96 input and 100
# / 200 / 400 steps, 0.28 / 0.40 / 0.49 of the seen-obstacle cells were at 100 (the
# stride-8 cost image blurs thin trunks away); 192x144 was between.
WIDTH, HEIGHT = 256, 192
TRAIN_FRAMES, REPLAY_FRAMES = 50, 20
FRAME_RATE = 2.0  # 1.5 m between frames: 50 frames cover 75 m of trail
STEPS = 200
HOLDOUT_EVERY = 5  # 10 of the 50 frames fit the calibration, 40 train
NEAR_OBSTACLE_CELLS = 2  # BEV cells (0.25 m): "beside an obstacle" for the free-cell checks
NEXT_TO_OBSTACLE_CELLS = 4  # 1 m: a 100 this close to an obstacle is the obstacle's


def _synth(out: Path, seed: int, frames: int) -> Path:
    from vstrong.sim import SimConfig, synthesize

    cfg = SimConfig(
        biome="forest-trail",
        frames=frames,
        seed=seed,
        width=WIDTH,
        height=HEIGHT,
        frame_rate=FRAME_RATE,
        preview_frames=1,
    )
    return synthesize(cfg, out, progress=False)


@dataclass
class Observed:
    """Every world cell the replayed drive observed, with the value of the last grid that
    had it as known (the costmap's final word on it).

    Attributes:
        rc: (N, 2) world cell index (row along y, column along x) at ``resolution``.
        value: (N,) published OccupancyGrid value, 0..100.
        resolution: cell side, metres.
    """

    rc: NDArray[np.int64]
    value: NDArray[np.int64]
    resolution: float


def _fold(grids: list[tuple[float, float, float, NDArray[np.int8]]]) -> Observed:
    """The last known value of every world cell over rolling grids (origin x, origin y,
    resolution, (rows, cols) data), in order. The grids are world-aligned and snapped to
    whole cells, so a cell's index is its corner divided by the resolution."""
    res = grids[0][2]
    assert all(g[2] == pytest.approx(res) for g in grids)
    corners = np.array([(round(oy / res), round(ox / res)) for ox, oy, _, _ in grids])
    shapes = np.array([g[3].shape for g in grids])
    lo, hi = corners.min(0), (corners + shapes).max(0)
    world = np.full(hi - lo, -1, np.int64)
    for (r, c), (*_, data) in zip(corners - lo, grids, strict=True):
        view = world[r : r + data.shape[0], c : c + data.shape[1]]
        known = data != -1
        view[known] = data[known]
    rows, cols = np.nonzero(world != -1)
    return Observed(np.stack([rows + lo[0], cols + lo[1]], 1), world[rows, cols], res)


def _bag_grids(bag: Path) -> list[tuple[float, float, float, NDArray[np.int8]]]:
    files = list(bag.glob("*.mcap"))
    assert len(files) == 1, files
    grids = []
    with files[0].open("rb") as fh:
        reader = mcap_reader.make_reader(fh, decoder_factories=[mcap_ros2.DecoderFactory()])
        for *_, msg in reader.iter_decoded_messages(topics=[COSTMAP_TOPIC]):
            assert msg.header.frame_id == "odom" and msg.info.origin.orientation.w == 1.0
            data = np.asarray(msg.data, np.int8).reshape(msg.info.height, msg.info.width)
            o = msg.info.origin.position
            grids.append((float(o.x), float(o.y), float(msg.info.resolution), data))
    return grids


def _perfect_grids(log_path: Path) -> list[tuple[float, float, float, NDArray[np.int8]]]:
    """The grids a perfect model would publish: the log's labels as cost (1 lethal class,
    0 otherwise) through the same runtime and loop as replay, with replay's defaults."""
    log = Log.open(log_path)
    lut = np.zeros(256, np.float32)
    for c in log.meta.ontology.classes:
        lut[c.id] = float(c.lethal)
    by_image = {log.load_image(i).tobytes(): lut[log.load_label(i)] for i in range(len(log))}

    def predict(image: NDArray[np.uint8]) -> Pred:
        return Pred(by_image[image.tobytes()])

    src = open_source(log_path, None, need_extrinsics=True)
    outs: list = []
    cfg = RuntimeConfig()
    run_loop(Runtime(predict, src.T_base_camera, cfg), merged_events(src, cfg.max_pose_gap_s),
             on_output=outs.append)  # fmt: skip
    src.close()
    assert len(outs) == len(log)
    return [(*o.origin_xy, o.resolution, o.occupancy.reshape(o.height, o.width)) for o in outs]


@dataclass
class Drive:
    """The replayed drive's observed cells, their ground truth and the run's summary."""

    run: Path
    summary: dict
    value: NDArray[np.int64]
    """(N,) published value of each observed cell."""
    perfect: NDArray[np.int64]
    """(N,) what the perfect model published there (-1: it never observed the cell)."""
    bev_lethal: NDArray[np.bool_]
    next_to_obstacle: NDArray[np.bool_]
    """Within NEXT_TO_OBSTACLE_CELLS of a BEV-lethal cell."""
    obstacle_id: NDArray[np.int64]
    """Connected BEV-lethal region of the cell (0: none)."""
    drivable: NDArray[np.bool_]
    """A traversable class, not within NEAR_OBSTACLE_CELLS of a BEV-lethal cell."""
    trail: NDArray[np.bool_]
    """The trail class, not near an obstacle."""

    @property
    def seen_obstacle(self) -> NDArray[np.bool_]:
        """BEV-lethal and published 100 by the perfect model: an obstacle seen standing."""
        return self.bev_lethal & (self.perfect == 100)


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Drive:
    from vstrong.training import train

    root = tmp_path_factory.mktemp("calibrated")
    train_log = _synth(root / "train", seed=0, frames=TRAIN_FRAMES)
    replay_log = _synth(root / "drive", seed=1, frames=REPLAY_FRAMES)
    cfg = small_config()
    cfg.model = replace(cfg.model, input_width=WIDTH, input_height=HEIGHT)
    cfg.optim = replace(cfg.optim, min_steps=STEPS)
    cfg.calibration = replace(cfg.calibration, holdout_every=HOLDOUT_EVERY)
    run = root / "run"
    train(cfg, [train_log], run, progress=False)
    summary = json.loads((run / "train_summary.json").read_text())

    bag = root / "bag"
    rc = main(["replay", "--source", str(replay_log), "--run", str(run), "--out", str(bag),
               "--quiet"])  # fmt: skip
    assert rc == 0
    obs = _fold(_bag_grids(bag))
    perfect = _fold(_perfect_grids(replay_log))
    assert perfect.resolution == pytest.approx(obs.resolution)
    # The perfect model's value at each cell the model observed (the same pixels reach
    # the same cells: the model's costs are all finite).
    lookup = {tuple(k): int(v) for k, v in zip(perfect.rc.tolist(), perfect.value, strict=True)}
    perfect_value = np.array([lookup.get(tuple(k), -1) for k in obs.rc.tolist()])

    log = Log.open(replay_log)
    bev = log.bev_map
    assert bev is not None
    # The odom frame of a replayed vstrong log is the log's world frame, the BEV map's.
    centres = (obs.rc[:, ::-1] + 0.5) * obs.resolution
    cells, inside = bev.grid.world_to_cell(centres)
    assert inside.all(), "observed cells outside the simulated world"
    r, c = np.asarray(cells).T
    traversable = [k.id for k in log.meta.ontology.classes if k.traversability == "traversable"]
    near = ndimage.binary_dilation(bev.lethal, iterations=NEAR_OBSTACLE_CELLS)[r, c]
    classes = bev.classes[r, c]
    trail_id = next(k.id for k in log.meta.ontology.classes if k.name == "trail")
    return Drive(
        run=run,
        summary=summary,
        value=obs.value,
        perfect=perfect_value,
        bev_lethal=bev.lethal[r, c],
        next_to_obstacle=ndimage.binary_dilation(bev.lethal, iterations=NEXT_TO_OBSTACLE_CELLS)[
            r, c
        ],
        obstacle_id=ndimage.label(bev.lethal)[0][r, c],
        drivable=np.isin(classes, traversable) & ~near,
        trail=(classes == trail_id) & ~near,
    )


@pytest.mark.slow
def test_costs_are_calibrated_on_held_back_frames(drive: Drive) -> None:
    cal = drive.summary["calibration"]
    assert cal["source"] == "isotonic" and cal["held_out"] is True, cal
    assert cal["frames"] == TRAIN_FRAMES // HOLDOUT_EVERY, cal
    # the held-back frames were not trained on
    assert drive.summary["frames"] == TRAIN_FRAMES - cal["frames"]
    doc = yaml.safe_load((drive.run / "model.yaml").read_text())
    assert doc["calibration"]["source"] == "isotonic"


@pytest.mark.slow
def test_the_perfect_model_marks_only_obstacles(drive: Drive) -> None:
    """The reference itself: every 100 of the labels through the runtime is a BEV-lethal
    cell, and the drive saw enough obstacles to measure."""
    perfect_lethal = drive.perfect == 100
    assert drive.bev_lethal[perfect_lethal].mean() > 0.98  # measured 0.999
    assert drive.seen_obstacle.sum() > 500 and drive.trail.sum() > 1000
    assert len(np.unique(drive.obstacle_id[drive.seen_obstacle])) >= 8


def _shares(drive: Drive) -> str:
    v, seen = drive.value, drive.seen_obstacle
    lethal = v == 100
    ids = np.unique(drive.obstacle_id[seen])
    hit = sum(bool(lethal[drive.obstacle_id == i].any()) for i in ids)
    return (
        f"seen-obstacle cells at 100: {lethal[seen].mean():.3f} of {seen.sum()}; "
        f"BEV-lethal cells at 100: {lethal[drive.bev_lethal].mean():.3f}; "
        f"seen obstacles with a 100 cell: {hit} / {len(ids)}; "
        f"100-cells: {lethal.sum()}, BEV-lethal {drive.bev_lethal[lethal].mean():.3f}, "
        f"within 1 m of one {drive.next_to_obstacle[lethal].mean():.3f}; "
        f"trail at 100: {lethal[drive.trail].mean():.4f}, <= 30: "
        f"{(v[drive.trail] <= 30).mean():.3f}, median {np.median(v[drive.trail]):.0f}; "
        f"drivable at 100: {lethal[drive.drivable].mean():.3f}, <= 30: "
        f"{(v[drive.drivable] <= 30).mean():.3f}"
    )


@pytest.mark.slow
def test_obstacles_are_published_lethal(drive: Drive) -> None:
    msg = _shares(drive)
    v, seen = drive.value, drive.seen_obstacle
    lethal = v == 100
    assert lethal[seen].mean() >= 0.3, msg  # measured 0.62
    ids = np.unique(drive.obstacle_id[seen])
    hit = np.mean([lethal[drive.obstacle_id == i].any() for i in ids])
    assert hit >= 0.7, msg  # measured 12 / 12
    # Most 100s are an obstacle or within 1 m of one (measured 0.91).
    assert drive.next_to_obstacle[lethal].mean() >= 0.6, msg
    # An obstacle is far more often lethal than drivable ground (measured 0.62 vs 0.04).
    assert lethal[seen].mean() >= 4 * lethal[drive.drivable].mean(), msg


@pytest.mark.slow
def test_trail_and_drivable_ground_are_free(drive: Drive) -> None:
    msg = _shares(drive)
    v = drive.value
    assert (v[drive.trail] == 100).mean() <= 0.05, msg  # measured 0.003
    assert (v[drive.trail] <= 30).mean() >= 0.9, msg  # measured 0.99
    assert np.median(v[drive.trail]) <= 5, msg  # measured 0
    assert (v[drive.drivable] == 100).mean() <= 0.15, msg  # measured 0.04
    assert (v[drive.drivable] <= 30).mean() >= 0.75, msg  # measured 0.92


@pytest.mark.parametrize("trinary", [True, False], ids=["trinary", "graded"])
@pytest.mark.slow
def test_nav2_static_layer_reads_obstacles_lethal_and_trail_free(
    drive: Drive, trinary: bool
) -> None:
    """Nav2's StaticLayer (lethal_cost_threshold 100, track_unknown_space, unknown -1) in
    both readings: exactly the 100-cells are LETHAL, so the obstacles are and the trail
    is not; the trail is FREE (trinary) or keeps its low graded cost."""
    msg = _shares(drive)
    values = np.unique(drive.value)
    table = {
        int(u): nav2_interpret_value(int(u), trinary_costmap=trinary, unknown_cost_value=-1)
        for u in [-1, *values.tolist()]
    }
    nav = np.array([table[int(u)] for u in drive.value])
    # The library's mirror of the rule reads the same.
    np.testing.assert_array_equal(nav, nav2_static_layer_cost(drive.value, trinary_costmap=trinary))
    assert table[-1] == 255  # never observed: NO_INFORMATION, never free
    np.testing.assert_array_equal(nav == 254, drive.value == 100)
    assert (nav[drive.seen_obstacle] == 254).mean() >= 0.3, msg
    trail = nav[drive.trail]
    assert (trail == 254).mean() <= 0.05, msg
    if trinary:
        assert (trail == 0).mean() >= 0.95, msg
    else:
        # The graded cost v / 100 * 254: low on the trail (cost 0.3 -> 76).
        assert (trail <= 76).mean() >= 0.9 and np.median(trail) <= 12, msg
        assert (nav[drive.drivable] <= 76).mean() >= 0.75, msg

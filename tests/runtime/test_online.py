"""The online learner: offline-equal labels, atomic model swaps, bounded memory, the
stop / reverse pause, the non-finite stop and ``vstrong replay --learn``."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom

from tests.cli.bad_input import assert_one_line_error, run_vstrong
from tests.runtime._helpers import camera, down_camera, small_config
from vstrong.geometry import make_se3
from vstrong.labels import FootprintConfig, LabelConfig, compute_frame_labels, create_proposer
from vstrong.logs import Log
from vstrong.models.checkpoint import save_model
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.runtime import ImageFrame, PoseSample, Runtime
from vstrong.runtime.online import (
    OnlineConfig,
    OnlineLearner,
    OnlinePredictor,
    RingReservoir,
    StoredFrame,
    frozen_copy,
    horizon_complete,
)
from vstrong.runtime.replay import RealTimePacer, log_source, merged_events, run_loop

SIZE = ModelConfig(input_width=64, input_height=48)


@pytest.fixture(scope="module")
def encoder():
    return create_encoder(DEFAULT_ENCODER)


def fresh_model(encoder, seed: int = 0, z: bool = False) -> TraversabilityModel:
    torch.manual_seed(seed)
    m = TraversabilityModel(SIZE, encoder=encoder)
    if z:
        m.update_z(F.normalize(torch.randn(4, m.dim), dim=1))
    return m.eval()


def learner_for(log: Log, model: TraversabilityModel, **kw: object) -> OnlineLearner:
    kw.setdefault("label_stride", 1)
    cfg = OnlineConfig(mode="sync", **kw)  # type: ignore[arg-type]
    return OnlineLearner(
        model, log.meta.T_vehicle_camera, cfg, vehicle=log.meta.vehicle, ego_mask=log.ego_mask
    )


def replay_into(learner: OnlineLearner, path: Path, use_depth: bool = True) -> None:
    """Stream a log through a runtime into the learner (sync); without ``use_depth`` every
    frame arrives with depth None (the learner labels it on made-up flat ground)."""
    src = log_source(path, use_depth=use_depth)
    rt = Runtime(learner.predictor, src.T_base_camera)
    run_loop(
        rt,
        merged_events(src, 0.25),
        on_frame=learner.add_frame,
        on_pose=learner.add_pose,
        after_frame=lambda f: learner.work(),
    )
    learner.work()


@pytest.mark.slow
def test_learner_labels_equal_the_offline_labels(tiny_forest_log, encoder) -> None:
    log = Log.open(tiny_forest_log)
    learner = learner_for(log, fresh_model(encoder), holdout_every=0)
    made: dict[int, object] = {}
    encode = learner._encode

    def keep(frame, fl):
        made[frame.seq] = fl
        return encode(frame, fl)

    learner._encode = keep  # type: ignore[method-assign]
    replay_into(learner, tiny_forest_log)
    assert sorted(made) == list(range(len(log)))  # every frame of the log was labelled
    proposer = create_proposer(learner.config.labels.proposer)
    for i, fl in made.items():
        ref = compute_frame_labels(log, i, learner.config.labels, proposer).to_arrays()
        got = fl.to_arrays()  # type: ignore[attr-defined]
        assert got.keys() == ref.keys()
        for k in ref:
            assert np.array_equal(got[k], ref[k], equal_nan=got[k].dtype.kind == "f"), (i, k)
    s = learner.stats
    assert s.labelled == len(log) and s.steps == s.training * learner.config.steps_per_frame
    assert s.publishes >= 1 and bool(learner.snapshot().z_initialised)


@pytest.mark.slow
def test_a_prediction_never_mixes_two_models(encoder) -> None:
    a = fresh_model(encoder, seed=1, z=True)
    b = frozen_copy(a)
    with torch.no_grad():
        for p in b.decoder.parameters():
            p.add_(0.05 * torch.randn_like(p))
        b.z.mul_(-1.0)
    pred = OnlinePredictor(a)
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ref_a = OnlinePredictor(a)(img).score
    ref_b = OnlinePredictor(b)(img).score
    assert not np.allclose(ref_a, ref_b)
    stop = threading.Event()

    def swapper() -> None:
        while not stop.is_set():
            pred.swap(b)
            pred.swap(a)

    t = threading.Thread(target=swapper)
    t.start()
    try:
        outs = [pred(img).score for _ in range(30)]
    finally:
        stop.set()
        t.join()
    assert pred.version > 10
    for s in outs:
        assert np.array_equal(s, ref_a) or np.array_equal(s, ref_b)


@pytest.mark.slow
def test_training_never_changes_a_published_model(tiny_forest_log, encoder) -> None:
    log = Log.open(tiny_forest_log)
    learner = learner_for(log, fresh_model(encoder), holdout_every=0, publish_every=1)
    replay_into(learner, tiny_forest_log)
    snap = learner.snapshot()
    before = {k: v.clone() for k, v in snap.trainable_state_dict().items()}
    learner.stats.steps_owed = 3
    assert learner.work() == 3
    assert learner.snapshot() is not snap  # a new model was swapped in ...
    for k, v in snap.trainable_state_dict().items():  # ... and the old one is untouched
        assert torch.equal(v, before[k]), k


@pytest.mark.parametrize(
    ("unit", "horizon", "want"),
    [
        ("samples", 5, [True, True, False, False]),  # 6, 5, 4, 0 samples after the stamp
        ("seconds", 0.45, [True, True, False, False]),
        ("metres", 3.5, [True, True, False, False]),  # 5, 4, 3, 0 m after the next sample
    ],
)
def test_horizon_complete_in_each_unit(unit, horizon, want) -> None:
    times = np.arange(7) * 0.1  # 0.0 .. 0.6 s, one metre apart
    poses = np.stack([_pose(float(i)) for i in range(7)])
    labels = LabelConfig(footprint=FootprintConfig(horizon=horizon, horizon_unit=unit))
    stamps = np.array([0.0, 0.15, 0.25, 0.6])
    assert horizon_complete(times, poses, stamps, labels).tolist() == want


def test_ring_reservoir_stays_under_its_byte_cap() -> None:
    store: RingReservoir[bytes] = RingReservoir(8, 16, 1000, len, np.random.default_rng(0))
    for i in range(5000):
        store.push(bytes(40 + i % 30))
        assert store.nbytes <= 1000
        assert store.nbytes == sum(len(x) for x in store)
    assert len(store.ring) == 8 and 0 < len(store.reservoir) <= 16
    assert store.dropped == 5000 - len(store)


def test_reservoir_keeps_a_uniform_sample_of_the_older_stream() -> None:
    seen = []
    for seed in range(200):
        store: RingReservoir[int] = RingReservoir(
            2, 4, 10**9, lambda x: 1, np.random.default_rng(seed)
        )
        for i in range(102):
            store.push(i)
        seen += store.reservoir
    # 100 items left the ring, 4 of them are kept: each early and late half equally often.
    early = sum(1 for x in seen if x < 50)
    assert 0.4 < early / len(seen) < 0.6


def test_learner_memory_stays_under_its_cap_on_a_long_stream(tiny_forest_log, encoder) -> None:
    log = Log.open(tiny_forest_log)
    learner = learner_for(log, fresh_model(encoder), frame_memory_mb=0.2)
    src = log_source(tiny_forest_log)
    frames = list(src.frames())
    cap = 0.2 * (1 << 20)
    for k in range(600):  # no pose ever completes a horizon: every frame waits
        f = frames[k % len(frames)]
        learner.add_frame(ImageFrame(k * 0.1, f.image, f.camera, f.depth))
        assert learner.frames.nbytes <= cap
    assert learner.stats.kept == 600 and learner.stats.frames_evicted >= 590


def _pose(x: float) -> np.ndarray:
    return make_se3(np.eye(3), [x, 0.0, 0.0])


@pytest.mark.slow
def test_stop_and_reverse_pause_learning_and_forward_resumes(tiny_forest_log, encoder) -> None:
    log = Log.open(tiny_forest_log)
    learner = learner_for(log, fresh_model(encoder), holdout_every=0, vanish_frames=3)
    src = log_source(tiny_forest_log)
    frames = list(src.frames())
    rate, fps = 50, 10

    # 0-4 s stopped, 4-8 s reversing at 1 m/s, then forward at 3 m/s.
    def x_at(t: float) -> float:
        if t < 4:
            return 0.0
        if t < 8:
            return -(t - 4)
        return -4.0 + 3.0 * (t - 8)

    n_poses = 22 * rate
    steps_when_paused = None
    resumed = False
    for k in range(n_poses):
        t = k / rate
        learner.add_pose(PoseSample(t, _pose(x_at(t))))
        if k % (rate // fps) == 0 and t < 16:
            f = frames[(k // (rate // fps)) % len(frames)]
            learner.add_frame(ImageFrame(t, f.image, f.camera, f.depth))
        learner.work()
        if t > 8 and learner.stats.labelled and not learner.stats.paused_reason:
            resumed = True
        if t == 7.0:
            s = learner.stats
            assert "stopped or reversing" in s.paused_reason
            assert s.labelled == 0 and s.pauses == 1
            steps_when_paused = s.steps
    s = learner.stats
    assert steps_when_paused == 0
    assert s.label_skipped.get("few_positives", 0) >= 3
    # Driving forward again gives labels: learning resumed and took steps.
    assert resumed and s.labelled > 0 and s.steps > 0


@pytest.mark.slow
def test_non_finite_weights_stop_learning_and_keep_the_served_model(
    tiny_forest_log, encoder
) -> None:
    log = Log.open(tiny_forest_log)
    learner = learner_for(log, fresh_model(encoder), holdout_every=0, publish_every=1)
    replay_into(learner, tiny_forest_log)
    served = learner.snapshot()
    publishes = learner.stats.publishes
    with torch.no_grad():
        next(learner.model.decoder.parameters()).fill_(float("nan"))
    learner.stats.steps_owed = 5
    learner.work()
    s = learner.stats
    assert s.stopped and ("not finite" in s.stop_reason or "loss is nan" in s.stop_reason)
    assert s.publishes == publishes and learner.snapshot() is served
    assert learner.work() == 0  # stopped for good
    img = log.load_image(0)
    assert np.isfinite(learner.predictor(img).cost).all()


@pytest.mark.slow
def test_a_candidate_worse_than_the_start_on_held_back_frames_is_not_served(
    tiny_forest_log, encoder
) -> None:
    log = Log.open(tiny_forest_log)
    start = fresh_model(encoder, z=True)
    learner = learner_for(log, start, holdout_every=2, publish_every=1000)
    replay_into(learner, tiny_forest_log)
    assert len(learner.holdout) > 0 and learner.snapshot() is learner.start_model
    for it in learner.holdout:  # pretend the starting model was far better on them
        it.start_loss = -1e6
    assert learner.publish() is False
    assert learner.stats.refused == 1 and learner.snapshot() is learner.start_model
    for it in learner.holdout:  # and now far worse: the trained model is swapped in
        it.start_loss = 1e6
    assert learner.publish() is True and learner.snapshot() is not learner.start_model


@pytest.mark.slow
def test_without_held_back_frames_a_trained_start_is_replaced_unchecked(
    tiny_forest_log, encoder
) -> None:
    # holdout_every=0 is the user's choice to skip the degradation check: candidates are
    # published as they come even when the learner started from a trained model.
    log = Log.open(tiny_forest_log)
    learner = learner_for(log, fresh_model(encoder, z=True), holdout_every=0, publish_every=1)
    replay_into(learner, tiny_forest_log)
    assert len(learner.holdout) == 0 and learner.stats.publishes > 0
    assert learner.snapshot() is not learner.start_model


def test_realtime_pacer_sleeps_to_the_stamps_and_says_when_late() -> None:
    now = [100.0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    pacer = RealTimePacer(late_s=0.05, clock=lambda: now[0], sleep=sleep)
    assert pacer(5.0) is False  # the first event sets the origin
    assert pacer(5.5) is False and slept == [pytest.approx(0.5)]
    now[0] += 1.0  # the loop spent a second on something
    assert pacer(6.0) is True  # 0.5 s behind
    assert pacer(7.0) is False and slept[-1] == pytest.approx(0.5)


@pytest.mark.slow
def test_replay_learn_writes_a_loadable_checkpoint(tmp_path, tiny_forest_log, encoder) -> None:
    pytest.importorskip("rosbags")
    from vstrong.inference import Predictor

    run = tmp_path / "run"
    save_model(fresh_model(encoder, z=True), run)
    out = tmp_path / "bag"
    cmd = [sys.executable, "-m", "vstrong.cli.main", "replay", "--source", str(tiny_forest_log)]
    cmd += ["--run", str(run), "--out", str(out), "--learn", "--learn-sync", "--quiet"]
    cmd += ["--checkpoint-every", "0.5"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "learning:" in r.stdout
    model_dir = tmp_path / "bag-model"
    assert (model_dir / "online_stats.json").is_file()
    p = Predictor.from_checkpoint(model_dir)
    cost = p(log_source(tiny_forest_log).frames().__next__().image).cost
    assert cost.shape == (72, 96) and np.isfinite(cost).all()


@pytest.mark.parametrize(
    ("flags", "names"),
    [
        (["--lr", "0"], ["--lr", "positive"]),
        (["--lr", "nan"], ["--lr"]),
        (["--checkpoint-every", "0"], ["--checkpoint-every"]),
        (["--steps-per-frame", "0"], ["--steps-per-frame"]),
        (["--max-rate", "-1"], ["--max-rate"]),
    ],
)
@pytest.mark.slow
def test_replay_learn_bad_flags_are_one_line(tmp_path, tiny_forest_log, flags, names) -> None:
    out = tmp_path / "bag"
    args = ["replay", "--source", tiny_forest_log, "--run", tmp_path / "missing-run"]
    r = run_vstrong([*args, "--out", out, "--learn", *flags])
    assert_one_line_error(r, *names)
    assert not out.exists()


# ---- hostile input and failures --------------------------------------------------------------


def test_a_model_without_z_serves_unknown_not_cost_half(encoder) -> None:
    # Learning from nothing: until the first learned model is swapped in, z was never
    # set and every pixel would score alike (cost 0.5, published as a known 50).
    model = fresh_model(encoder, z=False)
    pred = OnlinePredictor(model)
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    p = pred(img)
    assert p.cost.shape == (48, 64) and np.isnan(p.cost).all() and p.no_model
    assert [q.cost.shape for q in pred([img, img[:24]])] == [(48, 64), (24, 64)]
    rt = Runtime(pred, down_camera(), small_config(), backend="numpy")
    rt.add_pose(PoseSample(0.0, np.eye(4)))
    out = rt.process(ImageFrame(0.0, img, camera()))
    assert out is not None and (out.occupancy == -1).all()
    assert rt.stats.unknown_frames == 1 and rt.stats.nonfinite_pixels == 0
    # Once a model with z is swapped in, it predicts.
    pred.swap(fresh_model(encoder, z=True))
    assert np.isfinite(pred(img).cost).all()


def test_frames_not_matching_their_camera_are_not_stored(encoder) -> None:
    learner = OnlineLearner(fresh_model(encoder), down_camera(), OnlineConfig(mode="sync"))
    cam = camera()  # 64 x 48
    learner.add_frame(ImageFrame(0.0, np.zeros((24, 32, 3), np.uint8), cam))  # other size
    learner.add_frame(ImageFrame(0.1, np.zeros((0, 0, 3), np.uint8), cam))  # empty
    learner.add_frame(ImageFrame(0.2, np.zeros((48, 64, 3), np.uint8), cam))
    s = learner.stats
    assert (s.frames_in, s.bad_frames, s.kept, len(learner.frames)) == (3, 2, 1, 1)
    assert "2 not matching their camera info" in s.lines()[0]


def stored_frame(t: float) -> StoredFrame:
    cam = camera()
    return StoredFrame(0, t, np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), cam)


def _failing_learner(encoder, mode: str, log: list[str]) -> OnlineLearner:
    """A learner with one ready frame whose labelling raises."""
    learner = OnlineLearner(
        fresh_model(encoder),
        down_camera(),
        OnlineConfig(mode=mode),
        log=lambda reason, message: log.append(message),
    )

    def boom(frame: object) -> None:
        raise RuntimeError("shapes (24, 32) and\n(36, 48) differ")

    learner._label = boom  # type: ignore[method-assign]
    learner._ready.append(stored_frame(0.0))
    return learner


def test_a_failing_learner_thread_stops_learning_and_says_why(encoder, monkeypatch) -> None:
    hooked: list[object] = []
    monkeypatch.setattr(threading, "excepthook", hooked.append)
    log: list[str] = []
    learner = _failing_learner(encoder, "thread", log)
    learner.start()
    try:
        for _ in range(400):
            if learner.stats.stopped:
                break
            threading.Event().wait(0.025)
    finally:
        learner.close()
    s = learner.stats
    assert not hooked  # the thread did not die with a traceback
    assert s.stopped and "RuntimeError" in s.stop_reason and "(36, 48) differ" in s.stop_reason
    assert len(log) == 1 and log[0].startswith("learning stopped: the learner failed")
    assert "\n" not in log[0]
    assert any(line.startswith("learning stopped: the learner failed") for line in s.lines())
    assert learner.stats.as_dict()["stopped"] is True
    learner.add_frame(ImageFrame(1.0, np.zeros((48, 64, 3), np.uint8), camera()))
    assert learner.stats.kept == 0  # stopped for good


def test_a_failing_sync_learner_stops_learning_instead_of_raising(encoder, caplog) -> None:
    log: list[str] = []
    learner = _failing_learner(encoder, "sync", log)
    assert learner.work() == 0
    assert learner.stats.stopped and len(log) == 1
    # Without a log, the stop still reaches the runtime's logger (one line on stderr).
    learner = _failing_learner(encoder, "sync", log)
    learner.log = None
    with caplog.at_level("WARNING", logger="vstrong.runtime"):
        learner.work()
    assert [r.getMessage()[:36] for r in caplog.records] == ["learning stopped: the learner failed"]


def test_realtime_pacer_does_not_sleep_through_a_jump_of_the_stamps() -> None:
    now = [0.0]
    slept: list[float] = []
    warned: list[str] = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    pacer = RealTimePacer(clock=lambda: now[0], sleep=sleep, max_gap_s=5.0, warn=warned.append)
    for t in (50.0, 50.5, 51.0):  # odometry
        pacer(t)
    for t in (2.1e9 + 50.0, 2.1e9 + 50.1):  # the camera, by another clock
        pacer(t)
    assert max(slept) <= 5.0 and sum(slept) == pytest.approx(1.1)
    assert len(warned) == 1 and "jump" in warned[0] and pacer.jumps == 1
    assert pacer.skipped_s == pytest.approx(2.1e9 - 1.0)

"""``synthesize``: generate a world, drive it, render every frame and write a driving log."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import interpolate_poses
from vstrong.logs import DepthSpec, LogMeta, LogWriter, VehicleGeometry
from vstrong.logs.format import SINGLE_CAMERA_NAME, rig_camera
from vstrong.logs.imageio import encode_png
from vstrong.logs.writer import check_output
from vstrong.sim import kernels, textures
from vstrong.sim.biome import BiomeError, BiomeSpec, load_biome
from vstrong.sim.classes import SIM_ONTOLOGY
from vstrong.sim.drive import vehicle_poses
from vstrong.sim.randomise import (
    Randomisation,
    camera_look,
    camera_response,
    frame_rng,
    randomise_biome,
    segment_of,
)
from vstrong.sim.raster import Backend, numba_available
from vstrong.sim.render import Renderer, camera_mount, default_intrinsics
from vstrong.sim.rig import (
    DECK_HEIGHT,
    CameraMount,
    body_parts,
    camera_pose,
    inside_body,
    is_rig_file,
    parse_cameras,
    resolved,
)
from vstrong.sim.world import World, generate_world
from vstrong.utils.atomic import atomic_write_bytes, output_lock
from vstrong.utils.errors import ConfigError

DEPTH_SCALE = 0.002  # png16 depth: 2 mm steps, 131 m range (view distances are <= 120 m)
PREVIEW_FILE = "preview.png"
MAX_DRIVE_M = 2000.0  # world memory grows with the drive's extent


@dataclass(frozen=True)
class SimConfig:
    """A synthetic driving log: which world, how it is driven and how it is sensed."""

    biome: str = "forest-trail"
    """Built-in biome name (forest-trail, desert, grass-hills; forest-novel and
    forest-hazards: the forest trail with obstacle kinds forest-trail never shows, beside
    the trail or on it) or path of a YAML spec."""
    frames: int = 100
    """Number of camera frames."""
    seed: int = 0
    """World and sensor-noise seed; the same config gives a byte-identical log."""
    width: int = 320
    """Image width, pixels."""
    height: int = 240
    """Image height, pixels."""
    hfov_deg: float = 80.0
    """Horizontal field of view, degrees."""
    frame_rate: float = 10.0
    """Camera frames per second."""
    pose_rate: float = 50.0
    """Vehicle poses per second (>= frame_rate)."""
    speed: float = 3.0
    """Driving speed, m/s."""
    future_s: float = 6.0
    """Seconds of poses after the last frame (footprint labels look this far ahead)."""
    camera_x: float = 2.0
    """Camera position ahead of the rear axle, metres."""
    camera_height: float = 1.8
    """Camera height above the ground, metres."""
    camera_pitch_deg: float = 12.0
    """Downward pitch of the camera, degrees."""
    ego_hood: bool = True
    """Render the own vehicle at the bottom of the image (and write its ego mask): the
    bonnet for ``front``, the whole body (bonnet, deck, walls) for a rig's cameras."""
    cameras: str = "front"
    """The camera rig: ``front`` (one camera: a one-camera log), a preset (``ring4``:
    front, left, right, rear; ``ring6``: front, front_left, front_right, rear_left,
    rear_right, rear), a comma list of those names, or the path of a rig YAML file (a
    list of cameras with name, x, y, z, yaw_deg, pitch_deg and optionally width, height,
    hfov_deg; see docs/biomes.md). The front camera is camera_x / camera_height /
    camera_pitch_deg; a rig writes a rig log (format version 2), every camera rendered
    at every frame time."""
    depth_noise_px: float = 0.0
    """Stereo disparity noise (std, pixels); depth noise grows as depth^2. 0 = exact depth."""
    stereo_baseline: float = 0.25
    """Baseline of the simulated stereo pair, metres (scales the depth noise)."""
    depth_dropout: float = 0.0
    """Fraction of pixels with no depth (NaN), in blobs and at occlusion edges."""
    image_noise: float = 2.0
    """Sensor noise of the RGB image (std, 8-bit levels)."""
    bev_resolution: float = 0.25
    """Cell size of the ground-truth BEV map, metres."""
    backend: Backend = "auto"
    """Renderer: numba kernels or numpy (identical results); auto: numba, shading with
    numpy until the kernels have loaded."""
    preview_frames: int = 4
    """Frames shown in the preview contact sheet (preview.png)."""
    image_format: Literal["png", "jpg"] = "png"
    """RGB file format: png (lossless) or jpg (quality 95: smaller, faster to write)."""
    workers: int = 2
    """Render threads (the output does not depend on it)."""
    randomisation: Randomisation = field(default_factory=Randomisation)
    """Domain randomisation of the world's look and the camera (seeded by ``seed``; see
    docs/biomes.md); off by default, ``--randomisation.enabled`` turns it on."""

    def check(self) -> None:
        """Raise :class:`ConfigError` (a ValueError) naming the field of an out-of-range
        value."""
        if self.frames <= 0:
            raise ConfigError(f"frames must be positive, got {self.frames}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.width < 16 or self.height < 16 or self.width > 4096 or self.height > 4096:
            raise ConfigError(
                f"image size must be 16..4096 pixels a side, got {self.width}x{self.height}"
            )
        if not 10 <= self.hfov_deg <= 150:
            raise ConfigError(f"hfov_deg must be in 10..150, got {self.hfov_deg}")
        if not self.frame_rate > 0:
            raise ConfigError(f"frame_rate must be positive, got {self.frame_rate}")
        if not self.pose_rate >= self.frame_rate:
            raise ConfigError(
                f"pose_rate ({self.pose_rate}) must be >= frame_rate ({self.frame_rate})"
            )
        if not 0.2 <= self.speed <= 20:
            raise ConfigError(f"speed must be in 0.2..20 m/s, got {self.speed}")
        if not self.future_s >= 0:
            raise ConfigError(f"future_s must be >= 0, got {self.future_s}")
        if not 1.0 <= self.camera_height <= 4.0:
            raise ConfigError(f"camera_height must be in 1..4 m, got {self.camera_height}")
        if not -10 <= self.camera_pitch_deg <= 60:
            raise ConfigError(f"camera_pitch_deg must be in -10..60, got {self.camera_pitch_deg}")
        if self.depth_noise_px < 0 or self.stereo_baseline <= 0:
            raise ConfigError("depth_noise_px must be >= 0 and stereo_baseline > 0")
        if not 0 <= self.depth_dropout < 1:
            raise ConfigError(f"depth_dropout must be in [0, 1), got {self.depth_dropout}")
        if self.image_noise < 0:
            raise ConfigError(f"image_noise must be >= 0, got {self.image_noise}")
        if not 0.05 <= self.bev_resolution <= 2.0:
            raise ConfigError(f"bev_resolution must be in 0.05..2 m, got {self.bev_resolution}")
        if self.backend not in ("auto", "numba", "numpy"):
            raise ConfigError(f"backend must be auto, numba or numpy, got {self.backend!r}")
        if self.backend == "numba" and not numba_available():
            raise ConfigError("backend is numba but numba is not installed (use auto or numpy)")
        if self.image_format not in ("png", "jpg"):
            raise ConfigError(f"image_format must be png or jpg, got {self.image_format!r}")
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.preview_frames < 0:
            raise ConfigError(f"preview_frames must be >= 0, got {self.preview_frames}")
        self.randomisation.check()
        if self.is_rig:  # a one-camera log's camera is checked as it always was
            self.rig()
        drive = self.speed * (self.duration + self.future_s)
        if drive > MAX_DRIVE_M:
            raise ConfigError(
                f"the drive would be {drive:.0f} m (speed x (duration + future_s)); one world "
                f"holds at most {MAX_DRIVE_M:.0f} m: use fewer frames, a lower frame_rate "
                "or several logs with different seeds"
            )

    @property
    def is_rig(self) -> bool:
        """Whether the log is a rig log (any ``cameras`` but the one-camera ``front``)."""
        return self.cameras.strip() != "front"

    def rig(self) -> tuple[CameraMount, ...]:
        """Every camera's mount, image size and field of view filled in (raises
        :class:`ConfigError` naming the problem)."""
        try:
            front = CameraMount("front", self.camera_x, 0.0, self.camera_height, 0.0,
                                self.camera_pitch_deg)  # fmt: skip
        except ValueError as e:
            raise ConfigError(f"camera_x / camera_height / camera_pitch_deg: {e}") from None
        vehicle = VehicleGeometry()
        try:
            mounts = parse_cameras(self.cameras, front, vehicle)
        except ValueError as e:  # a CameraMount's own checks
            raise e if isinstance(e, ConfigError) else ConfigError(f"cameras: {e}") from e
        where = self.cameras.strip() if is_rig_file(self.cameras.strip()) else "cameras"
        for m in mounts:
            if self.is_rig and inside_body(m, vehicle):
                raise ConfigError(
                    f"{where}: camera {m.name!r} at z={m.z} m sits inside the vehicle body "
                    f"(its top is {DECK_HEIGHT} m high): mount it higher or outside the body"
                )
        return tuple(resolved(m, self.width, self.height, self.hfov_deg) for m in mounts)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.frames - 1) / self.frame_rate


@dataclass
class Simulation:
    """A generated world with its drive, ready to render (what :func:`synthesize` writes)."""

    config: SimConfig
    spec: BiomeSpec
    world: World
    renderer: Renderer
    vehicle: VehicleGeometry
    pose_times: NDArray[np.float64]
    poses: NDArray[np.float64]
    """(N, 4, 4) T_world_vehicle at pose_times."""
    frame_times: NDArray[np.float64]
    views: tuple[tuple[str, Renderer], ...] = ()
    """A rig's cameras in order, (name, renderer); empty for a one-camera log, whose one
    camera is ``renderer`` (a rig's ``renderer`` is its first camera's)."""

    @property
    def cameras(self) -> tuple[tuple[str, Renderer], ...]:
        """Every camera, (name, renderer), in order (a one-camera log's is called
        :data:`~vstrong.logs.format.SINGLE_CAMERA_NAME`)."""
        return self.views or ((SINGLE_CAMERA_NAME, self.renderer),)

    def frame_pose(self, i: int) -> NDArray[np.float64]:
        """T_world_vehicle of frame i, interpolated exactly as a log reader does."""
        return interpolate_poses(self.pose_times, self.poses, self.frame_times[i])


def _prepare_in_background(spec: BiomeSpec, backend: Backend) -> None:
    """Make the textures of ``spec`` and load the numba kernels on background threads.

    Both are needed before the first frame and neither depends on the world, so they run
    while the world is generated: texture making (FFTs, image decoding, array arithmetic)
    mostly without the GIL, on the second core. Whatever is not ready when the renderer
    needs it is waited for (or made) there; nothing here changes any output."""
    mats = [g.material for g in spec.ground] + [o.material for o in spec.objects]
    mats += [o.trunk for o in spec.objects if o.trunk is not None]
    if spec.trail.present and spec.trail.layer is not None:
        mats.append(spec.trail.layer.material)
    names = list(dict.fromkeys([m.texture for m in mats] + ["smooth", "dirt"]))

    def run() -> None:
        try:
            for name in names:
                textures.texture_pyramid(name)
        except Exception:  # the renderer's own call raises it
            pass

    if backend != "numpy":
        kernels.ready(start=True)  # their own thread: the first frame waits for them
    threading.Thread(target=run, name="vstrong-textures", daemon=True).start()


def build_simulation(config: SimConfig) -> Simulation:
    """Load the biome, generate the world and the drive (no rendering yet)."""
    config.check()
    spec = randomise_biome(load_biome(config.biome), config.seed, config.randomisation)
    _prepare_in_background(spec, config.backend)
    vehicle = VehicleGeometry()
    frame_times = np.arange(config.frames) / config.frame_rate
    t_end = config.duration + config.future_s
    n_poses = int(np.floor(t_end * config.pose_rate + 1e-9)) + 1
    pose_times = np.arange(n_poses) / config.pose_rate
    if pose_times[-1] < frame_times[-1]:
        pose_times = np.append(pose_times, frame_times[-1])
    path_length = config.speed * pose_times[-1] + vehicle.wheelbase + 2.0
    try:
        world = generate_world(spec, config.seed, path_length, vehicle, config.bev_resolution)
    except RuntimeError as e:
        # Only the spec and seed decide whether a drivable route exists, so this is the
        # user's input, reported like any other bad biome value.
        raise BiomeError(
            spec.source or f"biome {spec.name}",
            "",
            f"cannot generate a drivable world with seed {config.seed}: {e} "
            "(try another seed, fewer obstacles or a shorter drive)",
        ) from e
    poses = vehicle_poses(
        world.path,
        pose_times,
        config.speed,
        world.terrain.height,
        vehicle.wheelbase,
        vehicle.track_width,
    )
    renderer, views = _renderers(config, world, vehicle)
    return Simulation(config, spec, world, renderer, vehicle, pose_times, poses, frame_times, views)


def _renderers(
    config: SimConfig, world: World, vehicle: VehicleGeometry
) -> tuple[Renderer, tuple[tuple[str, Renderer], ...]]:
    """The renderer of the one camera of ``front`` (no views), or of a rig's first camera
    and every camera's (name, renderer), sharing one world and the body geometry."""
    tint = config.randomisation.patch_tint if config.randomisation.enabled else 0.0
    if not config.is_rig:
        camera = default_intrinsics(config.width, config.height, config.hfov_deg)
        T_vc = camera_mount(config.camera_x, config.camera_height, config.camera_pitch_deg)
        renderer = Renderer(
            world, camera, T_vc, vehicle, ego_hood=config.ego_hood, backend=config.backend,
            image_noise=config.image_noise, noise_seed=config.seed, patch_tint=tint,
        )  # fmt: skip
        return renderer, ()
    # The bonnet starts where a one-camera log's does (behind the front camera), whatever
    # cameras the rig has: the body is the vehicle's, not a camera's.
    parts = body_parts(vehicle, config.camera_x - 0.1) if config.ego_hood else ()
    views: list[tuple[str, Renderer]] = []
    for k, m in enumerate(config.rig()):
        assert m.width is not None and m.height is not None and m.hfov_deg is not None
        camera = default_intrinsics(m.width, m.height, m.hfov_deg)
        T_vc = camera_pose(m.x, m.y, m.z, m.yaw_deg, m.pitch_deg)
        if views:
            views.append((m.name, views[0][1].for_camera(camera, T_vc, parts, k)))
            continue
        first = Renderer(
            world, camera, T_vc, vehicle, ego_hood=config.ego_hood, backend=config.backend,
            image_noise=config.image_noise, noise_seed=config.seed, patch_tint=tint,
            ego_parts=parts,
        )  # fmt: skip
        views.append((m.name, first))
    return views[0][1], tuple(views)


def stereo_depth(
    depth: NDArray[np.float32],
    rng: np.random.Generator,
    fx: float,
    baseline: float,
    noise_px: float,
    dropout: float,
) -> NDArray[np.float32]:
    """Stereo-like depth (H, W): disparity noise (depth error ~ z^2 / (fx b) * noise_px) and
    NaN dropouts in blobs and at occlusion edges. Returns a copy; NaN stays NaN."""
    d = depth.astype(np.float64)
    # Occlusion edges come from the true geometry, before noise makes every pixel jumpy.
    jump = np.zeros(d.shape, bool)
    with np.errstate(invalid="ignore"):
        jump[:, 1:] = (d[:, 1:] - d[:, :-1]) > 0.15 * d[:, :-1]
    if noise_px > 0:
        d = d + d * d / (fx * baseline) * noise_px * rng.standard_normal(d.shape)
        d[d <= 0] = np.nan
    if dropout > 0:
        H, W = d.shape
        coarse = rng.uniform(size=(max(H // 12, 2), max(W // 12, 2))).astype(np.float32)
        blobs = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
        holes = blobs > np.quantile(blobs, 1.0 - 0.8 * dropout)
        # Left-occlusion shadow of a stereo pair: pixels right of a near-to-far jump.
        jump = cv2.dilate(jump.astype(np.uint8), np.ones((1, 5), np.uint8), anchor=(0, 0)) > 0
        speckle = rng.uniform(size=d.shape) < 0.2 * dropout
        d[holes | jump | speckle] = np.nan
    return d.astype(np.float32)


def _preview(
    frames: list[tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.uint8]]], max_depth: float
) -> NDArray[np.uint8]:
    """Contact sheet: one row per image, RGB | depth (turbo colour map) | labels."""
    pal = SIM_ONTOLOGY.palette()
    rows = []
    for rgb, depth, label in frames:
        with np.errstate(invalid="ignore"):
            q = np.clip(np.nan_to_num(depth / max_depth, nan=1.0) * 255, 0, 255).astype(np.uint8)
        dcol = cv2.applyColorMap(q, cv2.COLORMAP_TURBO)[..., ::-1].copy()
        dcol[~np.isfinite(depth)] = 0
        sep = np.full((rgb.shape[0], 4, 3), 255, np.uint8)
        rows.append(np.concatenate([rgb, sep, dcol, sep, pal[label]], axis=1))
    # A rig's cameras may have images of different sizes: rows are padded white.
    width = max(r.shape[1] for r in rows)
    sheet = []
    for r in rows:
        sheet.append(np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255))
        sheet.append(np.full((4, width, 3), 255, np.uint8))
    return np.concatenate(sheet[:-1], axis=0)


def synthesize(
    config: SimConfig, out: str | os.PathLike[str], overwrite: bool = False, progress: bool = True
) -> Path:
    """Generate a synthetic driving log folder at ``out`` and return its path.

    The log holds RGB, depth (png16, 2 mm) and label images for every frame, poses at
    ``pose_rate`` covering the frames plus ``future_s``, the ego mask (with the hood),
    the ground-truth BEV map and ``preview.png``. The same config gives identical bytes.

    Raises:
        ConfigError (a ValueError): bad config values. BiomeError (a ValueError): unknown or
        bad biome. OutputExistsError (a FileExistsError): ``out`` exists and ``overwrite``
        is False, or it is not a vstrong log. OutputBusyError: another process is writing
        ``out``. All are UserErrors, checked before the world is built.
    """
    out = Path(out)
    config.check()
    check_output(out, overwrite)
    # Held from here, not only while writing, so a second run into the same folder stops
    # at once instead of after building its world.
    with output_lock(out):
        return write_log(build_simulation(config), out, overwrite=overwrite, progress=progress)


def _meta(sim: Simulation) -> LogMeta:
    """log.yaml of a simulated log."""
    config = sim.config
    # Execution settings that cannot change the output are left out, so a log is
    # byte-identical whichever backend or thread count wrote it; so is the camera setting
    # of a one-camera log, so it stays the log it was before rigs existed.
    drop = ("backend", "workers") if config.is_rig else ("backend", "workers", "cameras")
    source: dict[str, object] = {
        "simulator": "vstrong.sim",
        "biome": sim.spec.name,
        "biome_source": sim.spec.source,
        "config": {k: v for k, v in asdict(config).items() if k not in drop},
        "objects": len(sim.world.objects.centre),
    }
    cameras = ()
    if sim.views:
        source["rig"] = [asdict(m) for m in config.rig()]
        cameras = tuple(rig_camera(n, r.camera, r.T_vehicle_camera) for n, r in sim.views)
    return LogMeta(
        camera=sim.renderer.camera,
        T_vehicle_camera=sim.renderer.T_vehicle_camera,
        ontology=SIM_ONTOLOGY,
        vehicle=sim.vehicle,
        depth=DepthSpec("png16", DEPTH_SCALE),
        name=f"sim-{sim.spec.name}-seed{config.seed}",
        source=source,
        cameras=cameras,
        camera_name=sim.cameras[0][0],
    )


_FrameData = tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.uint8]]


def _frame_renderer(sim: Simulation) -> Callable[[int, int], _FrameData]:
    """A function from (frame position, camera position) to that image's (H, W, 3) RGB,
    (H, W) depth and (H, W) label.

    Each image's randomness comes from its own seed, so images can render in any order
    and on any thread. The texture caches are built first, before threads share them.
    Every camera sees the frame's look and camera response (one world, one exposure);
    sensor and depth noise are the camera's own.
    """
    config = sim.config
    # The sky and ground-edge textures too.
    for name in {m.texture for m in sim.renderer.materials} | {"smooth", "dirt"}:
        textures.texture_pyramid(name)
    rand = config.randomisation
    base_spec = load_biome(config.biome) if rand.enabled else sim.spec
    renderers = [r for _, r in sim.cameras]

    def frame(i: int, k: int) -> _FrameData:
        renderer = renderers[k]
        seg = segment_of(i, rand)
        look = (
            renderer.look(randomise_biome(base_spec, config.seed, rand, seg))
            if rand.enabled and seg > 0
            else None
        )
        r = renderer.render(sim.frame_pose(i), frame_seed=config.seed * 1_000_003 + i, look=look)
        rgb = camera_response(
            r.rgb, camera_look(config.seed, rand, seg), frame_rng(config.seed, i), rand
        )
        depth = r.depth
        if config.depth_noise_px > 0 or config.depth_dropout > 0:
            key = [config.seed, 0xD3, i] + ([k] if k else [])
            depth = stereo_depth(
                depth,
                np.random.default_rng(np.random.SeedSequence(key)),
                renderer.camera.fx,
                config.stereo_baseline,
                config.depth_noise_px,
                config.depth_dropout,
            )
        return rgb, depth, r.label

    return frame


def write_log(
    sim: Simulation, out: str | os.PathLike[str], overwrite: bool = False, progress: bool = True
) -> Path:
    """Render every frame of every camera of a built :class:`Simulation` and write the log
    (see :func:`synthesize`, which is ``write_log(build_simulation(config), out)``)."""
    from vstrong.utils.progress import progress as progress_bar

    out = Path(out)
    config = sim.config
    meta = _meta(sim)
    names = [n if sim.views else None for n, _ in sim.cameras]
    shown_idx = _preview_frames(config.preview_frames if not sim.views else
                                min(config.preview_frames, 2), config.frames)  # fmt: skip
    shown = []
    # Images (frame, camera) render on a small thread pool (numpy and the numba kernel
    # release the GIL) while this thread encodes and writes; results are consumed in
    # order, so the log does not depend on timing.
    frame = _frame_renderer(sim)
    jobs = [(i, k) for i in range(config.frames) for k in range(len(names))]
    workers = max(1, min(config.workers, len(jobs)))
    with (
        LogWriter(out, meta, overwrite=overwrite, image_format=config.image_format) as w,
        ThreadPoolExecutor(max_workers=workers) as pool,
    ):
        bar = progress_bar(
            total=config.frames, desc=f"synth {sim.spec.name}", unit="frame", enabled=progress
        )
        ahead = 2 * workers
        pending = {j: pool.submit(frame, *jobs[j]) for j in range(min(ahead, len(jobs)))}
        for j, (i, k) in enumerate(jobs):
            rgb, depth, label = pending.pop(j).result()
            if j + ahead < len(jobs):
                pending[j + ahead] = pool.submit(frame, *jobs[j + ahead])
            w.add_frame(float(sim.frame_times[i]), rgb, depth, label, camera=names[k])
            if i in shown_idx:
                shown.append((rgb, depth, label))
            if k == len(names) - 1:
                bar.update(1)
        bar.close()
        w.set_poses(sim.pose_times, sim.poses)
        if config.ego_hood:
            for name, (_, renderer) in zip(names, sim.cameras, strict=True):
                w.set_ego_mask(renderer.ego_mask(), camera=name)
        w.set_bev_map(sim.world.bev)
        if shown:
            atomic_write_bytes(
                w.folder / PREVIEW_FILE, encode_png(_preview(shown, sim.spec.view_distance))
            )
    return out


def _preview_frames(n: int, frames: int) -> set[int]:
    """Positions of the ``n`` frames of the preview, spread over the log (a rig shows
    every camera of each: one row per camera)."""
    n = min(n, frames)
    return set(np.linspace(0, frames - 1, n).round().astype(int).tolist()) if n else set()

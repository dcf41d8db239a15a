"""Domain randomisation: per-world and per-frame variation of how a synthetic world looks.

A model trained on one procedural world learns that world's exact colours, sky and camera;
real images differ in all of them at once (an overcast sky, mud puddles that mirror it,
bare winter trees, another camera's white balance and gamma). Randomising the look forces
the decoder onto what does transfer (texture, shape, the ground's extent) while the
geometry, the labels and the drive stay exactly as the biome and the seed make them.

A log is cut into segments of ``segment_frames`` frames and every segment gets a look of
its own, because one look per world gives a one-world training log a single, merely
different, domain instead of many. Everything is seeded from the log seed (and the
segment), so a config still gives byte-identical logs:

- :func:`randomise_biome` perturbs a :class:`BiomeSpec`: material colours (one shift for
  the segment plus one per material), dry / bare foliage, sky, clouds, light, haze, and
  puddles on the trail. Only appearance fields change, and the world generator draws no
  random numbers from them, so geometry, labels and the drive are the same with and
  without randomisation. The sun's direction is drawn once per world (the ground's
  shadows are baked from it).
- :func:`camera_response` changes each rendered frame like a different camera would:
  exposure, white balance, contrast, saturation, gamma (per segment, plus a small
  per-frame wobble, as auto-exposure does), blur, sensor noise and JPEG compression.
"""

from __future__ import annotations

import colorsys
import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.sim.biome import RGB, BiomeSpec, GroundLayer, LightingSpec, Material
from vstrong.utils.errors import ConfigError

FOLIAGE_KINDS = ("tree", "conifer", "bush", "joshua_tree", "cactus")
# Dry / bare vegetation: brown-grey twigs and dead leaves (dark, bright end of the mix).
_BARE_DARK = np.array([62.0, 54.0, 46.0])
_BARE_BRIGHT = np.array([150.0, 134.0, 114.0])


@dataclass(frozen=True)
class Randomisation:
    """How much the simulator varies a world's look (all 0 = the biome exactly as written).

    Amounts are standard deviations (or ranges) of the perturbation; ``enabled: false``
    turns everything off at once."""

    enabled: bool = False
    """Randomise at all (false, the default: render the biome spec as written, so the
    synthetic test worlds stay the biome's own; the demo recipe turns it on for its
    training log)."""
    segment_frames: int = 20
    """Consecutive frames that share one look (0: the whole log has one look)."""
    hue_deg: float = 12.0
    """Std of the hue shift, degrees: half of it shared by the whole world, the rest per
    material."""
    saturation: float = 0.3
    """Std of the log saturation factor (per world and per material)."""
    brightness: float = 0.2
    """Std of the log brightness factor (per world and per material)."""
    bare_foliage: float = 0.4
    """Probability that a vegetation kind (tree crowns, bushes, ...) is dry or leafless:
    its colours move towards brown-grey."""
    overcast: float = 0.5
    """Probability of an overcast world: grey-white sky, full cloud, weak sun, strong
    ambient light, faint shadows."""
    sun: float = 1.0
    """Strength of the sun / sky / haze randomisation on clear worlds (0 = as written)."""
    puddles: float = 0.3
    """Probability that a segment's trail has puddles (a trail only); their cover is then
    drawn from ``puddle_cover``."""
    puddle_cover: tuple[float, float] = (0.05, 0.3)
    """Range of the fraction of the trail under water when it has puddles."""
    overgrown: float = 0.3
    """Probability that a trail is partly overgrown with the base ground (grass); its
    cover is then drawn from 0.1..0.5."""
    two_track: float = 0.3
    """Probability that a trail is a two-track: wheel ruts (half-width 0.3..0.6 m) with
    the base ground between and beside them."""
    patch_tint: float = 0.15
    """Strength of the low-frequency colour variation over the ground (0 = none)."""
    exposure: float = 0.25
    """Std of the log exposure of the camera (per world; a sixth of it per frame)."""
    white_balance: float = 0.08
    """Std of the log gain of each colour channel (per world)."""
    contrast: float = 0.15
    """Std of the log contrast factor (per world)."""
    gamma: float = 0.15
    """Std of the log gamma (per world)."""
    blur: float = 0.3
    """Probability of a blurred frame (Gaussian, sigma 0.3..1.2 px)."""
    noise: float = 3.0
    """Maximum extra sensor noise per frame, 8-bit levels (drawn 0..noise)."""
    jpeg: float = 0.5
    """Probability of a JPEG-compressed frame (quality 40..90)."""

    def check(self) -> None:
        """Raise ConfigError (a ValueError) naming the key for out-of-range values."""
        if self.segment_frames < 0:
            raise ConfigError(
                f"randomisation.segment_frames must be >= 0, got {self.segment_frames}"
            )
        for name in (
            "bare_foliage",
            "overcast",
            "puddles",
            "overgrown",
            "two_track",
            "blur",
            "jpeg",
        ):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"randomisation.{name} is a probability (0..1), got {v}")
        for name in (
            "hue_deg",
            "saturation",
            "brightness",
            "sun",
            "patch_tint",
            "exposure",
            "white_balance",
            "contrast",
            "gamma",
            "noise",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"randomisation.{name} must be >= 0, got {getattr(self, name)}")
        lo, hi = self.puddle_cover
        if not 0.0 <= lo <= hi <= 0.8:
            raise ConfigError(
                f"randomisation.puddle_cover needs 0 <= min <= max <= 0.8, got {lo, hi}"
            )


OFF = Randomisation(enabled=False)


def segment_of(frame: int, cfg: Randomisation) -> int:
    """The look segment of a frame."""
    return frame // cfg.segment_frames if cfg.segment_frames > 0 else 0


def world_rng(seed: int) -> np.random.Generator:
    """The per-world stream (the sun's direction; independent of the world generator's)."""
    return np.random.default_rng(np.random.SeedSequence([seed, 0xD0A0]))


def look_rng(seed: int, segment: int) -> np.random.Generator:
    """The stream of one segment's look."""
    return np.random.default_rng(np.random.SeedSequence([seed, 0xD0A1, segment]))


def frame_rng(seed: int, frame: int) -> np.random.Generator:
    """The per-frame camera-response stream."""
    return np.random.default_rng(np.random.SeedSequence([seed, 0xD0A2, frame]))


def _hsv_shift(rgb: RGB, dh: float, sat: float, val: float) -> RGB:
    h, s, v = colorsys.rgb_to_hsv(*(c / 255.0 for c in rgb))
    r, g, b = colorsys.hsv_to_rgb((h + dh) % 1.0, min(s * sat, 1.0), min(v * val, 1.0))
    return (round(255 * r), round(255 * g), round(255 * b))


def _mix(rgb: RGB, target: NDArray[np.float64], t: float) -> RGB:
    out = np.clip(np.rint((1 - t) * np.asarray(rgb, float) + t * target), 0, 255)
    return (int(out[0]), int(out[1]), int(out[2]))


def _material(
    m: Material, rng: np.random.Generator, cfg: Randomisation, world: tuple[float, float, float]
) -> Material:
    dh = world[0] + rng.normal(0.0, 0.5 * cfg.hue_deg) / 360.0
    sat = world[1] * float(np.exp(rng.normal(0.0, 0.5 * cfg.saturation)))
    val = world[2] * float(np.exp(rng.normal(0.0, 0.5 * cfg.brightness)))
    return dataclasses.replace(
        m, color=_hsv_shift(m.color, dh, sat, val), color2=_hsv_shift(m.color2, dh, sat, val)
    )


def _bare(m: Material, rng: np.random.Generator) -> Material:
    t = float(rng.uniform(0.55, 0.95))
    tone = float(np.exp(rng.normal(0.0, 0.15)))
    return dataclasses.replace(
        m, color=_mix(m.color, _BARE_DARK * tone, t), color2=_mix(m.color2, _BARE_BRIGHT * tone, t)
    )


def _grey(v: float, blue: float) -> RGB:
    return (
        int(np.clip(v - 6 * blue, 0, 255)),
        int(np.clip(v, 0, 255)),
        int(np.clip(v + 10 * blue, 0, 255)),
    )


def _lighting(
    li: LightingSpec,
    rng: np.random.Generator,
    cfg: Randomisation,
    overcast: bool,
    sun_dir: tuple[float, float],
) -> LightingSpec:
    s = cfg.sun
    elevation, azimuth = sun_dir
    if overcast:
        v = float(rng.uniform(165, 235))
        blue = float(rng.uniform(0.0, 2.0))
        return dataclasses.replace(
            li,
            sun_elevation=elevation,
            sun_azimuth=azimuth,
            sun_intensity=float(li.sun_intensity * rng.uniform(0.15, 0.5)),
            ambient=float(min(2.0, li.ambient * rng.uniform(1.8, 3.5))),
            sky_zenith=_grey(v - rng.uniform(10, 50), blue + 1.5),
            sky_horizon=_grey(v, blue),
            clouds=float(rng.uniform(0.7, 1.0)),
            shadow_strength=float(li.shadow_strength * rng.uniform(0.0, 0.35)),
        )
    dh = rng.normal(0.0, 0.03 * s)
    return dataclasses.replace(
        li,
        sun_elevation=elevation,
        sun_azimuth=azimuth,
        sun_intensity=float(np.clip(li.sun_intensity * np.exp(rng.normal(0, 0.2 * s)), 0.2, 3.0)),
        ambient=float(np.clip(li.ambient * np.exp(rng.normal(0, 0.25 * s)), 0.05, 2.0)),
        sky_zenith=_hsv_shift(li.sky_zenith, dh, float(np.exp(rng.normal(0, 0.3 * s))), 1.0),
        sky_horizon=_hsv_shift(li.sky_horizon, dh, float(np.exp(rng.normal(0, 0.3 * s))), 1.0),
        clouds=float(np.clip(li.clouds + s * rng.uniform(-0.3, 0.5), 0.0, 1.0)),
        shadow_strength=float(np.clip(li.shadow_strength + s * rng.uniform(-0.3, 0.2), 0.0, 1.0)),
    )


def randomise_biome(spec: BiomeSpec, seed: int, cfg: Randomisation, segment: int = 0) -> BiomeSpec:
    """The spec with its look randomised for segment ``segment`` of the world of ``seed``
    (``spec`` itself if disabled). Segment 0 is also the look the world is generated with."""
    if not cfg.enabled:
        return spec
    wr = world_rng(seed)
    li = spec.lighting
    sun_dir = (
        float(np.clip(li.sun_elevation + cfg.sun * wr.uniform(-30, 30), 10.0, 85.0)),
        float((li.sun_azimuth + cfg.sun * wr.uniform(-180, 180)) % 360.0),
    )
    rng = look_rng(seed, segment)
    world = (
        rng.normal(0.0, 0.5 * cfg.hue_deg) / 360.0,
        float(np.exp(rng.normal(0.0, 0.5 * cfg.saturation))),
        float(np.exp(rng.normal(0.0, 0.5 * cfg.brightness))),
    )
    overcast = bool(rng.uniform() < cfg.overcast)
    lighting = _lighting(spec.lighting, rng, cfg, overcast, sun_dir)
    # Haze takes the colour of the horizon it blends into; overcast air is thicker.
    haze = dataclasses.replace(
        spec.haze,
        color=lighting.sky_horizon if overcast else spec.haze.color,
        distance=float(spec.haze.distance * np.exp(rng.normal(0.0, 0.3 * cfg.sun))),
    )

    def layer(g: GroundLayer) -> GroundLayer:
        return dataclasses.replace(g, material=_material(g.material, rng, cfg, world))

    ground = tuple(layer(g) for g in spec.ground)
    objects = []
    for o in spec.objects:
        mat = _material(o.material, rng, cfg, world)
        if o.kind in FOLIAGE_KINDS and rng.uniform() < cfg.bare_foliage:
            mat = _bare(mat, rng)
        trunk = _material(o.trunk, rng, cfg, world) if o.trunk is not None else None
        objects.append(dataclasses.replace(o, material=mat, trunk=trunk))
    trail = spec.trail
    # Drawn for every spec so the stream does not depend on whether there is a trail.
    wet, cover = rng.uniform() < cfg.puddles, float(rng.uniform(*cfg.puddle_cover))
    grown, grown_cover = rng.uniform() < cfg.overgrown, float(rng.uniform(0.1, 0.5))
    ruts, rut_half = rng.uniform() < cfg.two_track, float(rng.uniform(0.3, 0.6))
    if trail.present and trail.layer is not None:
        trail = dataclasses.replace(
            trail,
            layer=layer(trail.layer),
            puddles=cover if wet else trail.puddles,
            overgrown=grown_cover if grown else trail.overgrown,
            two_track=rut_half if ruts else trail.two_track,
        )
    return dataclasses.replace(
        spec,
        ground=ground,
        objects=tuple(objects),
        trail=trail,
        lighting=lighting,
        haze=haze,
    )


@dataclass(frozen=True)
class CameraLook:
    """A world's camera response (drawn once per world by :func:`camera_look`)."""

    exposure: float = 1.0
    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    contrast: float = 1.0
    saturation: float = 1.0
    gamma: float = 1.0


def camera_look(seed: int, cfg: Randomisation, segment: int = 0) -> CameraLook:
    """The camera response of segment ``segment`` of the world of ``seed``."""
    if not cfg.enabled:
        return CameraLook()
    # A stream of its own, so adding spec fields never changes the camera of a seed.
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xD0A3, segment]))
    g = np.exp(rng.normal(0.0, cfg.white_balance, 3))
    return CameraLook(
        exposure=float(np.exp(rng.normal(0.0, cfg.exposure))),
        gains=(float(g[0]), float(g[1]), float(g[2])),
        contrast=float(np.exp(rng.normal(0.0, cfg.contrast))),
        saturation=float(np.exp(rng.normal(0.0, cfg.saturation))),
        gamma=float(np.exp(rng.normal(0.0, cfg.gamma))),
    )


def camera_response(
    rgb: NDArray[np.uint8],
    look: CameraLook,
    rng: np.random.Generator,
    cfg: Randomisation,
) -> NDArray[np.uint8]:
    """One frame through the world's camera: tone, colour, blur, noise and JPEG."""
    if not cfg.enabled:
        return rgb
    x = rgb.astype(np.float32) / np.float32(255.0)
    # Auto-exposure wobbles from frame to frame around the world's setting.
    exposure = look.exposure * float(np.exp(rng.normal(0.0, cfg.exposure / 6)))
    x *= np.asarray(look.gains, np.float32) * np.float32(exposure)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + np.float32(look.saturation) * (x - grey)
    x = np.float32(0.5) + np.float32(look.contrast) * (x - np.float32(0.5))
    x = np.clip(x, 0.0, 1.0) ** np.float32(look.gamma)
    if rng.uniform() < cfg.blur:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.2)))
    out = x * np.float32(255.0)
    sigma = float(rng.uniform(0.0, cfg.noise))
    if sigma > 0:
        out += rng.normal(0.0, sigma, out.shape).astype(np.float32)
    img = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if rng.uniform() < cfg.jpeg:
        q = int(rng.integers(40, 91))
        ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            img = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return img


__all__ = [
    "OFF",
    "CameraLook",
    "Randomisation",
    "camera_look",
    "camera_response",
    "frame_rng",
    "look_rng",
    "randomise_biome",
    "segment_of",
    "world_rng",
]

"""Biome specs: what a procedural world is made of, loaded from YAML.

docs/biomes.md documents every key; the built-ins live in ``vstrong/sim/biomes/*.yaml``.
Loading checks every value and names the file and key of the first problem, so a
hand-written spec fails with a sentence, not a numpy traceback.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from vstrong.sim.classes import CLASS_NAMES, GROUND_CLASSES
from vstrong.utils.errors import UserError

BUILTIN_BIOMES: tuple[str, ...] = (
    "forest-trail",
    "desert",
    "grass-hills",
    "forest-novel",
    "forest-hazards",
)
TEXTURES: tuple[str, ...] = ("grass", "gravel", "sand", "dirt", "bark", "leaves", "rock", "smooth")
OBJECT_KINDS: tuple[str, ...] = ("tree", "conifer", "bush", "rock", "log", "cactus", "joshua_tree")
DRIVING_MODES: tuple[str, ...] = ("trail", "off_trail")

RGB = tuple[int, int, int]


class BiomeError(UserError, ValueError):
    """A biome spec is missing, unreadable, or has a bad value; names the file and key."""

    def __init__(self, source: str, key: str, detail: str) -> None:
        self.source, self.key, self.detail = source, key, detail
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {detail}")


@dataclass(frozen=True)
class Octave:
    """One band of terrain relief."""

    wavelength: float
    """Typical distance between hills of this band, metres."""
    amplitude: float
    """Standard deviation of the height of this band, metres."""


@dataclass(frozen=True)
class Material:
    """A surface look: two colours mixed by a texture."""

    color: RGB
    """sRGB colour where the texture is dark."""
    color2: RGB
    """sRGB colour where the texture is bright."""
    texture: str = "dirt"
    """One of TEXTURES."""
    texture_scale: float = 1.0
    """Metres covered by one tile of the texture."""
    contrast: float = 1.0
    """Strength of the texture's brightness variation (0 = flat mix)."""


@dataclass(frozen=True)
class GroundLayer:
    """A ground material covering noise-shaped patches (or everything, for the base)."""

    name: str
    class_name: str
    """Ontology class of pixels / BEV cells of this layer (a traversable class)."""
    material: Material
    coverage: float = 1.0
    """Fraction of the ground this layer covers (the base layer covers the rest)."""
    patch_size: float = 5.0
    """Typical patch diameter, metres."""


@dataclass(frozen=True)
class TrailSpec:
    """A trail: a smooth curve of its own ground material."""

    present: bool = False
    width: float = 3.6
    """Full width, metres; the driven path stays on it with margin (> track width)."""
    edge_noise: float = 0.25
    """How far the edge wanders from the nominal width, metres."""
    curviness: float = 0.03
    """Standard deviation of the curvature, 1/m (larger = twistier)."""
    layer: GroundLayer | None = None
    puddles: float = 0.0
    """Fraction of the trail under standing water that mirrors the sky (still the
    trail's class: a vehicle drives through puddles)."""
    overgrown: float = 0.0
    """Fraction of the trail in patches where the base ground (grass) grows over it."""
    two_track: float = 0.0
    """> 0: the trail is two wheel ruts of this half-width (metres) with the base ground
    between and beside them, as on a farm track. 0: bare across its width."""


@dataclass(frozen=True)
class ObjectSpec:
    """A kind of obstacle scattered over the world."""

    kind: str
    """One of OBJECT_KINDS; decides the shape and the classes of the parts."""
    density: float
    """Objects per 100 m^2, on average."""
    height: tuple[float, float]
    """Range of overall heights, metres."""
    radius: tuple[float, float]
    """Range of horizontal radii (crown, body), metres."""
    material: Material
    """Body / crown look."""
    trunk: Material | None = None
    """Trunk look (tree, conifer, joshua_tree)."""
    clumping: float = 0.5
    """0 = uniform scatter, 1 = tight clumps."""
    path_side: float = 0.0
    """Extra objects per 10 m of driven path, placed just outside its clearance."""
    close_side: float = 0.0
    """Extra objects per 10 m of driven path placed right at its clearance, 0.1-0.6 m
    beyond it (beside the wheels: on a trail they lie on its edge, where ``path_side``
    puts its objects beyond the trail)."""
    on_path: float = 0.0
    """Objects per 10 m of driven path lying on the line the driver would have taken (up
    to 0.6 m to its side, at least 30 m apart); the driver steers around each, off a
    trail if need be, clear of it by the clearance (a boulder fallen onto the trail)."""


@dataclass(frozen=True)
class DrivingSpec:
    """How the simulated human drives."""

    mode: str = "trail"
    """trail: follow the trail centre; off_trail: plan between the obstacles."""
    clearance: float = 1.2
    """Free distance kept between the vehicle body side and any obstacle, metres."""
    trail_preference: float = 0.0
    """off_trail only: 0 ignores the trail, 1 strongly prefers driving on it."""
    wander: float = 0.3
    """Lateral wander around the trail centre (trail mode), metres."""


@dataclass(frozen=True)
class LightingSpec:
    sun_elevation: float = 45.0
    """Degrees above the horizon."""
    sun_azimuth: float = 135.0
    """Degrees, counter-clockwise from world +x."""
    sun_color: RGB = (255, 244, 225)
    sun_intensity: float = 1.0
    ambient: float = 0.35
    """Sky light on surfaces facing up, relative to the sun."""
    sky_zenith: RGB = (90, 140, 210)
    sky_horizon: RGB = (190, 210, 230)
    clouds: float = 0.3
    """Cloud cover 0..1."""
    shadow_strength: float = 0.6
    """How dark object shadows on the ground are (0 none, 1 black)."""


@dataclass(frozen=True)
class HazeSpec:
    distance: float = 150.0
    """Metres at which 63% of a surface's colour is replaced by the haze colour."""
    color: RGB = (200, 210, 220)


@dataclass(frozen=True)
class BiomeSpec:
    """Everything the world generator needs to know about a biome."""

    name: str
    description: str
    relief: tuple[Octave, ...]
    ground: tuple[GroundLayer, ...]
    """ground[0] is the base layer; later layers are drawn over earlier ones."""
    trail: TrailSpec
    objects: tuple[ObjectSpec, ...]
    driving: DrivingSpec
    lighting: LightingSpec = field(default_factory=LightingSpec)
    haze: HazeSpec = field(default_factory=HazeSpec)
    view_distance: float = 70.0
    """Render distance, metres (the depth range of the log)."""
    terrain_resolution: float = 0.5
    """Terrain mesh spacing, metres."""
    source: str = ""
    """Where the spec was loaded from."""


# ---------------------------------------------------------------------------------------
_MISSING = object()


class _Reader:
    """Typed access to one YAML mapping; errors name the file and the dotted key."""

    def __init__(self, doc: Any, source: str, prefix: str) -> None:
        if not isinstance(doc, Mapping):
            raise BiomeError(
                source,
                prefix.rstrip(".") or "(top level)",
                f"must be a mapping, got {type(doc).__name__}",
            )
        self.doc, self.source, self.prefix = doc, source, prefix
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.prefix}{k}"

    def err(self, k: str, detail: str) -> BiomeError:
        return BiomeError(self.source, self.key(k), detail)

    def get(self, k: str, default: Any = _MISSING) -> Any:
        self.used.add(k)
        if k in self.doc and self.doc[k] is not None:
            return self.doc[k]
        if default is _MISSING:
            raise self.err(k, "is required")
        return default

    def number(
        self,
        k: str,
        default: Any = _MISSING,
        lo: float | None = None,
        hi: float | None = None,
        open_lo: bool = False,
    ) -> float:
        v = self.get(k, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(k, f"must be a number, got {v!r}")
        v = float(v)
        if v != v or v in (float("inf"), float("-inf")):
            raise self.err(k, f"must be finite, got {v!r}")
        if lo is not None and (v <= lo if open_lo else v < lo):
            raise self.err(k, f"must be {'>' if open_lo else '>='} {lo:g}, got {v:g}")
        if hi is not None and v > hi:
            raise self.err(k, f"must be <= {hi:g}, got {v:g}")
        return v

    def boolean(self, k: str, default: Any = _MISSING) -> bool:
        v = self.get(k, default)
        if not isinstance(v, bool):
            raise self.err(k, f"must be true or false, got {v!r}")
        return v

    def string(
        self, k: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None
    ) -> str:
        v = self.get(k, default)
        if not isinstance(v, str):
            raise self.err(k, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.err(k, f"must be one of {', '.join(choices)}; got {v!r}")
        return v

    def color(self, k: str, default: Any = _MISSING) -> RGB:
        v = self.get(k, default)
        if (
            not isinstance(v, list | tuple)
            or len(v) != 3
            or not all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255 for c in v)
        ):
            raise self.err(k, f"must be an [r, g, b] list of integers 0..255, got {v!r}")
        return (int(v[0]), int(v[1]), int(v[2]))

    def range2(self, k: str, lo: float = 0.0) -> tuple[float, float]:
        v = self.get(k)
        if (
            not isinstance(v, list | tuple)
            or len(v) != 2
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)
        ):
            raise self.err(k, f"must be a [min, max] pair of numbers, got {v!r}")
        a, b = float(v[0]), float(v[1])
        if not lo < a <= b:
            raise self.err(k, f"needs {lo:g} < min <= max, got [{a:g}, {b:g}]")
        return (a, b)

    def child(self, k: str, default: Any = _MISSING) -> _Reader:
        return _Reader(self.get(k, default), self.source, self.key(k) + ".")

    def items(self, k: str, default: Any = _MISSING) -> list[_Reader]:
        v = self.get(k, default)
        if not isinstance(v, list):
            raise self.err(k, f"must be a list, got {type(v).__name__}")
        return [_Reader(e, self.source, f"{self.key(k)}[{i}].") for i, e in enumerate(v)]

    def finish(self) -> None:
        unknown = sorted(set(map(str, self.doc)) - self.used)
        if unknown:
            raise self.err(unknown[0], "unknown key (check the spelling against docs/biomes.md)")


def _material(r: _Reader) -> Material:
    color = r.color("color")
    m = Material(
        color=color,
        color2=r.color("color2", default=list(color)),
        texture=r.string("texture", default="dirt", choices=TEXTURES),
        texture_scale=r.number("texture_scale", default=1.0, lo=0.0, open_lo=True),
        contrast=r.number("contrast", default=1.0, lo=0.0, hi=3.0),
    )
    return m


def _layer(r: _Reader, base: bool) -> GroundLayer:
    name = r.string("name", default="base" if base else "layer")
    cls = r.string("class", choices=GROUND_CLASSES)
    mat = _material(r)
    coverage = 1.0 if base else r.number("coverage", lo=0.0, hi=1.0)
    patch = r.number("patch_size", default=5.0, lo=0.0, open_lo=True)
    r.finish()
    return GroundLayer(name=name, class_name=cls, material=mat, coverage=coverage, patch_size=patch)


def _object(r: _Reader) -> ObjectSpec:
    kind = r.string("kind", choices=OBJECT_KINDS)
    spec = ObjectSpec(
        kind=kind,
        density=r.number("density", lo=0.0, hi=50.0),
        height=r.range2("height"),
        radius=r.range2("radius"),
        material=_material(r.child("material")),
        trunk=_material(r.child("trunk")) if r.get("trunk", None) is not None else None,
        clumping=r.number("clumping", default=0.5, lo=0.0, hi=1.0),
        path_side=r.number("path_side", default=0.0, lo=0.0, hi=20.0),
        close_side=r.number("close_side", default=0.0, lo=0.0, hi=20.0),
        on_path=r.number("on_path", default=0.0, lo=0.0, hi=5.0),
    )
    if kind in ("tree", "conifer", "joshua_tree") and spec.trunk is None:
        raise r.err("trunk", f"is required for kind {kind} (the trunk's material)")
    r.finish()
    return spec


def _terrain_section(r: _Reader) -> tuple[tuple[Octave, ...], float]:
    """``terrain``: the relief octaves and the heightfield resolution."""
    t = r.child("terrain")
    relief = []
    for o in t.items("relief"):
        relief.append(
            Octave(o.number("wavelength", lo=1.0), o.number("amplitude", lo=0.0, hi=50.0))
        )
        o.finish()
    resolution = t.number("resolution", default=0.5, lo=0.1, hi=2.0)
    t.finish()
    return tuple(relief), resolution


def _ground_section(r: _Reader) -> tuple[GroundLayer, ...]:
    """``ground``: the base layer, then the patch layers."""
    g = r.child("ground")
    layers = [_layer(g.child("base"), base=True)]
    layers += [_layer(lr, base=False) for lr in g.items("layers", default=[])]
    g.finish()
    return tuple(layers)


def _trail_section(r: _Reader) -> TrailSpec:
    """``trail`` (absent: no trail). Without a trail its other keys are accepted and
    ignored, so a spec can switch its trail off with ``present: false`` alone."""
    tr = r.child("trail", default={"present": False})
    present = tr.boolean("present", default=True)
    trail = TrailSpec(present=False)
    if present:
        mat_reader = tr.child("material")
        trail = TrailSpec(
            present=True,
            width=tr.number("width", lo=2.0, hi=20.0),
            edge_noise=tr.number("edge_noise", default=0.25, lo=0.0, hi=1.0),
            curviness=tr.number("curviness", default=0.03, lo=0.0, hi=0.15),
            layer=_layer_from_material(mat_reader),
            puddles=tr.number("puddles", default=0.0, lo=0.0, hi=0.8),
            overgrown=tr.number("overgrown", default=0.0, lo=0.0, hi=0.8),
            two_track=tr.number("two_track", default=0.0, lo=0.0, hi=1.0),
        )
    else:
        for k in (
            "width",
            "edge_noise",
            "curviness",
            "material",
            "puddles",
            "overgrown",
            "two_track",
        ):
            tr.get(k, None)
    tr.finish()
    return trail


def _driving_section(r: _Reader, trail: TrailSpec, source: str) -> DrivingSpec:
    """``driving``, checked against the trail it may have to stay on."""
    d = r.child("driving", default={})
    driving = DrivingSpec(
        mode=r_mode(d, trail.present),
        clearance=d.number("clearance", default=1.2, lo=0.3, hi=10.0),
        trail_preference=d.number("trail_preference", default=0.0, lo=0.0, hi=1.0),
        wander=d.number("wander", default=0.3, lo=0.0, hi=2.0),
    )
    d.finish()
    if trail.present and driving.mode == "trail":
        # The wheels must stay on the trail: half width - edge noise - wander > half track.
        margin = trail.width / 2 - trail.edge_noise - driving.wander
        if margin < 1.2:
            raise BiomeError(
                source,
                "trail.width",
                f"too narrow for trail driving: width/2 - edge_noise - "
                f"driving.wander = {margin:.2f} m, needs >= 1.2 m "
                "(half the track width plus a margin)",
            )
    return driving


def _lighting_section(r: _Reader) -> LightingSpec:
    li = r.child("lighting", default={})
    defaults = LightingSpec()
    lighting = LightingSpec(
        sun_elevation=li.number("sun_elevation", default=defaults.sun_elevation, lo=5.0, hi=90.0),
        sun_azimuth=li.number("sun_azimuth", default=defaults.sun_azimuth),
        sun_color=li.color("sun_color", default=list(defaults.sun_color)),
        sun_intensity=li.number("sun_intensity", default=1.0, lo=0.0, hi=3.0),
        ambient=li.number("ambient", default=defaults.ambient, lo=0.0, hi=2.0),
        sky_zenith=li.color("sky_zenith", default=list(defaults.sky_zenith)),
        sky_horizon=li.color("sky_horizon", default=list(defaults.sky_horizon)),
        clouds=li.number("clouds", default=defaults.clouds, lo=0.0, hi=1.0),
        shadow_strength=li.number("shadow_strength", default=0.6, lo=0.0, hi=1.0),
    )
    li.finish()
    return lighting


def _haze_section(r: _Reader) -> HazeSpec:
    h = r.child("haze", default={})
    haze = HazeSpec(
        distance=h.number("distance", default=150.0, lo=1.0),
        color=h.color("color", default=list(HazeSpec().color)),
    )
    h.finish()
    return haze


def parse_biome(doc: Any, source: str) -> BiomeSpec:
    """Build a :class:`BiomeSpec` from a parsed YAML document; ``source`` names it in errors.

    Sections are read in document order, so the first mistake is the one reported.
    """
    r = _Reader(doc, source, "")
    name = r.string("name")
    description = r.string("description", default="")
    relief, resolution = _terrain_section(r)
    layers = _ground_section(r)
    trail = _trail_section(r)
    objects = tuple(_object(o) for o in r.items("objects"))
    if not objects:
        raise r.err("objects", "needs at least one object kind (frames must show obstacles)")
    driving = _driving_section(r, trail, source)
    lighting = _lighting_section(r)
    haze = _haze_section(r)
    view = r.number("view_distance", default=70.0, lo=10.0, hi=120.0)
    r.finish()
    return BiomeSpec(
        name=name,
        description=description,
        relief=relief,
        ground=layers,
        trail=trail,
        objects=objects,
        driving=driving,
        lighting=lighting,
        haze=haze,
        view_distance=view,
        terrain_resolution=resolution,
        source=source,
    )


def r_mode(d: _Reader, trail_present: bool) -> str:
    mode = d.string(
        "mode", default="trail" if trail_present else "off_trail", choices=DRIVING_MODES
    )
    if mode == "trail" and not trail_present:
        raise d.err(
            "mode",
            "is 'trail' but the biome has no trail (set trail.present: true or mode: off_trail)",
        )
    return mode


def _layer_from_material(r: _Reader) -> GroundLayer:
    cls = r.string("class", default="trail", choices=GROUND_CLASSES)
    mat = _material(r)
    r.finish()
    return GroundLayer(name="trail", class_name=cls, material=mat)


def names_a_file(text: str) -> bool:
    """Whether a setting that takes a built-in name or a YAML path (``biome``, the
    simulator's ``cameras``) names a file: a .yaml / .yml name or anything with a slash."""
    return Path(text).suffix in (".yaml", ".yml") or os.sep in text or "/" in text


def load_biome(name_or_path: str | os.PathLike[str]) -> BiomeSpec:
    """A built-in biome by name (see BUILTIN_BIOMES) or any spec by YAML path.

    Raises:
        BiomeError: unknown name (the message lists the built-ins), unreadable file,
            bad YAML, or a bad value (the message names the file and key).
    """
    text_name = os.fspath(name_or_path)
    if text_name in BUILTIN_BIOMES:
        res = resources.files("vstrong.sim").joinpath("biomes", f"{text_name}.yaml")
        return _load_text(res.read_text(encoding="utf-8"), f"built-in biome {text_name}")
    path = Path(text_name)
    if not names_a_file(text_name):
        raise BiomeError(
            text_name,
            "",
            f"unknown biome; built-ins are {', '.join(BUILTIN_BIOMES)}, "
            "or pass the path of a .yaml spec",
        )
    if not path.is_file():
        raise BiomeError(str(path), "", "biome spec file does not exist")
    return _load_text(path.read_text(encoding="utf-8"), str(path))


def _load_text(text: str, source: str) -> BiomeSpec:
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise BiomeError(source, "", f"not valid YAML: {e}") from e
    return parse_biome(doc, source)


__all__ = [
    "BUILTIN_BIOMES",
    "CLASS_NAMES",
    "OBJECT_KINDS",
    "TEXTURES",
    "BiomeError",
    "BiomeSpec",
    "DrivingSpec",
    "GroundLayer",
    "HazeSpec",
    "LightingSpec",
    "Material",
    "ObjectSpec",
    "Octave",
    "TrailSpec",
    "load_biome",
    "parse_biome",
]

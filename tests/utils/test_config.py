"""The strict dataclass-from-plain-data builder: a table of good and bad values."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest

from vstrong.utils.config import ConfigFieldError, from_plain
from vstrong.utils.errors import ConfigError, UserError


@dataclass(frozen=True)
class Inner:
    width: float = 1.0
    count: int = 2

    def __post_init__(self) -> None:
        if not self.width > 0:
            raise ValueError(f"width must be positive, got {self.width}")


@dataclass
class Outer:
    flag: bool = False
    n: int = 1
    x: float = 0.5
    name: str = "a"
    kind: Literal["one", "two"] = "one"
    path: Path | None = None
    rgb: tuple[int, int, int] | None = None
    values: tuple[float, ...] = (1.0,)
    items: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    inner: Inner = field(default_factory=Inner)
    inners: tuple[Inner, ...] = ()


@dataclass
class Required:
    id: int
    label: str = ""


GOOD: list[tuple[dict[str, Any], str, Any]] = [
    ({"flag": True}, "flag", True),
    ({"flag": False}, "flag", False),
    ({"n": 320}, "n", 320),
    ({"x": 2}, "x", 2.0),  # an int is a fine float
    ({"x": -1.5}, "x", -1.5),
    ({"name": "b"}, "name", "b"),
    ({"kind": "two"}, "kind", "two"),
    ({"path": "runs/a"}, "path", Path("runs/a")),
    ({"path": None}, "path", None),
    ({"rgb": [1, 2, 3]}, "rgb", (1, 2, 3)),
    ({"rgb": None}, "rgb", None),
    ({"values": [1, 2.5]}, "values", (1.0, 2.5)),
    ({"values": []}, "values", ()),
    ({"items": ["p", "q"]}, "items", ["p", "q"]),
    ({"extra": {"anything": [1, {"b": None}]}}, "extra", {"anything": [1, {"b": None}]}),
    ({"inner": {"width": 3}}, "inner", Inner(width=3.0)),
    ({"inners": [{"count": 5}, {}]}, "inners", (Inner(count=5), Inner())),
]


@pytest.mark.parametrize(("doc", "name", "want"), GOOD, ids=[str(g[0]) for g in GOOD])
def test_good_values(doc, name, want):
    got = getattr(from_plain(Outer, doc), name)
    assert got == want and type(got) is type(want)


BAD: list[tuple[Any, str]] = [
    ({"flag": "false"}, "flag: expected true or false, got 'false'"),
    ({"flag": 0}, "flag: expected true or false, got 0"),
    ({"flag": None}, "flag: expected true or false, got None"),
    ({"n": "320"}, "n: expected an integer, got '320'"),
    ({"n": True}, "n: expected an integer, got True"),
    ({"n": 320.0}, "n: expected an integer, got 320.0"),
    ({"x": "1.5"}, "x: expected a finite number, got '1.5'"),
    ({"x": True}, "x: expected a finite number, got True"),
    ({"x": float("nan")}, "x: expected a finite number, got nan"),
    ({"x": float("inf")}, "x: expected a finite number, got inf"),
    ({"name": 3}, "name: expected a string, got 3"),
    ({"kind": "three"}, "kind: expected one of 'one', 'two', got 'three'"),
    ({"path": ""}, "path: expected a path (a non-empty string) or null, got ''"),
    ({"path": 5}, "path: expected a path (a non-empty string) or null, got 5"),
    ({"rgb": [1, 2]}, "rgb: expected a list of 3 integers or null, got [1, 2]"),
    ({"rgb": ["red", 1, 2]}, "rgb[0]: expected an integer, got 'red'"),
    ({"rgb": "red"}, "rgb: expected a list of 3 integers or null, got 'red'"),
    ({"values": [1, "x"]}, "values[1]: expected a finite number, got 'x'"),
    ({"items": "p"}, "items: expected a list of strings, got 'p'"),
    ({"extra": [1]}, "extra: expected a mapping, got [1]"),
    ({"inner": 3}, "inner: expected a mapping with keys width, count, got 3"),
    ({"inner": {"widht": 1}}, "inner.widht: unknown key (did you mean width? known: width, count)"),
    ({"inner": {"width": -1}}, "inner: width must be positive, got -1.0"),
    ({"inner": {"count": "2"}}, "inner.count: expected an integer, got '2'"),
    ({"inners": [{}, {"nope": 1}]}, "inners[1].nope: unknown key (known: width, count)"),
    (
        {"bogus": 1},
        "bogus: unknown key (known: flag, n, x, name, kind, path, rgb, values, "
        "items, extra, inner, inners)",
    ),
    ([1, 2], "expected a mapping with keys flag,"),
]


@pytest.mark.parametrize(("doc", "message"), BAD, ids=[str(b[0]) for b in BAD])
def test_bad_values_name_the_key(doc, message):
    with pytest.raises(ConfigFieldError) as e:
        from_plain(Outer, doc, source="cfg.yaml")
    assert str(e.value).startswith("cfg.yaml: " + message), str(e.value)
    assert "\n" not in str(e.value)
    assert isinstance(e.value, ConfigError) and isinstance(e.value, UserError)
    assert isinstance(e.value, ValueError)


def test_missing_required_key_and_location_parts():
    with pytest.raises(ConfigFieldError) as e:
        from_plain(Required, {"label": "x"}, source="a.yaml", key="classes[3]")
    assert str(e.value) == "a.yaml: classes[3].id: missing key"
    assert (e.value.key, e.value.problem, e.value.source) == (
        "classes[3].id",
        "missing key",
        "a.yaml",
    )
    assert e.value.located() == "classes[3].id: missing key"
    assert from_plain(Required, {"id": 4}) == Required(4)


def test_instances_pass_through_and_non_dataclasses_are_bugs():
    inner = Inner(width=2.0)
    assert from_plain(Outer, {"inner": inner}).inner is inner
    with pytest.raises(TypeError):
        from_plain(dict, {})  # type: ignore[type-var]

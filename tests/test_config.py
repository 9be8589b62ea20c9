from dataclasses import dataclass, field
from typing import Literal

import pytest

from farsight_data.config import INLINE, from_mapping
from farsight_data.errors import FarsightError
from farsight_data.render.render_trajectory import RenderTrajectoryConfig


@dataclass(frozen=True)
class Small:
    steps: int
    mode: Literal["a", "b"] = "a"
    height_m: float = 1.7


def test_from_mapping_builds_and_converts():
    c = from_mapping(Small, {"steps": 3, "height_m": 2}, "t.toml")
    assert c == Small(steps=3, height_m=2.0)


@pytest.mark.parametrize(
    "data, message",
    [
        ({"steps": 3, "stpes": 4}, "unknown key(s) stpes"),
        ({"mode": "a"}, "missing required field(s) steps"),
        ({"steps": "3"}, "field 'steps' must be an integer"),
        ({"steps": 3, "mode": "c"}, "field 'mode' must be one of"),
    ],
)
def test_from_mapping_rejects_bad_input(data, message):
    with pytest.raises(FarsightError, match=message.replace("(", r"\(").replace(")", r"\)")):
        from_mapping(Small, data, "t.toml")


def test_nested_config_rejects_unknown_nested_key():
    with pytest.raises(FarsightError, match="field 'intrinsics': unknown key.*widht"):
        from_mapping(RenderTrajectoryConfig, {"intrinsics": {"widht": 3}}, "x")


@dataclass(frozen=True)
class Outer:
    small: Small = field(metadata=INLINE)
    name: str = "o"


def test_an_inline_config_takes_its_keys_from_its_parents_table():
    assert from_mapping(Outer, {"steps": 2, "name": "p"}, "t") == Outer(Small(steps=2), "p")
    with pytest.raises(FarsightError, match=r"unknown key\(s\) stpes; allowed: height_m, mode, name, steps"):
        from_mapping(Outer, {"stpes": 2}, "t")
    with pytest.raises(FarsightError, match=r"missing required field\(s\) steps"):
        from_mapping(Outer, {"name": "p"}, "t")


def test_a_config_that_checks_itself_names_where_it_came_from():
    with pytest.raises(FarsightError, match="r.toml: samples per shard must be >= 1"):
        from_mapping(RenderTrajectoryConfig, {"samples_per_shard": 0}, "r.toml")
    with pytest.raises(FarsightError, match="r.toml: image size must be 1 to 16384 pixels a side, got 0x480"):
        from_mapping(RenderTrajectoryConfig, {"intrinsics": {"width": 0}}, "r.toml")

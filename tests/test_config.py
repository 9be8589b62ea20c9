from dataclasses import dataclass
from typing import Literal

import pytest

from farsight_data.config import from_mapping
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
    with pytest.raises(FarsightError, match="field 'render': unknown key"):
        from_mapping(RenderTrajectoryConfig, {"render": {"widht": 3}}, "x")

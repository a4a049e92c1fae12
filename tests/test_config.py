"""The typed config machinery: every bad value fails at once, naming section.key and value."""
from dataclasses import dataclass, field
from typing import Literal

import pytest

from stages.config import ConfigError, build, deep_merge, load, to_dict


@dataclass(frozen=True)
class Inner:
    width: float = field(default=0.5, metadata={"gt": 0, "max": 4})


@dataclass(frozen=True)
class Example:
    steps: int = field(default=10, metadata={"min": 1})
    lr: float = 1e-4
    mode: Literal["a", "b"] = "a"
    sizes: tuple[int, int] = (64, 192)
    scales: tuple[int, ...] = (0, 1, 2)
    flag: bool = False
    name: str = field(default="x", metadata={"choices": ("x", "y")})
    inner: Inner = field(default_factory=Inner)
    weights: str | None = None


def test_defaults_and_coercion():
    cfg = build(Example, {"lr": 1, "sizes": [96, 320], "inner": {"width": 1}}, "sec")
    assert cfg.lr == 1.0 and isinstance(cfg.lr, float)
    assert cfg.sizes == (96, 320)
    assert cfg.inner == Inner(width=1.0)
    assert cfg.steps == 10 and cfg.weights is None


@pytest.mark.parametrize(
    "data, message",
    [
        ({"stepz": 3}, "sec: unknown key(s) ['stepz']"),
        ({"steps": "3"}, "sec.steps: expected an integer, got '3'"),
        ({"steps": 0}, "sec.steps: 0 is below the minimum 1"),
        ({"steps": True}, "sec.steps: expected an integer"),
        ({"mode": "c"}, "sec.mode: 'c' is not one of ['a', 'b']"),
        ({"sizes": [1, 2, 3]}, "sec.sizes: expected 2 items"),
        ({"flag": "yes"}, "sec.flag: expected true/false"),
        ({"name": "z"}, "sec.name: 'z' is not one of ['x', 'y']"),
        ({"inner": {"width": 0}}, "sec.inner.width: 0.0 must be greater than 0"),
        ({"inner": {"depth": 1}}, "sec.inner: unknown key(s) ['depth']"),
        ({"scales": [0, "a"]}, "sec.scales[1]: expected an integer"),
    ],
)
def test_errors_name_section_key_and_value(data, message):
    with pytest.raises(ConfigError) as info:
        build(Example, data, "sec")
    assert message in str(info.value)


def test_load_with_overrides_and_missing_section(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("top:\n  sub:\n    steps: 5\n    inner: {width: 2}\n")
    cfg = load(Example, "top.sub", path, overrides={"lr": 0.5})
    assert (cfg.steps, cfg.lr, cfg.inner.width) == (5, 0.5, 2.0)
    with pytest.raises(ConfigError, match="section 'top.other' not found"):
        load(Example, "top.other", path)
    with pytest.raises(ConfigError, match="params file not found"):
        load(Example, "top", tmp_path / "nope.yaml")


def test_deep_merge_and_to_dict():
    base = {"a": {"b": 1, "c": 2}, "d": 3}
    assert deep_merge(base, {"a": {"b": 9}}) == {"a": {"b": 9, "c": 2}, "d": 3}
    assert base["a"]["b"] == 1
    assert to_dict(build(Example, {}, "s"))["sizes"] == [64, 192]

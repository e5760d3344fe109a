"""Config helpers: dataclasses from command-line options, field checks whose errors name field and value."""

import argparse
from dataclasses import dataclass

import pytest

from duetwm.config import from_args
from duetwm.data.config import IndexConfig
from duetwm.errors import ConfigError, check_at_least, check_each, check_positive


def test_from_args_takes_the_options_named_like_fields_then_the_given_values():
    args = argparse.Namespace(frames=4, fps=2.0, min_motion=0.5, filters="length", out="x.parquet", quiet=True)
    cfg = from_args(IndexConfig, args, filters=("length",), check_decode=False)
    assert (cfg.frames, cfg.fps, cfg.min_motion, cfg.filters, cfg.check_decode) == (4, 2.0, 0.5, ("length",), False)
    assert cfg.min_rotation == IndexConfig().min_rotation  # no option: the field's default
    with pytest.raises(ConfigError, match=r"'index.frames' = 1"):  # the dataclass still validates
        from_args(IndexConfig, argparse.Namespace(frames=1))


@dataclass
class _Limits:
    speed: float = 1.0
    count: int = 2
    margin: float = 0.0

    def __post_init__(self):
        check_each(self, "limits", ("speed", "margin"), lambda v: v == v, "must not be NaN")
        check_positive(self, "limits", "speed")
        check_at_least(self, "limits", 2, "count")
        check_at_least(self, "limits", 0, "margin")


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("speed", 0.0, "config field 'limits.speed' = 0.0: must be > 0"),
        ("speed", float("nan"), "config field 'limits.speed' = nan: must not be NaN"),
        ("count", 1, "config field 'limits.count' = 1: must be >= 2"),
        ("margin", -0.5, "config field 'limits.margin' = -0.5: must be >= 0"),
    ],
)
def test_field_checks_name_the_field_and_the_value(field, value, message):
    _Limits()
    with pytest.raises(ConfigError) as e:
        _Limits(**{field: value})
    assert str(e.value) == message

"""Typed experiment configuration: dataclasses loaded from YAML, validated with errors naming the field.

One :class:`Config` is everything needed to rebuild a run: which frozen encoder, which world model,
which data, how to train and how to plan. Each stage owns its section's dataclass
(``duetwm.encoders.config``, ``duetwm.models.config``, ...); this module composes them and holds
the strict loader. YAML never overrides code silently: an unknown key is an error, and so is a
value of the wrong type.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

from duetwm.data.config import DataConfig
from duetwm.encoders.config import EncoderConfig
from duetwm.errors import ConfigError, check  # noqa: F401  (re-exported)
from duetwm.models.config import ModelConfig
from duetwm.plan.config import PlanConfig
from duetwm.train.config import TrainConfig

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Convert a YAML value to the annotated type ``tp`` or raise naming ``where``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"config field '{where}' = {value!r}: wrong type")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"config field '{where}' = {value!r}: must be one of {list(get_args(tp))}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config field '{where}' = {value!r}: expected a list")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"config field '{where}' = {value!r}: expected {len(args)} items")
            items = [_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
        else:
            item_tp = args[0] if args else Any
            items = [_convert(item_tp, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config field '{where}' = {value!r}: expected a mapping")
        _, vt = get_args(tp) or (Any, Any)
        return {k: _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config field '{where}' = {value!r}: expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config field '{where}' = {value!r}: expected an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config field '{where}' = {value!r}: expected a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config field '{where}' = {value!r}: expected a string")
        return value
    return value


def from_dict(cls: type, data: dict | None, where: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys and wrong types.

    Validation in each dataclass's ``__post_init__`` runs afterwards; a ``ValueError`` raised there
    is re-raised as :class:`ConfigError` with the field path prefixed.
    """
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"config section '{where or cls.__name__}' = {data!r}: expected a mapping")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(f"unknown config field(s) {[prefix + u for u in unknown]} (known: {sorted(fields)})")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except ConfigError as e:
        if where and not str(e).startswith(f"config field '{where}"):
            raise ConfigError(str(e).replace("config field '", f"config field '{where}.", 1)) from None
        raise


def to_dict(obj: Any) -> Any:
    """Dataclass -> plain YAML/JSON-able structure (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def from_args(cls: type, args: Any, **values: Any) -> Any:
    """Build dataclass ``cls`` from the command-line options named like its fields (``--image-size`` sets
    ``image_size``), then ``values``: the fields whose option has another name or form (``--exclude-failures``
    for ``include_failures``, a comma-separated list)."""
    given = vars(args)
    named = {f.name: given[f.name] for f in dataclasses.fields(cls) if f.init and f.name in given}
    return cls(**{**named, **values})


@dataclasses.dataclass
class Config:
    """A whole experiment.

    Attributes:
        name: run name used in logs and result tables.
        encoder: the frozen image encoder (``duetwm.encoders.config.EncoderConfig``).
        model: the world model variant and sizes (``duetwm.models.config.ModelConfig``).
        data: datasets and clip sampling (``duetwm.data.config.DataConfig``).
        train: optimiser, schedule, checkpoints (``duetwm.train.config.TrainConfig``).
        plan: planner settings used by ``duet eval`` / ``duet serve`` (``duetwm.plan.config.PlanConfig``).
    """

    name: str = "duet"
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    plan: PlanConfig = dataclasses.field(default_factory=PlanConfig)

    def to_dict(self) -> dict:
        return to_dict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A path to a YAML file, or a preset name from the packaged ``configs/`` (``cpu-duet``)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for cand in (CONFIG_DIR / p.name, CONFIG_DIR / f"{p.name}.yaml"):
        if cand.is_file():
            return cand
    presets = sorted(q.stem for q in CONFIG_DIR.glob("*.yaml"))
    raise ConfigError(f"config {str(name_or_path)!r} is neither a file nor a preset (presets: {presets})")


# Named planner settings, one YAML file each (``configs/plan/NAME.yaml``, PlanConfig fields): ``paper-sim``
# (the PlanConfig defaults), ``paper-hardware`` (the paper's real-robot budget) and ``cpu`` (the CPU demo).
PLAN_PRESET_DIR = CONFIG_DIR / "plan"

# Planning steps per episode that go with a planner preset (``duet eval --plan NAME`` uses it unless
# --max-steps is given): the paper's hardware runs had a budget of 15 planning steps.
PLAN_PRESET_EPISODE_STEPS: dict[str, int] = {"paper-hardware": 15}


def plan_presets() -> list[str]:
    """Names of the planner presets."""
    return sorted(p.stem for p in PLAN_PRESET_DIR.glob("*.yaml"))


def plan_preset_fields(name: str) -> dict:
    """The fields the preset ``configs/plan/NAME.yaml`` sets (checked against :class:`PlanConfig`).

    ``duet serve --plan NAME`` lays these over the checkpoint's own plan config, so that a search-only
    preset (``realtime``: samples, top-k, iterations) keeps the model's sampling std and bounds."""
    if name not in plan_presets():
        raise ConfigError(f"config field 'plan' = {name!r}: unknown planner preset (known: {plan_presets()})")
    data = yaml.safe_load((PLAN_PRESET_DIR / f"{name}.yaml").read_text()) or {}
    from_dict(PlanConfig, data, "plan")  # unknown fields and bad values name the field
    return data


def plan_preset(name: str, **overrides) -> PlanConfig:
    """A :class:`PlanConfig` from the preset ``configs/plan/NAME.yaml`` over the defaults, with field overrides."""
    return dataclasses.replace(from_dict(PlanConfig, plan_preset_fields(name), "plan"), **overrides)


def load_config(name_or_path: str | Path | dict, overrides: dict | None = None) -> Config:
    """Load and validate a :class:`Config` from a YAML file, preset name or mapping.

    ``overrides`` is a nested mapping applied on top (used by command-line flags).
    """
    if isinstance(name_or_path, dict):
        data = name_or_path
    else:
        path = resolve_config_path(name_or_path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {path} is not valid YAML: {e}") from None
    if overrides:
        data = merge(data, overrides)
    return from_dict(Config, data)


_EXPONENT_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")  # 1e-3: YAML 1.1 reads it as a string


def add_command(subparsers, name: str, func=None, *, help: str, description: str | None = None, raw: bool = False):
    """Add the sub-command ``name`` (``func(args)`` runs it) and return its parser; ``--help`` shows
    ``description`` wrapped, or as written with ``raw`` (a module docstring)."""
    fmt = argparse.RawDescriptionHelpFormatter if raw else argparse.HelpFormatter
    p = subparsers.add_parser(name, help=help, description=description, formatter_class=fmt)
    if func is not None:
        p.set_defaults(func=func)
    return p


def add_set_argument(parser, example: str = "train.lr=3e-4 --set model.depth=12") -> None:
    """The ``--set KEY.PATH=VALUE`` option (repeatable) of the commands that load a config."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        dest="overrides",
        help=f"override one config field, e.g. --set {example} (VALUE is YAML: 5, true, null, [1, 2]; "
        "unknown keys and wrong types are errors; repeatable)",
    )


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict:
    """``["train.steps=5", "plan.samples=64"]`` -> ``{"train": {"steps": 5}, "plan": {"samples": 64}}``.

    Each value is parsed as YAML (``5`` an integer, ``true`` a boolean, ``[1, 2]`` a list, ``null``), and
    ``1e-3`` as a number. The keys are checked later, by the strict loader, against the dataclasses.
    """
    out: dict = {}
    for item in items:
        key, eq, text = item.partition("=")
        parts = key.strip().split(".")
        if not eq or not all(p.strip() for p in parts):
            raise ConfigError(f"--set {item!r}: expected KEY.PATH=VALUE (e.g. train.steps=1000)")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML ({e})") from None
        if isinstance(value, str) and _EXPONENT_FLOAT.match(value.strip()):
            value = float(value)
        node = out
        for depth, part in enumerate(parts[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {'.'.join(parts[: depth + 1])} was set to a value before")
        node[parts[-1]] = value
    return out


def merge(base: dict, over: dict) -> dict:
    """``base`` with the nested mapping ``over`` merged into it (``over`` wins; neither is modified)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out

"""The one config system: dataclass sections, YAML presets, key=value overrides.

A named preset (tiny, cpu, paper) reads ``textdreamer/configs/{section}/{preset}.yaml`` for each
section that has one (a section without a file keeps its dataclass defaults). A preset given as a
path is one YAML file holding any of the sections. An override is ``section.field=value`` (the value
is parsed as YAML, then checked against the field's type); a bare ``field=value`` is accepted when
exactly one section has that field. Unknown presets, sections or fields are a one-line ConfigError
(exit 2).

``configs/run/{preset}.yaml`` is the preset of ``textdreamer run``: its ``run`` section (read by every
command) and, under other section names, the budgets the pipeline cuts from those sections (e.g.
``lm: {steps: 300}``), applied only by ``load_config(..., pipeline=True)``. A budget has one name: a
removed duplicate (``RENAMED``) is a one-line ConfigError naming the key to use.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .brain_config import BrainConfig, LMConfig
from .errors import ConfigError
from .policy_config import PolicyConfig, TrainConfig
from .run_config import RunConfig
from .world.config import WorldConfig

PRESET_DIR = Path(__file__).resolve().parent / "configs"
PRESETS = ("tiny", "cpu", "paper")
RENAMED = {  # removed keys -> the one key that now sets the value
    "run.lm_steps": "lm.steps",
    "run.brain_steps": "brain.steps",
    "run.policy_iterations": "train.iterations",
    "run.policy_val_points": "train.val_every",
}


def _sections() -> dict[str, type]:
    # The section dataclasses sit beside this module, below the stages that read them (tests/test_layers.py).
    return {
        "world": WorldConfig,
        "lm": LMConfig,
        "brain": BrainConfig,
        "policy": PolicyConfig,
        "train": TrainConfig,
        "run": RunConfig,
    }


@dataclass
class Config:
    """All sections; ``preset`` names the YAML file they came from."""

    preset: str = "cpu"
    sections: dict = field(default_factory=dict)

    def __getattr__(self, name):
        try:
            return self.__dict__["sections"][name]
        except KeyError:
            raise AttributeError(name) from None

    def to_dict(self) -> dict:
        return {"preset": self.preset, **{k: dataclasses.asdict(v) for k, v in self.sections.items()}}

    def digest(self, *section_names: str) -> str:
        """Short hash of the named sections (all when none): stages use it to skip finished work."""
        d = self.to_dict()
        sub = {k: d[k] for k in (section_names or sorted(self.sections))}
        return hashlib.sha256(json.dumps(sub, sort_keys=True).encode()).hexdigest()[:12]


def _coerce(value, tp, key: str):
    origin = typing.get_origin(tp)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key {key}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {key}: expected a number, got {value!r}")
        if math.isnan(value):
            raise ConfigError(f"config key {key}: expected a number, got NaN")
        return float(value)
    if tp is str:
        return str(value)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {key}: expected a list, got {value!r}")
        (inner, *_) = typing.get_args(tp) or (object,)
        return [(_coerce(v, inner, key) if inner is not object else v) for v in value]
    if origin is typing.Union or str(origin) == "types.UnionType":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], key)
    return value


def _apply(section_obj, values: dict, where: str, section: str):
    hints = typing.get_type_hints(type(section_obj))
    names = {f.name for f in dataclasses.fields(section_obj)}
    for k, v in values.items():
        if f"{section}.{k}" in RENAMED:
            raise ConfigError(f"config key {section}.{k}: removed, set {RENAMED[f'{section}.{k}']} instead ({where})")
        if k not in names:
            raise ConfigError(f"{where}: unknown config key {k!r} (known: {', '.join(sorted(names))})")
        setattr(section_obj, k, _coerce(v, hints[k], f"{where}.{k}"))


def _read_yaml(path: Path) -> dict:
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: malformed YAML ({e.__class__.__name__})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if raw is not None and not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping")
    return raw or {}


def _run_preset(preset: str, pipeline: bool) -> tuple[dict, dict]:
    """The sections of ``configs/run/{preset}.yaml``: ``run`` always, the others only for ``pipeline``."""
    f = PRESET_DIR / "run" / f"{preset}.yaml"
    raw = _read_yaml(f) if f.is_file() else {}
    for name, values in raw.items():
        if values is not None and not isinstance(values, dict):
            raise ConfigError(f"run/{preset}.yaml:{name}: expected a mapping of keys to values")
    return {k: v or {} for k, v in raw.items() if pipeline or k == "run"}, {k: f"run/{preset}.yaml:{k}" for k in raw}


def load_config(preset: str = "cpu", overrides: list[str] | tuple[str, ...] = (), pipeline: bool = False) -> Config:
    """Build the config of a preset (name or YAML path) with ``section.key=value`` overrides.

    ``pipeline`` (``textdreamer run``): a named preset also takes the other sections' values of its
    ``configs/run/{preset}.yaml`` (the pipeline's budgets), before the overrides."""
    sections = {name: cls() for name, cls in _sections().items()}
    path = Path(preset)
    if not path.suffix:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
        files = [(name, PRESET_DIR / name / f"{preset}.yaml") for name in sections if name != "run"]
        raw = {name: _read_yaml(f) for name, f in files if f.is_file()}
        where = {name: f"{name}/{preset}.yaml" for name in sections}
        run_raw, run_where = _run_preset(preset, pipeline)
        raw["run"], where["run"] = run_raw.pop("run", {}), run_where.get("run", "run")
    else:
        if not path.is_file():
            raise ConfigError(
                f"{path}: {'a directory, expected a YAML file' if path.is_dir() else 'preset file not found'}"
            )
        raw = _read_yaml(path)
        where = {name: f"{path.name}:{name}" for name in sections}
        run_raw, run_where = {}, {}
    for name, values in raw.items():
        if name not in sections:
            raise ConfigError(f"{path}: unknown config section {name!r} (known: {', '.join(sections)})")
        if values is not None and not isinstance(values, dict):
            raise ConfigError(f"{where[name]}: expected a mapping of keys to values")
        _apply(sections[name], values or {}, where[name], name)
    for name, values in run_raw.items():  # textdreamer run's budgets, over the sections' presets
        if name not in sections:
            raise ConfigError(f"{run_where[name]}: unknown config section {name!r} (known: {', '.join(sections)})")
        _apply(sections[name], values, run_where[name], name)
    for ov in overrides:
        if "=" not in ov:
            raise ConfigError(f"override {ov!r}: expected section.key=value")
        key, val = ov.split("=", 1)
        old = key if "." in key else next((k for k in RENAMED if k.split(".", 1)[1] == key), key)
        if old in RENAMED:
            raise ConfigError(f"config key {old}: removed, set {RENAMED[old]} instead (override {ov!r})")
        if "." not in key:
            # bare key: accept when exactly one section has it
            owners = [n for n, s in sections.items() if key in {f.name for f in dataclasses.fields(s)}]
            if len(owners) != 1:
                raise ConfigError(
                    f"override {ov!r}: unknown config key {key!r}"
                    if not owners
                    else f"override {ov!r}: key {key!r} is ambiguous, write one of "
                    + ", ".join(f"{o}.{key}" for o in owners)
                )
            key = f"{owners[0]}.{key}"
        sec, name = key.split(".", 1)
        if sec not in sections:
            raise ConfigError(f"override {ov!r}: unknown config section {sec!r} (known: {', '.join(sections)})")
        try:
            parsed = yaml.safe_load(val)
        except yaml.YAMLError:
            parsed = val
        _apply(sections[sec], {name: parsed}, f"override {sec}", sec)
    for section in sections.values():
        if hasattr(section, "validate"):
            section.validate()
    return Config(preset=path.stem, sections=sections)


def is_off(value) -> bool:
    """A config value that switches nothing on."""
    return value is None or value == 0 or value == "" or value == []  # (False == 0)


def compatible(done, now) -> bool:
    """True when ``now`` (a stage's inputs, a config as a dict) equals the stored ``done`` but for keys
    ``done`` lacks whose value is off (False, 0, "", [], None): a config key added since, at a default
    that keeps the old behaviour. Anything else (a changed value, a removed key, a new key switched on)
    is a difference."""
    if isinstance(done, dict) and isinstance(now, dict):
        if done.keys() - now.keys() or any(not is_off(now[k]) for k in now.keys() - done.keys()):
            return False
        return all(compatible(done[k], now[k]) for k in done)
    return done == now

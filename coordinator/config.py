"""A POET run's configuration: every number of the paper, with presets, TOML and flags.

``--preset paper`` is the paper's main experiment (§4.1-4.3 and the supplement: stumps,
gaps and roughness; README.md lists where it differs from the paper and from the
authors' code).  The default preset keeps the paper's algorithm, obstacles and ES
settings but shrinks the work per iteration so that one 2-core machine shows POET
working within an hour (see README.md for what it changes and what a user sees).  Values come, in increasing
priority, from the preset, a TOML file (``--config run.toml``, same names as the
fields below, with ``-`` or ``_``) and command-line flags.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from coordinator.algorithm.environments import MUTATED_TYPES, parse_obstacles
from coordinator.algorithm.es import ESConfig, ESSettingError
from coordinator.algorithm.extensions import FAMILIES, NOVELTY_MEASURES, TRANSFER_RULES
from protocol.controller import PARAMETER_COUNT
from protocol.encoding import DEFAULT_MAX_STEPS
from protocol.errors import PoetError
from protocol.messages import MAX_STEPS_LIMIT
from protocol.noise_table import DEFAULT_SIZE, MAX_SIZE

# The range of every whole-number setting: within what the arrays, the workers' jobs and
# SQLite's integers hold (the ES population's is ESConfig's own).
MAX_COUNT = 2**31 - 1
WHOLE_RANGES = {
    "seed": (0, 2**64 - 1),
    "noise_seed": (0, 2**64 - 1),  # the noise table's seeds
    "max_steps": (1, MAX_STEPS_LIMIT),  # the most a worker accepts in a job
    "capacity": (1, MAX_COUNT),
    "max_children": (0, MAX_COUNT),
    "max_admitted": (1, MAX_COUNT),
    "mutate_interval": (1, MAX_COUNT),
    "transfer_interval": (1, MAX_COUNT),
    "novelty_k": (1, MAX_COUNT),
    "pairs_per_job": (1, MAX_COUNT),
    "snapshot_interval": (1, MAX_COUNT),
    "noise_size": (2 * PARAMETER_COUNT, MAX_SIZE),  # one perturbation must fit, at any offset
}


class ConfigError(PoetError, ValueError):
    """A configuration value or file that is not valid; the message names it."""


def _setting(default: Any, help: str) -> Any:
    """A setting of the run: its flag is ``--name-with-dashes``, its help is kept with it."""
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class PoetConfig:
    """Everything that defines a run; two runs with equal configs compute the same.

    ``es`` holds the ES settings (``ESConfig``, its defaults the paper's); the others are
    POET's.  Every setting's flag, help and paper value come from here (``SETTINGS``).
    """

    seed: int = _setting(0, "the run's seed: same config and seed, same run")
    max_steps: int = _setting(DEFAULT_MAX_STEPS, "episode step limit (the most a worker runs)")
    capacity: int = _setting(20, "maximum number of active environments")
    max_children: int = _setting(512, "children made per reproduction")
    max_admitted: int = _setting(1, "children admitted per reproduction")
    repro_threshold: float = _setting(200.0, "score an agent needs for its environment to reproduce")
    mc_lower: float = _setting(50.0, "minimal criterion: lowest admissible score on a child")
    mc_upper: float = _setting(300.0, "minimal criterion: highest admissible score on a child")
    mutate_interval: int = _setting(200, "iterations between reproductions (N_mutate)")
    transfer_interval: int = _setting(25, "iterations between transfer rounds (N_transfer)")
    novelty_k: int = _setting(5, "nearest neighbours in the novelty score")
    # The paper's multi-obstacle experiments (§4.3, Table 2, Figure 5): no stairs.
    obstacles: str = _setting(
        "roughness,stump,gap",
        "obstacle types that may appear, any of roughness,stump,gap,stairs (the paper's multi-obstacle "
        "experiments: gaps, roughness and stumps)",
    )
    mutated_types: str = _setting(
        "some",
        "obstacle types a child mutates: some (each allowed type with probability 1/2, at least one: the "
        "paper) or all (every allowed type every time: the authors' code)",
    )
    # Runs stored before this setting read as on, which is how they ran.
    transfer: bool = _setting(
        True,
        "on (POET) or off (the paper's POET without transfer: no transfer round, and a child keeps its "
        "parent's agent)",
    )
    es: ESConfig = field(default_factory=ESConfig)
    # The points of extension (coordinator.algorithm.extensions), by their registered names.
    terrain: str = _setting("table1", "the environment family: table1 (the paper's obstacle courses)")
    novelty: str = _setting("params", "the novelty measure: params (distance of the encodings, the paper's)")
    transfer_rule: str = _setting(
        "original", "the transfer rule: original (POET's: the best candidate, if it beats the agent)"
    )
    noise_seed: int = _setting(0, "seed of the shared noise table")
    noise_size: int = _setting(DEFAULT_SIZE, "values in the shared noise table")
    pairs_per_job: int = _setting(
        4, "mirrored pairs per job sent to a worker (transport only: results do not depend on it)"
    )
    snapshot_interval: int = _setting(25, "iterations between parameter snapshots")

    def __post_init__(self) -> None:
        for setting in SETTINGS:
            if not setting.es:
                object.__setattr__(self, setting.name, setting.checked(getattr(self, setting.name)))
        if not isinstance(self.es, ESConfig):
            raise ConfigError(f"es: expected ESConfig, got {self.es!r}")
        self._check_ranges()

    @classmethod
    def of(cls, **values: Any) -> PoetConfig:
        """A config from flat settings, by their flags' names (``population=8``); others as default."""
        es = {name: values.pop(name) for name in ES_NAMES if name in values}
        checked = {name: SETTING_BY_NAME[name].checked(value) for name, value in es.items()}
        try:
            return cls(**values, es=ESConfig(**checked))
        except ESSettingError as error:
            whole = isinstance(error.value, int) and not isinstance(error.value, bool)
            shown = f"{error.value:,}" if whole else repr(error.value)
            raise ConfigError(f"{_flag(error.name)}: must be {error.requirement}, got {shown}") from None
        except TypeError as error:
            raise ConfigError(f"configuration: {error}") from None

    def values(self) -> dict[str, Any]:
        """Every setting by name, flat (the ES settings among them): what TOML files and flags say."""
        return {setting.name: setting.value_of(self) for setting in SETTINGS}

    def _check_ranges(self) -> None:
        for name, (low, high) in WHOLE_RANGES.items():
            if not low <= getattr(self, name) <= high:
                raise ConfigError(
                    f"{_flag(name)}: must be in [{low:,}, {high:,}], got {getattr(self, name):,}"
                )
        if self.mc_lower > self.mc_upper:
            raise ConfigError(f"--mc-lower {self.mc_lower} is above --mc-upper {self.mc_upper}")
        if self.mutated_types not in MUTATED_TYPES:
            raise ConfigError(
                f"--mutated-types: must be one of {', '.join(MUTATED_TYPES)}, got {self.mutated_types!r}"
            )
        for name, registered in (
            ("terrain", FAMILIES),
            ("novelty", NOVELTY_MEASURES),
            ("transfer_rule", TRANSFER_RULES),
        ):
            if getattr(self, name) not in registered:
                known = ", ".join(sorted(registered))
                raise ConfigError(
                    f"{_flag(name)}: {getattr(self, name)!r} is not one of {known} (registered)"
                )
        try:
            # Canonical order, so that "gap,stump" and "stump,gap" are the same run.
            object.__setattr__(self, "obstacles", str(parse_obstacles(self.obstacles)))
        except ValueError as error:
            raise ConfigError(f"--obstacles: {error}") from None

    def to_json(self) -> str:
        """Stored with a run: flat, the switches as 'on'/'off', as a config file would say them."""
        return json.dumps({s.name: s.text(s.value_of(self)) for s in SETTINGS}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PoetConfig:
        """A stored config; settings it predates (``settings_added_since``) take their defaults."""
        return cls.of(**json.loads(text))

    def differences(self, other: PoetConfig) -> list[str]:
        """Human-readable settings that differ between two configs."""
        changed = [s for s in SETTINGS if s.value_of(self) != s.value_of(other)]
        return [f"{s.flag}: {s.text(s.value_of(self))!r} -> {s.text(s.value_of(other))!r}" for s in changed]


@dataclass(frozen=True)
class Setting:
    """One setting of a run: a field of ``PoetConfig`` or of its ``ESConfig``, with its flag's help."""

    name: str
    kind: type
    default: Any  # the paper's (PoetConfig's own default)
    help: str
    es: bool  # a field of ``ESConfig``

    @property
    def flag(self) -> str:
        return _flag(self.name)

    def value_of(self, config: PoetConfig) -> Any:
        return getattr(config.es if self.es else config, self.name)

    def text(self, value: Any) -> Any:
        """How a value is written in a file or on the command line ('on'/'off' for a switch)."""
        return ("on" if value else "off") if self.kind is bool else value

    def checked(self, value: Any) -> Any:
        """``value`` as this setting's type (a whole number for a float, 'on'/'off' for a switch);
        ConfigError naming the flag otherwise."""
        if self.kind is bool:
            if isinstance(value, bool):
                return value
            if value in ("on", "off"):
                return value == "on"
            raise ConfigError(f"{self.flag}: must be one of on, off, got {value!r}")
        if self.kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, self.kind):
            raise ConfigError(f"{self.flag}: expected {self.kind.__name__}, got {value!r}")
        if self.kind is float and not math.isfinite(value):
            raise ConfigError(f"{self.flag}: must be finite, got {value!r}")
        return value


def _settings() -> tuple[Setting, ...]:
    """PoetConfig's settings in order, ESConfig's where its ``es`` field stands."""
    types = {"int": int, "float": float, "str": str, "bool": bool}
    found = []
    for f in fields(PoetConfig):
        if f.name == "es":
            found += [
                Setting(e.name, types[str(e.type)], e.default, e.metadata["help"], True)
                for e in fields(ESConfig)
                if "help" in e.metadata
            ]
        else:
            found.append(Setting(f.name, types[str(f.type)], f.default, f.metadata["help"], False))
    return tuple(found)


SETTINGS = _settings()
SETTING_BY_NAME = {setting.name: setting for setting in SETTINGS}
ES_NAMES = tuple(setting.name for setting in SETTINGS if setting.es)
FIELD_NAMES = tuple(SETTING_BY_NAME)


# Settings added since runs were first stored, each with what a run stored before it did.
# Such a run would not go on as it began, so resuming it needs --override-config (cli.py);
# readers (status, report) show it with the setting's default.  A setting whose default is how
# older runs behaved (``transfer``) is not listed: such a run resumes unchanged.
ADDED_SETTINGS: dict[str, str] = {
    "mutated_types": "its children mutated genes, not obstacle types, each interval end by -step, 0 "
    "or +step; novelty counted raw gene values; a child's transfer test proposed an Adam step",
}


def settings_added_since(stored_json: str) -> list[str]:
    """The settings of ``ADDED_SETTINGS`` that a stored config (its JSON) lacks."""
    stored = json.loads(stored_json)
    return [name for name in ADDED_SETTINGS if name not in stored]


def predates_message(db: Path, added: list[str]) -> str:
    """One line saying why a run stored before ``added`` settings existed is not resumed as is."""
    changes = "; ".join(f"before {_flag(name)}, {ADDED_SETTINGS[name]}" for name in added)
    return (
        f"{db} was made by an earlier version ({changes}). This version would go on differently: "
        "finish the run with the version that began it, or add --override-config to go on under this "
        "version's rules"
    )


# The default preset: POET's algorithm and ES settings, less work per iteration.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "default": {
        "population": 96,
        "max_children": 16,
        "mutate_interval": 25,
        "transfer_interval": 25,
        "capacity": 10,
    },
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def load_toml(path: Path) -> dict[str, Any]:
    """Settings from a TOML file; unknown keys are an error naming them."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as error:
        raise ConfigError(f"--config {path}: cannot read ({error.strerror})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"--config {path}: not valid TOML ({error})") from None
    settings = {key.replace("-", "_"): value for key, value in data.items()}
    unknown = sorted(set(settings) - set(FIELD_NAMES) - {"preset"})
    if unknown:
        raise ConfigError(f"--config {path}: unknown setting(s) {', '.join(unknown)}")
    return settings


def build_config(
    preset: str | None, toml: dict[str, Any], flags: dict[str, Any], base: PoetConfig | None = None
) -> PoetConfig:
    """The config from a preset (or ``base``), then TOML settings, then flags (None = not given).

    The preset is ``--preset``, else the TOML file's ``preset``; without either, a
    resumed run starts from its stored config (``base``) and a new one from "default".
    """
    toml = dict(toml)
    toml_preset = toml.pop("preset", None)
    preset = preset or toml_preset
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"--preset: {preset!r} is not one of {', '.join(PRESETS)}")
    if preset is None and base is not None:
        start = base.values()
    else:
        start = PRESETS[preset or "default"]
    values = {**start, **toml, **{k: v for k, v in flags.items() if v is not None}}
    return PoetConfig.of(**values)

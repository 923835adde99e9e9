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

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from coordinator.algorithm.environments import MUTATED_TYPES, parse_obstacles
from coordinator.algorithm.es import ESConfig
from protocol.messages import MAX_STEPS_LIMIT
from protocol.noise_table import DEFAULT_SIZE, MAX_SIZE

TRANSFER_MODES = ("on", "off")
# The range of every whole-number setting: within what the arrays, the workers' jobs and
# SQLite's integers hold.
MAX_COUNT = 2**31 - 1
WHOLE_RANGES = {
    "seed": (0, 2**64 - 1),
    "noise_seed": (0, 2**64 - 1),  # the noise table's seeds
    "population": (2, 2**20),  # perturbations per ES step (the paper's: 512)
    "max_steps": (1, MAX_STEPS_LIMIT),  # the most a worker accepts in a job
    "capacity": (1, MAX_COUNT),
    "max_children": (0, MAX_COUNT),
    "max_admitted": (1, MAX_COUNT),
    "mutate_interval": (1, MAX_COUNT),
    "transfer_interval": (1, MAX_COUNT),
    "novelty_k": (1, MAX_COUNT),
    "pairs_per_job": (1, MAX_COUNT),
    "snapshot_interval": (1, MAX_COUNT),
}


class ConfigError(ValueError):
    """A configuration value or file that is not valid; the message names it."""


@dataclass(frozen=True)
class PoetConfig:
    """Everything that defines a run; two runs with equal configs compute the same."""

    seed: int = 0
    population: int = ESConfig.population
    max_steps: int = 2000
    capacity: int = 20
    max_children: int = 512
    max_admitted: int = 1
    repro_threshold: float = 200.0
    mc_lower: float = 50.0
    mc_upper: float = 300.0
    mutate_interval: int = 200
    transfer_interval: int = 25
    novelty_k: int = 5
    # The paper's multi-obstacle experiments (§4.3, Table 2, Figure 5): no stairs.
    obstacles: str = "roughness,stump,gap"
    mutated_types: str = "some"
    # "off": the paper's "POET without transfer" control (no transfer round; a child keeps its
    # parent's agent).  Runs stored before this setting read as "on", which is how they ran.
    transfer: str = "on"
    # The ES settings' defaults are ESConfig's (the paper's), stated once there.
    learning_rate: float = ESConfig.learning_rate
    learning_rate_decay: float = ESConfig.learning_rate_decay
    learning_rate_floor: float = ESConfig.learning_rate_floor
    sigma: float = ESConfig.sigma
    sigma_decay: float = ESConfig.sigma_decay
    sigma_floor: float = ESConfig.sigma_floor
    l2_coeff: float = ESConfig.l2_coeff
    noise_seed: int = 0
    noise_size: int = DEFAULT_SIZE
    pairs_per_job: int = 4
    snapshot_interval: int = 25

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            expected = int if f.type in ("int", int) else float if f.type in ("float", float) else str
            if expected is float and isinstance(value, int) and not isinstance(value, bool):
                object.__setattr__(self, f.name, float(value))
                value = float(value)
            if isinstance(value, bool) or not isinstance(value, expected):
                raise ConfigError(f"{_flag(f.name)}: expected {expected.__name__}, got {value!r}")
            if expected is float and not math.isfinite(value):
                raise ConfigError(f"{_flag(f.name)}: must be finite, got {value!r}")
        self._check_ranges()

    def _check_ranges(self) -> None:
        for name, (low, high) in WHOLE_RANGES.items():
            if not low <= getattr(self, name) <= high:
                raise ConfigError(
                    f"{_flag(name)}: must be in [{low:,}, {high:,}], got {getattr(self, name):,}"
                )
        for name in ("learning_rate", "sigma"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{_flag(name)}: must be > 0, got {getattr(self, name)!r}")
        if self.population % 2:
            raise ConfigError(f"--population: must be even (mirrored pairs), got {self.population}")
        if self.mc_lower > self.mc_upper:
            raise ConfigError(f"--mc-lower {self.mc_lower} is above --mc-upper {self.mc_upper}")
        for name in ("learning_rate_decay", "sigma_decay"):
            if not 0 < getattr(self, name) <= 1:
                raise ConfigError(f"{_flag(name)}: must be in (0, 1], got {getattr(self, name)!r}")
        if not 2 * 2804 <= self.noise_size <= MAX_SIZE:
            raise ConfigError(f"--noise-size: must be in [{2 * 2804}, 2**31], got {self.noise_size}")
        if self.mutated_types not in MUTATED_TYPES:
            raise ConfigError(
                f"--mutated-types: must be one of {', '.join(MUTATED_TYPES)}, got {self.mutated_types!r}"
            )
        if self.transfer not in TRANSFER_MODES:
            raise ConfigError(
                f"--transfer: must be one of {', '.join(TRANSFER_MODES)}, got {self.transfer!r}"
            )
        try:
            # Canonical order, so that "gap,stump" and "stump,gap" are the same run.
            object.__setattr__(self, "obstacles", str(parse_obstacles(self.obstacles)))
        except ValueError as error:
            raise ConfigError(f"--obstacles: {error}") from None
        try:
            self.es_config()
        except ValueError as error:
            raise ConfigError(f"ES settings: {error}") from None

    def es_config(self) -> ESConfig:
        """The ES settings of the run."""
        return ESConfig(
            population=self.population,
            learning_rate=self.learning_rate,
            learning_rate_decay=self.learning_rate_decay,
            learning_rate_floor=self.learning_rate_floor,
            sigma=self.sigma,
            sigma_decay=self.sigma_decay,
            sigma_floor=self.sigma_floor,
            l2_coeff=self.l2_coeff,
        )

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PoetConfig:
        """A stored config; settings it predates (``settings_added_since``) take their defaults."""
        return cls(**json.loads(text))

    def differences(self, other: PoetConfig) -> list[str]:
        """Human-readable fields that differ between two configs."""
        return [
            f"{_flag(f.name)}: {getattr(self, f.name)!r} -> {getattr(other, f.name)!r}"
            for f in fields(self)
            if getattr(self, f.name) != getattr(other, f.name)
        ]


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

FIELD_NAMES = tuple(f.name for f in fields(PoetConfig))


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
        start = dataclasses.asdict(base)
    else:
        start = PRESETS[preset or "default"]
    values = {**start, **toml, **{k: v for k, v in flags.items() if v is not None}}
    try:
        return PoetConfig(**values)
    except TypeError as error:
        raise ConfigError(f"configuration: {error}") from None

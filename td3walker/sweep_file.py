"""A sweep file: variants x seeds of one training budget, read from TOML and checked whole.

    preset = "walker"              # every variant's preset unless it names its own
    steps = 300_000                # env steps per run
    seeds = [0, 1, 2, 3, 4]
    threshold = 300                # the score that counts as solved (default: the task's own)

    [set]                          # settings every run shares, as --set
    "training.eval_episodes" = 20  # a quoted dotted key ...
    training.eval_every = 10_000   # ... or TOML's own: both mean the same

    [variants.walker]              # an empty table: the preset as it is
    [variants.fall-only]
    preset = "walker-baseline"
    env.fall_reward = -1.0

Every run's config is built here, before anything trains, so a bad key or value in any
variant stops the sweep with one line naming it.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from td3walker.config import TD3Config
from td3walker.errors import ConfigError
from td3walker.reports import solved_score

SWEEP_COPY = "sweep.toml"  # the sweep file as run, kept beside its runs (the report reads it)
KEYS = ("preset", "steps", "seeds", "threshold", "set", "variants")
VARIANT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
RUN_NAME = re.compile(r"(?P<variant>.+)-seed(?P<seed>\d+)")  # a run's directory: SweepRun.name
SWEEP_DEFAULTS = {"training.learner_threads": 1}  # one learner thread per run, as a run has one CPU


@dataclass(frozen=True)
class SweepRun:
    variant: str
    seed: int
    config: TD3Config

    @property
    def name(self) -> str:  # its run directory's name, as benchmarks/learning-runs names them
        return f"{self.variant}-seed{self.seed}"


@dataclass(frozen=True)
class Sweep:
    name: str
    steps: int
    seeds: tuple[int, ...]
    threshold: float | None
    variants: dict[str, TD3Config]  # each variant's config, without seed and budget
    text: str  # the file as written, kept beside the runs

    def runs(self) -> list[SweepRun]:
        """Seed-major, so that the first runs to finish give every variant a seed."""
        return [SweepRun(variant, seed, config.override("training.seed", seed).override("training.total_steps",
                                                                                         self.steps))
                for seed in self.seeds for variant, config in self.variants.items()]


def flatten(table: dict[str, Any], source: str, prefix: str = "") -> dict[str, Any]:
    """TOML's nested dotted keys and quoted dotted keys, both as "section.key"."""
    flat: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        items = flatten(value, source, f"{dotted}.") if isinstance(value, dict) else {dotted: value}
        for name, item in items.items():
            if name in flat:
                raise ConfigError(f"{source}: '{name}' is given twice")
            flat[name] = item
    return flat


def integer(value: Any, key: str, source: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{source}: '{key}' must be an integer >= {minimum}, got {value!r}")
    return value


def build_config(preset: Any, overrides: dict[str, Any], source: str) -> TD3Config:
    if not isinstance(preset, str):
        raise ConfigError(f"{source}: 'preset' must be a preset name, got {preset!r}")
    try:
        config = TD3Config.preset(preset)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return with_overrides(config, overrides, source)


def with_overrides(config: TD3Config, overrides: dict[str, Any], source: str) -> TD3Config:
    """``config`` with each "section.key" of ``overrides``; an error names ``source``."""
    for key in overrides:
        _, _, name = key.partition(".")
        if not name or "." in name:
            raise ConfigError(f"{source}: '{key}' is not a setting (expected SECTION.KEY, e.g. algorithm.tau; a "
                              f"variant whose name has a '.' is written quoted: [variants.\"tau-0.01\"])")
    try:
        return config.overrides(overrides.items(), source=source)
    except ConfigError as exc:  # a value out of its range is said without the file: name it
        message = str(exc)
        raise ConfigError(message if message.startswith(source) else f"{source}: {message}") from None


def parse_common(data: dict[str, Any], keys: tuple[str, ...], source: str) -> tuple[int, tuple[int, ...], dict]:
    """What a sweep file and a tune file share, checked: its keys, steps, seeds and [set]."""
    unknown = [key for key in data if key not in keys]
    if unknown:
        raise ConfigError(f"{source}: unknown key '{unknown[0]}' (known: {', '.join(keys)})")
    for key in ("preset", "steps", "seeds"):
        if key not in data:
            raise ConfigError(f"{source}: '{key}' is missing")
    steps = integer(data["steps"], "steps", source, 1)
    seeds = data["seeds"]
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError(f"{source}: 'seeds' must be a list of seeds, e.g. [0, 1, 2], got {seeds!r}")
    seeds = tuple(integer(seed, "seeds", source, 0) for seed in seeds)
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{source}: 'seeds' lists a seed twice: {list(seeds)}")
    shared = data.get("set", {})
    if not isinstance(shared, dict):
        raise ConfigError(f"{source}: 'set' must be a table of settings, e.g. [set] algorithm.tau = 0.01")
    return steps, seeds, flatten(shared, f"{source} [set]")


def parse_sweep(text: str, name: str, source: str) -> Sweep:
    data = read_toml(text, source)
    steps, seeds, shared = parse_common(data, KEYS, source)
    if "variants" not in data:
        raise ConfigError(f"{source}: 'variants' is missing")
    variants_table = data["variants"]
    if not isinstance(variants_table, dict) or not variants_table:
        raise ConfigError(f"{source}: 'variants' must hold at least one [variants.NAME] table")
    variants = {}
    for variant, table in variants_table.items():
        where = f"{source} [variants.{variant}]"
        if not VARIANT_NAME.fullmatch(variant) or RUN_NAME.fullmatch(variant):
            raise ConfigError(f"{where}: a variant's name is letters, digits, '.', '_' and '-' (and does not end "
                              f"in -seedN), got '{variant}'")
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: must be a table, e.g. [variants.{variant}]")
        table = dict(table)
        preset = table.pop("preset", data["preset"])
        own = flatten(table, where)
        overrides = {**SWEEP_DEFAULTS, **shared, **own}  # the variant's own settings win
        for key in ("training.seed", "training.total_steps"):
            if key in overrides:
                raise ConfigError(f"{where if key in own else source}: '{key}' is the sweep's to set: "
                                  f"use 'seeds' and 'steps'")
        variants[variant] = build_config(preset, overrides, where)
    threshold = parse_threshold(data, variants.values(), source)
    return Sweep(name, steps, seeds, threshold, variants, text)


def read_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None


def parse_threshold(data: dict[str, Any], configs, source: str) -> float | None:
    """The file's threshold; None (each run's task says: 300 walkers, 200 lander) only where every task has one."""
    threshold = data.get("threshold")
    if threshold is not None and (isinstance(threshold, bool) or not isinstance(threshold, (int, float))):
        raise ConfigError(f"{source}: 'threshold' must be a number, got {threshold!r}")
    unsolvable = sorted({c.env.id for c in configs if solved_score(c.env.id) is None})
    if threshold is None and unsolvable:
        raise ConfigError(f"{source}: 'threshold' is missing, and {', '.join(unsolvable)} has no score that "
                          f"counts as solved: give one, e.g. threshold = -200")
    return None if threshold is None else float(threshold)


def read_file(path: str | Path, what: str) -> tuple[str, str, str]:
    """A sweep or tune file's text, its name (the stem) and where it is; one line if it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} file not found: {path}")
    try:
        return path.read_text(), path.stem, str(path)
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read it ({exc})") from None


def load_sweep(path: str | Path) -> Sweep:
    return parse_sweep(*read_file(path, "sweep"))

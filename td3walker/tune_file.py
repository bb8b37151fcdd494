"""A tune file: a sweep file whose [search] gives ranges to search instead of variants.

    preset = "walker"
    steps = 100_000                # each trial's budget
    seeds = [0, 1, 2]              # trials train on the first; the best settings then on each
    threshold = 300
    trials = 24                    # settings tried
    grace_steps = 30_000           # no trial is stopped early before this many env steps

    [set]                          # settings every trial shares, as in a sweep file
    training.eval_every = 10_000

    [search]
    algorithm.tau = { low = 0.002, high = 0.05, log = true }   # a float (log-uniform)
    algorithm.batch_size = { choices = [128, 256, 512] }       # one of these
    algorithm.hidden_width = { low = 64, high = 256 }          # an integer key: an integer

Every range is checked here, both ends or every choice put into the config, so a bad key or
value stops the tune with one line naming it before anything trains.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w

from td3walker.config import TD3Config
from td3walker.errors import ConfigError
from td3walker.sweep_file import (SWEEP_DEFAULTS, Sweep, build_config, integer, parse_common, parse_sweep,
                                  parse_threshold, read_file, read_toml, with_overrides)

KEYS = ("preset", "steps", "seeds", "threshold", "set", "search", "trials", "grace_steps")
RANGE_KEYS = ("low", "high", "log", "choices")
TUNED = "tuned"  # the variant of the best settings in the sweep that confirms them


@dataclass(frozen=True)
class SearchRange:
    key: str  # a config key, "section.name"
    low: float | None = None
    high: float | None = None
    log: bool = False
    integer: bool = False  # an integer key (batch_size, hidden_width): integers from low to high
    choices: tuple | None = None


@dataclass(frozen=True)
class TuneFile:
    name: str
    preset: str
    steps: int
    seeds: tuple[int, ...]
    threshold: float | None
    trials: int
    grace_steps: int
    shared: dict[str, Any]  # [set], as flat keys
    search: tuple[SearchRange, ...]
    base: TD3Config  # the preset with [set]: every trial's settings but the searched ones
    text: str  # the file as written
    source: str  # where it was read from, for errors

    def trial_config(self, params: dict[str, Any]) -> TD3Config:
        """A trial's config: the base with the searched ``params``, on the first seed, at the budget."""
        return with_overrides(self.base, {"training.seed": self.seeds[0], "training.total_steps": self.steps, **params},
                              self.source)

    def confirm_sweep(self, params: dict[str, Any], note: str) -> tuple[str, Sweep]:
        """The sweep file that trains the preset as it is and the best ``params`` on every seed."""
        data: dict[str, Any] = {"preset": self.preset, "steps": self.steps, "seeds": list(self.seeds)}
        if self.threshold is not None:
            data["threshold"] = self.threshold
        if self.shared:
            data["set"] = dict(self.shared)
        data["variants"] = {self.preset: {}, TUNED: {key: _plain(value) for key, value in params.items()}}
        text = "".join(f"# {line}\n" for line in note.splitlines()) + tomli_w.dumps(data)
        return text, parse_sweep(text, f"{self.name}-confirm", f"{self.name}-confirm.toml")


def _plain(value: Any) -> Any:
    """A number as TOML writes it (numpy's and Optuna's scalars as Python's)."""
    return value.item() if hasattr(value, "item") else value


def _ranges(table: dict[str, Any], source: str, prefix: str = "") -> dict[str, dict]:
    """[search]'s ranges by "section.key", written as quoted or as TOML's own dotted keys."""
    found: dict[str, dict] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if not isinstance(value, dict):
            raise ConfigError(f"{source} [search]: '{dotted}' must be a range, e.g. {{ low = 1e-4, high = 1e-2, "
                              f"log = true }} or {{ choices = [128, 256] }}, got {value!r}")
        is_range = any(name in RANGE_KEYS for name in value)  # a misspelt one is named below
        for name, item in (_ranges(value, source, f"{dotted}.") if not is_range else {dotted: value}).items():
            if name in found:
                raise ConfigError(f"{source} [search]: '{name}' is given twice")
            found[name] = item
    return found


def _search_range(key: str, spec: dict, base: TD3Config, where: str) -> SearchRange:
    if "choices" in spec:
        if set(spec) != {"choices"}:
            raise ConfigError(f"{where}: a range has low and high, or choices alone, not both")
        choices = spec["choices"]
        if not isinstance(choices, list) or len(choices) < 2:
            raise ConfigError(f"{where}: 'choices' must list at least two values, got {choices!r}")
        for value in choices:
            with_overrides(base, {key: value}, where)  # each one a valid value of the key
        return SearchRange(key, choices=tuple(choices))
    missing = [name for name in ("low", "high") if name not in spec]
    if missing:
        raise ConfigError(f"{where}: '{missing[0]}' is missing (a range is {{ low = A, high = B }}, "
                          f"or {{ choices = [A, B] }})")
    low, high, log = spec["low"], spec["high"], spec.get("log", False)
    if not isinstance(log, bool):
        raise ConfigError(f"{where}: 'log' must be true or false, got {log!r}")
    for name, value in (("low", low), ("high", high)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: '{name}' must be a number, got {value!r}")
    if not low < high:
        raise ConfigError(f"{where}: 'low' {low!r} must be below 'high' {high!r}")
    if log and low <= 0:
        raise ConfigError(f"{where}: a log range needs 'low' above 0, got {low!r}")
    for value in (low, high):
        with_overrides(base, {key: value}, where)  # a key that exists, both ends valid values: integers for an integer
    return SearchRange(key, low, high, log, isinstance(base.flat()[key], int))


def parse_tune(text: str, name: str, source: str) -> TuneFile:
    data = read_toml(text, source)
    steps, seeds, shared = parse_common(data, KEYS, source)
    if "search" not in data:
        raise ConfigError(f"{source}: 'search' is missing: a [search] table of the ranges to try")
    trials = integer(data.get("trials", 20), "trials", source, 1)
    grace_steps = integer(data.get("grace_steps", max(1, steps // 4)), "grace_steps", source, 1)
    if grace_steps > steps:
        raise ConfigError(f"{source}: 'grace_steps' {grace_steps} is above 'steps' {steps}")
    for key in ("training.seed", "training.total_steps"):
        if key in shared:
            raise ConfigError(f"{source}: '{key}' is the tune file's to set: use 'seeds' and 'steps'")
    preset = data["preset"]
    base = build_config(preset, {**SWEEP_DEFAULTS, **shared}, source)
    table = data["search"]
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"{source}: [search] must give at least one range, e.g. "
                          f"algorithm.tau = {{ low = 0.002, high = 0.05, log = true }}")
    search = []
    for key, spec in _ranges(table, source).items():
        where = f"{source} [search] {key}"
        if key in ("training.seed", "training.total_steps"):
            raise ConfigError(f"{where}: the tune file's to set ('seeds', 'steps'), not a setting to search")
        if key in shared:
            raise ConfigError(f"{where}: also fixed in [set]: search it or fix it, not both")
        unknown = [name for name in spec if name not in RANGE_KEYS]
        if unknown:
            raise ConfigError(f"{where}: unknown key '{unknown[0]}' (a range has {', '.join(RANGE_KEYS)})")
        search.append(_search_range(key, spec, base, where))
    threshold = parse_threshold(data, [base], source)
    return TuneFile(name, preset, steps, seeds, threshold, trials, grace_steps, shared, tuple(search), base, text,
                    source)


def load_tune(path: str | Path) -> TuneFile:
    return parse_tune(*read_file(path, "tune"))

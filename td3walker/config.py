"""Configuration: frozen dataclasses, validation, presets and TOML load/merge.

A config has four sections, each a dataclass: ``env``, ``algorithm``, ``noise`` and
``training``. Files and ``--set`` overrides name keys as ``section.key``; every key
is checked for existence, type and range, and a problem raises ``ConfigError`` with
a message that names the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from td3walker.errors import ConfigError

GYMNASIUM_FALL_REWARD = -100.0
NOISE_SCHEDULES = ("constant", "linear", "exponential")
DEFAULT_PRESET = "walker"  # what `td3walker train` trains when told nothing
GENERIC_PRESET = "td3"  # plain TD3, for any Box task
TASK_PRESETS = {  # the preset `td3walker train --env ID` picks for a task that has one
    "BipedalWalker-v3": "walker",
    "BipedalWalkerHardcore-v3": "hardcore-plus",
    "LunarLanderContinuous-v3": "lunar",
}
# Switches measured no better on these tasks and removed, with the value that meant "off":
# a file that sets one to it still loads, any other value is refused (results: docs/tried.md).
REMOVED_KEYS = {
    "env.reward_scale": 1.0,
    "env.obs_history": 1,
    "algorithm.keep_successes_every": 1,
    "algorithm.fork_model_width": 0,
    "algorithm.fork_fade_return": 300.0,
    "algorithm.n_step": 1,
    "algorithm.reset_every": 0,
    "algorithm.simba_critics": False,
    "algorithm.lap": False,  # in a branch only, never landed (docs/tried.md)
    "noise.beta": 0.0,
}


@dataclass(frozen=True)
class EnvConfig:
    id: str = "BipedalWalker-v3"
    # Reward a fall earns in training; gymnasium gives -100 (the paper uses -1).
    fall_reward: float = GYMNASIUM_FALL_REWARD
    # Only a fall is terminal; reaching the goal or the time limit bootstraps.
    terminal_on_fall_only: bool = False
    # A time-out is terminal too, as in the paper's default TD3 (gymnasium bootstraps it).
    timeout_terminal: bool = False


@dataclass(frozen=True)
class AlgorithmConfig:
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    batch_size: int = 256
    target_noise: float = 0.2  # sigma of eq. (1), in units of the action half-range
    target_noise_clip: float = 0.5  # c of eq. (1), same units
    policy_delay: int = 2
    hidden_width: int = 256
    hidden_depth: int = 2
    replay_size: int = 1_000_000
    learning_starts: int = 10_000
    updates_per_step: float = 1.0
    # Not in the paper: a layer norm (no learned scale or shift) before each ReLU of the two
    # critics, as in RLPD and CrossQ-style critics, to keep Q's features on one scale.
    critic_layer_norm: bool = False
    # Not in the paper: the same norm before each ReLU of the actor (and of its target).
    actor_layer_norm: bool = False
    # Not in the paper: > 0: from this env step on, both learning rates fall linearly over
    # lr_decay_steps env steps to lr_final_fraction of themselves, then stay there. 0: constant.
    lr_decay_from: int = 0
    lr_decay_steps: int = 1_000_000
    lr_final_fraction: float = 0.1


@dataclass(frozen=True)
class NoiseConfig:
    """Gaussian exploration noise, sigma in units of the action half-range."""

    schedule: str = "constant"
    sigma: float = 0.1
    sigma_final: float = 0.1
    decay_steps: int = 100_000  # linear: steps (after learning starts) to reach sigma_final
    decay_rate: float = 0.999  # exponential: factor applied at the end of every episode


@dataclass(frozen=True)
class TrainingConfig:
    total_steps: int = 300_000
    # seconds on the run's clock (summed over its resumes); > 0: the run also ends at the first chunk
    # end past it, as at the end of its budget (a wall-clock budget, e.g. a cluster job's). 0: none.
    time_limit: int = 0
    seed: int = 0
    eval_every: int = 10_000  # env steps; 0 turns periodic evaluation off
    eval_episodes: int = 10
    checkpoint_every: int = 50_000  # env steps; 0 writes checkpoints only at the end
    chunk_size: int = 64  # env steps collected between two dispatches of the learner
    average_from: int = 0  # env steps; > 0: keep average.safetensors, the weight average of the policies evaluated since
    # env steps; > 0: the policy evaluated and saved is an exponential moving average of the
    # actor's weights over about this many env steps (not in the paper; the exploring actor
    # stays the online one, so training is unchanged). 0: the online actor, as in TD3.
    policy_ema_steps: int = 0
    # env steps; > 0: the policy an evaluation would take is also saved, unevaluated, as
    # snapshots/step-N.safetensors at the first chunk end at or past every multiple of this (training
    # is unchanged; an evaluation cuts a chunk, so a finer eval_every would change the run)
    snapshot_every: int = 0
    # threads of JAX's CPU backend, where the learner computes (0: JAX's choice, one per core;
    # see threads.py). Takes effect when td3walker starts JAX (at width 120, 1 and 2 threads gave the
    # same run bit for bit).
    learner_threads: int = 0
    preset: str = ""  # name of the preset this config came from, for the record

    def time_spent(self, wall_seconds: float) -> bool:
        """Whether a run at ``wall_seconds`` on its clock has reached its time limit (never without one)."""
        return 0 < self.time_limit <= wall_seconds

    def budget_spent(self, env_steps: int, wall_seconds: float) -> bool:
        """Whether a run at ``env_steps`` and ``wall_seconds`` on its clock has trained its budget:
        its env steps, or its time limit."""
        return env_steps >= self.total_steps or self.time_spent(wall_seconds)


@dataclass(frozen=True)
class TD3Config:
    """The whole configuration, four frozen sections, validated when built; every key is in the
    config reference. ``preset(name)``, ``from_toml(path)`` and ``override(key, value)`` give new ones."""

    env: EnvConfig = field(default_factory=EnvConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)

    def __post_init__(self) -> None:
        validate(self)

    # -- construction -------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any], base: TD3Config | None = None, source: str = "config") -> TD3Config:
        """Merge a nested dict (as read from TOML) over ``base`` (default: the defaults)."""
        base = base or TD3Config()
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: expected a table of sections")
        sections = {}
        for section in fields(cls):
            sections[section.name] = getattr(base, section.name)
        for name, table in data.items():
            if name not in sections:
                raise ConfigError(
                    f"{source}: unknown section '{name}' (known: {', '.join(sections)})"
                )
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: '{name}' must be a table of keys")
            current = sections[name]
            updates = {}
            known = {f.name: f for f in fields(current)}
            for key, value in table.items():
                if f"{name}.{key}" in REMOVED_KEYS:
                    _check_removed(f"{name}.{key}", value, source)
                    continue
                if key not in known:
                    raise ConfigError(
                        f"{source}: unknown key '{name}.{key}' (known: {', '.join(known)})"
                    )
                updates[key] = _coerce(f"{name}.{key}", value, known[key].type, source)
            sections[name] = replace(current, **updates) if updates else current
        return cls(**sections)

    @classmethod
    def from_toml(cls, path: str | Path, base: TD3Config | None = None) -> TD3Config:
        return cls.from_dict(read_toml_file(path), base, source=str(path))

    @classmethod
    def preset(cls, name: str) -> TD3Config:
        names = preset_names()
        if name not in names:
            raise ConfigError(f"unknown preset '{name}' (available: {', '.join(names)})")
        text = resources.files("td3walker.presets").joinpath(f"{name}.toml").read_text()
        config = cls.from_dict(tomllib.loads(text), source=f"preset '{name}'")
        return config.override("training.preset", name)

    def override(self, key: str, value: Any) -> TD3Config:
        """Return a copy with one ``section.key`` set; ``value`` may be a string from the CLI."""
        return self.overrides([(key, value)])

    def overrides(self, changes: Iterable[tuple[str, Any]], source: str = "--set") -> TD3Config:
        """Return a copy with every ``(section.key, value)`` set (a later one wins), checked once all are
        set: settings that depend on each other change together, in any order. Errors name ``source``."""
        nested: dict[str, dict[str, Any]] = {}
        for key, value in changes:
            section, _, name = key.partition(".")
            if not name:
                raise ConfigError(f"{source} {key}: expected SECTION.KEY=VALUE, e.g. algorithm.tau=0.01")
            nested.setdefault(section, {})[name] = value
        return TD3Config.from_dict(nested, base=self, source=source)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return dataclasses.asdict(self)

    def flat(self) -> dict[str, Any]:
        """Every setting by its ``section.key`` name."""
        return {f"{section}.{key}": value for section, table in self.to_dict().items() for key, value in table.items()}

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())


# One line per key for the config reference (benchmarks/tables.py renders it into docs/config.md with each
# key's type, default and the rules validate() applies; tests/test_config.py checks every key has one).
DESCRIPTIONS = {
    "env.id": "the gymnasium task to train on; any task with Box actions and flat (1-D) Box observations",
    "env.fall_reward": "reward a failure (a walker's fall, a lander's crash) earns in training, "
                       "instead of gymnasium's -100 (the paper: -1); evaluations keep the true reward",
    "env.terminal_on_fall_only": "only a failure is terminal: a time-out or a success (goal, landing) "
                                 "bootstraps the TD target (the paper's second improvement)",
    "env.timeout_terminal": "a time-out is terminal too, as *done* was in the paper's default TD3 (gymnasium, "
                            "and td3walker by default, bootstrap it); not with env.terminal_on_fall_only",
    "algorithm.gamma": "discount of the TD target, eq. (2)",
    "algorithm.tau": "rate of the soft target updates, eqs. (5)-(6)",
    "algorithm.actor_lr": "Adam learning rate of the actor, eq. (4)",
    "algorithm.critic_lr": "Adam learning rate of the two critics, eq. (3)",
    "algorithm.batch_size": "transitions sampled uniformly from the replay buffer per update",
    "algorithm.target_noise": "sigma of the target-policy smoothing noise, eq. (1), in units of the action half-range",
    "algorithm.target_noise_clip": "c of eq. (1): the smoothing noise is clipped to [-c, c], same units",
    "algorithm.policy_delay": "critic updates per actor and target update (the delayed policy update)",
    "algorithm.hidden_width": "units in each hidden layer of the actor and critics (the paper: 120 on v3, 190 on hardcore)",
    "algorithm.hidden_depth": "hidden layers of the actor and of each critic",
    "algorithm.replay_size": "capacity of the replay buffer, in transitions",
    "algorithm.learning_starts": "env steps of uniformly random actions before the first update",
    "algorithm.updates_per_step": "critic updates per env step once learning starts (may be fractional)",
    "algorithm.critic_layer_norm": "a layer norm (no learned scale or shift) before each ReLU of the critics; not in the paper",
    "algorithm.actor_layer_norm": "the same layer norm before each ReLU of the actor; its policy files say so; not in the paper",
    "algorithm.lr_decay_from": "env step from which both learning rates fall linearly; 0: constant; not in the paper",
    "algorithm.lr_decay_steps": "env steps over which the learning rates fall from their values to lr_final_fraction of them",
    "algorithm.lr_final_fraction": "the fraction of each learning rate that the fall ends at, and keeps",
    "noise.schedule": "how the exploration noise's sigma changes as training goes (the paper's third improvement)",
    "noise.sigma": "sigma of the Gaussian exploration noise at the start, in units of the action half-range",
    "noise.sigma_final": "the sigma a decaying schedule ends at (unused by constant)",
    "noise.decay_steps": "linear: env steps after learning starts to go from sigma to sigma_final",
    "noise.decay_rate": "exponential: factor applied to sigma at the end of every episode ended after learning starts",
    "training.total_steps": "env steps to train",
    "training.time_limit": "seconds on the run's clock (summed over resumes) after which the run ends as at the "
                           "end of its budget, at the first chunk end past it; 0: none",
    "training.seed": "seed of the networks, replay sampling, noise and episodes; evaluations use their own seeds from it",
    "training.eval_every": "env steps between evaluations on the true reward; 0 turns them off",
    "training.eval_episodes": "deterministic episodes per evaluation",
    "training.checkpoint_every": "env steps between checkpoints; 0 writes one at the end only",
    "training.chunk_size": "env steps collected between two dispatches of the learner",
    "training.average_from": "env step from which average.safetensors keeps the weight average of the evaluated policies; 0: none",
    "training.policy_ema_steps": "> 0: the policy evaluated and saved is a moving average of the actor over about "
                                 "this many env steps; 0: the online actor, as in TD3",
    "training.snapshot_every": "> 0: the policy an evaluation would take is also saved, unevaluated, every this many env steps",
    "training.learner_threads": "threads JAX's CPU backend computes the learner with; 0: JAX's choice, one per core",
    "training.preset": "name of the preset the config came from, for the record",
}


def validation_rules() -> dict[str, list[str]]:
    """Each key's rules as validate() words them (rules that name another key show its default)."""
    rules: dict[str, list[str]] = {}
    validate(TD3Config(), check=lambda ok, key, rule, value: rules.setdefault(key, []).append(rule))
    return rules


def read_toml_file(path: str | Path) -> dict[str, Any]:
    """A config file's TOML as a dict, or one ConfigError line saying what is wrong with the file."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory; give a .toml file")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def env_id_of(path: str | Path) -> str:
    """The task a config file names, read without building its config: a run trained with a switch
    since removed (its file refused by from_toml) still tells which task it trained, for its reports."""
    env = read_toml_file(path).get("env", {})
    env_id = env.get("id", EnvConfig.id) if isinstance(env, dict) else None
    if not isinstance(env_id, str):
        raise ConfigError(f"{path}: 'env.id' must be a string, got {env_id!r}")
    return env_id


def preset_names() -> list[str]:
    folder = resources.files("td3walker.presets")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def parse_override(text: str) -> tuple[str, Any]:
    """Split ``section.key=value`` and parse the value as a TOML literal when it is one."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {text}: expected SECTION.KEY=VALUE, e.g. algorithm.tau=0.01")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word, such as a schedule or env id
    return key.strip(), value


def _coerce(key: str, value: Any, type_name: Any, source: str) -> Any:
    type_name = type_name if isinstance(type_name, str) else type_name.__name__
    if isinstance(value, str) and type_name != "str":
        # values from --set arrive as text when they were not TOML literals
        lowered = value.lower()
        if type_name == "bool" and lowered in ("true", "false"):
            return lowered == "true"
        raise ConfigError(f"{source}: '{key}' must be {_article(type_name)}, got '{value}'")
    if type_name == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, got {value!r}")
        return value
    if type_name == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{source}: '{key}' must be an integer, got {value!r}")
        return value
    if type_name == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}")
        return float(value)
    if type_name == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
        return value
    raise AssertionError(f"unhandled config type {type_name}")


def _check_removed(key: str, value: Any, source: str) -> None:
    """A removed switch is accepted at its old default (files written before it went), else refused."""
    default = REMOVED_KEYS[key]
    if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, (int, float)) or value != default:
        toml = lambda v: str(v).lower() if isinstance(v, bool) else repr(v)  # noqa: E731  as the file says it
        raise ConfigError(f"{source}: '{key}' was removed from td3walker (measured no better; see docs/tried.md): "
                          f"drop it, or set it to {toml(default)}, got {toml(value)}")


def _article(type_name: str) -> str:
    return {"int": "an integer", "float": "a number", "bool": "true or false"}.get(type_name, type_name)


def _check(ok: bool, key: str, rule: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"'{key}' must be {rule}, got {value!r}")


def validate(config: TD3Config, check=_check) -> None:
    """Check every range; raise ConfigError naming the first key that is out of it (``check``:
    what applies each rule; validation_rules() passes one that records them)."""
    env, alg, noise, tr = config.env, config.algorithm, config.noise, config.training
    check(bool(env.id), "env.id", "a gymnasium env id", env.id)
    check(not (env.timeout_terminal and env.terminal_on_fall_only), "env.timeout_terminal",
          "false with env.terminal_on_fall_only (only a failure is terminal, or a time-out is too)", env.timeout_terminal)
    check(0.0 <= alg.gamma <= 1.0, "algorithm.gamma", "in [0, 1]", alg.gamma)
    check(0.0 < alg.tau <= 1.0, "algorithm.tau", "in (0, 1]", alg.tau)
    check(alg.actor_lr > 0, "algorithm.actor_lr", "positive", alg.actor_lr)
    check(alg.critic_lr > 0, "algorithm.critic_lr", "positive", alg.critic_lr)
    check(alg.batch_size >= 1, "algorithm.batch_size", ">= 1", alg.batch_size)
    check(alg.target_noise >= 0, "algorithm.target_noise", ">= 0", alg.target_noise)
    check(alg.target_noise_clip >= 0, "algorithm.target_noise_clip", ">= 0", alg.target_noise_clip)
    check(alg.policy_delay >= 1, "algorithm.policy_delay", ">= 1", alg.policy_delay)
    check(alg.hidden_width >= 1, "algorithm.hidden_width", ">= 1", alg.hidden_width)
    check(alg.hidden_depth >= 1, "algorithm.hidden_depth", ">= 1", alg.hidden_depth)
    check(alg.replay_size >= alg.batch_size, "algorithm.replay_size", f">= batch_size ({alg.batch_size})", alg.replay_size)
    check(alg.learning_starts >= alg.batch_size, "algorithm.learning_starts", f">= batch_size ({alg.batch_size})", alg.learning_starts)
    check(alg.updates_per_step > 0, "algorithm.updates_per_step", "positive", alg.updates_per_step)
    check(alg.lr_decay_from >= 0, "algorithm.lr_decay_from", ">= 0 (0: constant learning rates)", alg.lr_decay_from)
    check(alg.lr_decay_steps >= 1, "algorithm.lr_decay_steps", ">= 1", alg.lr_decay_steps)
    check(0.0 <= alg.lr_final_fraction <= 1.0, "algorithm.lr_final_fraction", "in [0, 1]", alg.lr_final_fraction)
    check(noise.schedule in NOISE_SCHEDULES, "noise.schedule", f"one of {', '.join(NOISE_SCHEDULES)}", noise.schedule)
    check(noise.sigma >= 0, "noise.sigma", ">= 0", noise.sigma)
    check(noise.sigma_final >= 0, "noise.sigma_final", ">= 0", noise.sigma_final)
    check(noise.decay_steps >= 1, "noise.decay_steps", ">= 1", noise.decay_steps)
    check(0.0 < noise.decay_rate <= 1.0, "noise.decay_rate", "in (0, 1]", noise.decay_rate)
    check(noise.schedule != "exponential" or noise.sigma_final <= noise.sigma, "noise.sigma_final",
          f"<= noise.sigma ({noise.sigma}) with the exponential schedule, which decays down to it", noise.sigma_final)
    check(tr.total_steps >= 1, "training.total_steps", ">= 1", tr.total_steps)
    check(tr.time_limit >= 0, "training.time_limit", ">= 0 seconds (0: none)", tr.time_limit)
    check(0 <= tr.seed < 2**32, "training.seed", "in [0, 2**32)", tr.seed)  # what a JAX key holds
    check(tr.eval_every >= 0, "training.eval_every", ">= 0 (0 turns evaluation off)", tr.eval_every)
    check(tr.eval_episodes >= 1, "training.eval_episodes", ">= 1", tr.eval_episodes)
    check(tr.checkpoint_every >= 0, "training.checkpoint_every", ">= 0", tr.checkpoint_every)
    check(tr.chunk_size >= 1, "training.chunk_size", ">= 1", tr.chunk_size)
    check(tr.average_from >= 0, "training.average_from", ">= 0 (0: no average)", tr.average_from)
    check(tr.average_from == 0 or tr.eval_every > 0, "training.average_from",
          "0 when training.eval_every is 0 (it averages the evaluated policies; set "
          "training.average_from = 0 too)", tr.average_from)
    check(tr.policy_ema_steps >= 0, "training.policy_ema_steps", ">= 0 (0: the online actor)", tr.policy_ema_steps)
    check(tr.snapshot_every >= 0, "training.snapshot_every", ">= 0 (0: no snapshots)", tr.snapshot_every)
    check(tr.learner_threads >= 0, "training.learner_threads", ">= 0 (0: one per core, JAX's choice)", tr.learner_threads)
    for section in fields(config):  # no setting is meant to be infinite or NaN
        table = getattr(config, section.name)
        for key in fields(table):
            value = getattr(table, key.name)
            if isinstance(value, float):
                check(math.isfinite(value), f"{section.name}.{key.name}", "a finite number", value)

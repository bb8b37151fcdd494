import dataclasses
from pathlib import Path

import pytest

from td3walker.config import DESCRIPTIONS, TD3Config, parse_override, preset_names, validation_rules
from td3walker.errors import ConfigError


def test_presets_exist_and_differ_as_documented():
    assert set(preset_names()) >= {"walker", "hardcore", "walker-baseline"}
    walker, hardcore, base = (TD3Config.preset(n) for n in ("walker", "hardcore", "walker-baseline"))
    assert walker.env.id == "BipedalWalker-v3" and walker.algorithm.hidden_width == 120
    assert walker.env.fall_reward == -1.0 and walker.env.terminal_on_fall_only
    assert walker.noise.schedule == "linear" and walker.noise.sigma > walker.noise.sigma_final
    assert hardcore.env.id == "BipedalWalkerHardcore-v3" and hardcore.algorithm.hidden_width == 190
    assert hardcore.env.fall_reward == -1.0 and hardcore.env.terminal_on_fall_only
    plus = TD3Config.preset("hardcore-plus")  # the faithful preset plus switches, batches of 128, a longer budget
    assert plus.algorithm.hidden_width == 256 and plus.algorithm.critic_layer_norm and plus.algorithm.batch_size == 128
    faithful = plus.override("training.average_from", 0).override("algorithm.hidden_width", 190)
    assert plus.algorithm.actor_layer_norm and not hardcore.algorithm.actor_layer_norm
    faithful = faithful.override("algorithm.critic_layer_norm", False).override("algorithm.batch_size", 256)
    faithful = faithful.override("algorithm.actor_layer_norm", False)
    assert plus.env.fall_reward == -10.0  # measured better than the paper's -1 on hardcore (docs/benchmarks.md)
    faithful = faithful.override("env.fall_reward", -1.0)
    faithful = faithful.override("training.total_steps", 2_000_000)
    assert faithful.override("training.preset", "hardcore") == hardcore
    assert hardcore.training.average_from == 0 and plus.training.average_from == 1_500_000
    assert base.env.fall_reward == -100.0 and not base.env.terminal_on_fall_only
    assert base.noise.schedule == "constant"
    assert base.algorithm == walker.algorithm  # only the improvements differ
    assert walker.training.preset == "walker"
    v3_plus = TD3Config.preset("walker-plus")  # `walker` plus the shipped v3 policy's recipe
    assert v3_plus.algorithm.gamma == 0.97 and v3_plus.training.average_from == 230_000
    as_walker = v3_plus.override("algorithm.gamma", 0.99).override("training.average_from", 0)
    assert as_walker.override("training.preset", "walker") == walker
    fast = TD3Config.preset("walker-fast")  # `walker` with faster targets, a shorter noise decay, an averaged actor,
    # layer-normed critics updated 3 times per env step on batches of 128, a fall at -10
    assert fast.algorithm.tau == 0.05 and fast.noise.decay_steps == 60_000 and fast.training.policy_ema_steps == 1280
    assert fast.algorithm.critic_layer_norm and fast.algorithm.batch_size == 128
    assert fast.algorithm.updates_per_step == 3.0 and fast.env.fall_reward == -10.0
    as_walker = fast
    for key, value in (("algorithm.tau", 0.005), ("noise.decay_steps", 150_000), ("training.policy_ema_steps", 0),
                       ("algorithm.critic_layer_norm", False), ("algorithm.batch_size", 256),
                       ("algorithm.updates_per_step", 1.0), ("env.fall_reward", -1.0)):
        as_walker = as_walker.override(key, value)
    assert as_walker.override("training.preset", "walker") == walker


def test_walker_fast_is_the_recipe_its_ten_seeds_measured():
    """The preset trains what benchmarks/sweep-runs/walker-fast-seeds measured, but for the seed."""
    runs = sorted((Path(__file__).parent.parent / "benchmarks" / "sweep-runs" / "walker-fast-seeds").glob("*-seed*"))
    assert len(runs) == 10
    for run in runs:
        measured = TD3Config.from_toml(run / "config.toml")
        assert TD3Config.preset("walker-fast").override("training.seed", measured.training.seed) == measured


def test_toml_round_trip(tmp_path):
    config = TD3Config.preset("hardcore").override("algorithm.tau", 0.02)
    path = tmp_path / "c.toml"
    path.write_text(config.to_toml())
    assert TD3Config.from_toml(path) == config


def test_file_merges_over_base(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[algorithm]\nbatch_size = 128\n[noise]\nschedule = 'exponential'\n")
    config = TD3Config.from_toml(path, base=TD3Config.preset("walker"))
    assert config.algorithm.batch_size == 128 and config.noise.schedule == "exponential"
    assert config.algorithm.hidden_width == 120  # untouched keys keep the preset's value


@pytest.mark.parametrize("text, key, value", [
    ("algorithm.tau=0.01", "algorithm.tau", 0.01),
    ("training.total_steps=5000", "training.total_steps", 5000),
    ("env.terminal_on_fall_only=false", "env.terminal_on_fall_only", False),
    ("noise.schedule=exponential", "noise.schedule", "exponential"),
    ("env.id=Pendulum-v1", "env.id", "Pendulum-v1"),
])
def test_overrides_parse_and_apply(text, key, value):
    config = TD3Config().override(*parse_override(text))
    section, name = key.split(".")
    assert getattr(getattr(config, section), name) == value


def test_int_accepted_for_float_and_integral_float_for_int():
    config = TD3Config().override("algorithm.tau", 1).override("training.total_steps", 2e4)
    assert config.algorithm.tau == 1.0 and isinstance(config.algorithm.tau, float)
    assert config.training.total_steps == 20000 and isinstance(config.training.total_steps, int)


@pytest.mark.parametrize("text, message", [
    ("algorithm.nope=1", "unknown key 'algorithm.nope'"),
    ("nosection.tau=1", "unknown section 'nosection'"),
    ("tau=1", "SECTION.KEY=VALUE"),
    ("algorithm.tau", "SECTION.KEY=VALUE"),
    ("algorithm.tau=fast", "'algorithm.tau' must be a number"),
    ("algorithm.batch_size=2.5", "'algorithm.batch_size' must be an integer"),
    ("env.terminal_on_fall_only=1", "'env.terminal_on_fall_only' must be true or false"),
    ("algorithm.tau=0", "'algorithm.tau' must be in (0, 1]"),
    ("algorithm.gamma=1.5", "'algorithm.gamma' must be in [0, 1]"),
    ("algorithm.batch_size=0", "'algorithm.batch_size' must be >= 1"),
    ("noise.schedule=cosine", "'noise.schedule' must be one of constant, linear, exponential"),
    ("training.eval_every=-1", "'training.eval_every' must be >= 0"),
    ("algorithm.replay_size=10", "'algorithm.replay_size' must be >= batch_size"),
    ("env.fall_reward=nan", "'env.fall_reward' must be a finite number"),
    ("algorithm.updates_per_step=inf", "'algorithm.updates_per_step' must be a finite number"),
    ("algorithm.critic_lr=inf", "'algorithm.critic_lr' must be a finite number"),
    ("noise.sigma=inf", "'noise.sigma' must be a finite number"),
    ("training.seed=4294967296", "'training.seed' must be in [0, 2**32)"),
])
def test_bad_values_name_the_key(text, message):
    with pytest.raises(ConfigError) as info:
        TD3Config().override(*parse_override(text))
    assert message in str(info.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        TD3Config.from_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[algorithm\ntau = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        TD3Config.from_toml(bad)
    bad.write_text("[algorithm]\nlearning_rate = 0.1\n")
    with pytest.raises(ConfigError, match="unknown key 'algorithm.learning_rate'"):
        TD3Config.from_toml(bad)
    bad.write_text("algorithm = 3\n")
    with pytest.raises(ConfigError, match="must be a table"):
        TD3Config.from_toml(bad)


def test_unknown_preset():
    with pytest.raises(ConfigError, match="unknown preset 'walkr'.*walker"):
        TD3Config.preset("walkr")


def test_config_is_frozen_and_override_returns_a_new_one():
    import dataclasses

    config = TD3Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.algorithm.tau = 0.1
    changed = config.override("algorithm.tau", 0.1)
    assert changed.algorithm.tau == 0.1 and config.algorithm.tau == 0.005


@pytest.mark.parametrize("key, default, other", [
    ("env.reward_scale", 1.0, 5.0), ("env.obs_history", 1, 4), ("algorithm.keep_successes_every", 1, 5),
    ("algorithm.fork_model_width", 0, 256), ("algorithm.fork_fade_return", 300.0, 200.0), ("algorithm.n_step", 1, 3),
    ("algorithm.reset_every", 0, 20_000), ("algorithm.simba_critics", False, True), ("algorithm.simba_critics", False, 0),
    ("algorithm.lap", False, True), ("noise.beta", 0.0, 1.0)])
def test_a_removed_switch_loads_at_its_old_default_and_is_refused_otherwise(tmp_path, key, default, other):
    """Config files written before a switch was removed carry it at its default: they still load,
    to the same config; any other value names the key and what to do."""
    section, name = key.split(".")
    toml = lambda v: str(v).lower() if isinstance(v, bool) else repr(v)  # noqa: E731
    path = tmp_path / "old.toml"
    path.write_text(f"[{section}]\n{name} = {toml(default)}\n")
    assert TD3Config.from_toml(path) == TD3Config()
    path.write_text(f"[{section}]\n{name} = {toml(other)}\n")
    with pytest.raises(ConfigError, match=f"'{key}' was removed from td3walker .*set it to {toml(default)}, got {toml(other)}"):
        TD3Config.from_toml(path)
    with pytest.raises(ConfigError, match=f"'{key}' was removed"):
        TD3Config().override(key, other)


def test_every_key_has_one_description_and_no_stale_one():
    """DESCRIPTIONS feeds the config reference: a new key without its line, or a line left by a
    removed key, fails here."""
    config = TD3Config()
    keys = {f"{section.name}.{key.name}" for section in dataclasses.fields(config)
            for key in dataclasses.fields(getattr(config, section.name))}
    assert set(DESCRIPTIONS) == keys
    assert all(text.strip() and "\n" not in text for text in DESCRIPTIONS.values())


def test_validation_rules_are_the_rules_validate_applies():
    """validation_rules() records validate()'s rules without applying them: each named key is a
    real one and its words are those of the error for a value out of range."""
    rules = validation_rules()
    assert set(rules) <= set(DESCRIPTIONS)
    assert rules["algorithm.tau"][0] == "in (0, 1]"
    assert rules["noise.schedule"] == ["one of constant, linear, exponential"]
    with pytest.raises(ConfigError, match=r"'algorithm.tau' must be in \(0, 1\], got 0.0"):
        TD3Config().override("algorithm.tau", 0.0)


def test_a_run_trained_with_a_removed_switch_still_tells_its_task(tmp_path):
    """Reports need only the task: a run's file that sets a removed switch is refused whole, its env.id still read."""
    from td3walker.config import env_id_of

    path = tmp_path / "config.toml"
    path.write_text('[env]\nid = "Pendulum-v1"\n[algorithm]\nsimba_critics = true\n')
    with pytest.raises(ConfigError, match="'algorithm.simba_critics' was removed"):
        TD3Config.from_toml(path)
    assert env_id_of(path) == "Pendulum-v1"
    path.write_text("[algorithm]\ntau = 0.01\n")
    assert env_id_of(path) == TD3Config().env.id  # the default task, as from_toml reads it
    for text, error in (('env = "x"\n', "'env.id' must be a string"), ("[env]\nid = 3\n", "'env.id' must be a string"),
                        ("[env\n", "not valid TOML")):
        path.write_text(text)
        with pytest.raises(ConfigError, match=error):
            env_id_of(path)
    with pytest.raises(ConfigError, match="not found"):
        env_id_of(tmp_path / "none.toml")


def test_settings_that_depend_on_each_other_change_together_in_any_order():
    """Each --set is checked once all are in: turning evaluations off with the average off is one change."""
    from td3walker.cli import build_parser, train_config

    for order in (["training.eval_every=0", "training.average_from=0"],
                  ["training.average_from=0", "training.eval_every=0"]):
        argv = ["train", "--preset", "hardcore-plus"] + [word for text in order for word in ("--set", text)]
        config = train_config(build_parser().parse_args(argv))
        assert (config.training.eval_every, config.training.average_from) == (0, 0)
    config = TD3Config.preset("hardcore-plus").overrides([("algorithm.tau", 0.01), ("algorithm.tau", 0.02)])
    assert config.algorithm.tau == 0.02  # a later one wins
    with pytest.raises(ConfigError, match="'training.average_from' must be 0 when training.eval_every is 0"):
        TD3Config.preset("hardcore-plus").overrides([("training.eval_every", 0)])

"""The collector on real episodes: what it hands the replay buffer (the training reward, a terminal
flag on a failure only, the step's own next observation) and what it logs (the true return)."""

import numpy as np
import pytest

from td3walker import TD3Config
from td3walker.collect import Collector
from td3walker.counters import Counters


def collect_episodes(config: TD3Config, steps: int):
    """``steps`` env steps of uniformly random actions (learning never starts): the rows stored, in
    order, and each ended episode's logged row with the index of its last stored row."""
    collector, counters, ended = Collector(config), Counters(), []
    collector.reset(seed=config.training.seed)
    rows = {name: [] for name in ("obs", "action", "reward", "next_obs", "terminal")}
    size = config.training.chunk_size
    while counters.env_steps < steps:
        chunk = collector.collect(size, lambda obs: None, counters,
                                  lambda row: ended.append((row, counters.env_steps - 1)))
        for name in rows:
            rows[name].append(getattr(chunk, name))
    collector.close()
    return {name: np.concatenate(parts) for name, parts in rows.items()}, ended


@pytest.mark.parametrize("env_id, failure", [("BipedalWalker-v3", "fell"), ("LunarLanderContinuous-v3", "fell")])
def test_a_failure_is_stored_terminal_with_the_training_reward_and_logged_with_the_true_one(env_id, failure):
    config = TD3Config.preset("walker" if env_id.startswith("Bipedal") else "lunar")
    config = config.override("algorithm.learning_starts", 10**6).override("training.seed", 3)
    rows, ended = collect_episodes(config, 1536)
    failed = [(row, last) for row, last in ended if row[failure]]
    assert failed, "random actions never failed"
    terminal_rows = np.flatnonzero(rows["terminal"])
    assert sorted(last for _, last in failed) == list(terminal_rows)  # terminal exactly where a failure ended
    for row, last in failed:
        assert rows["reward"][last] == -1.0  # the failure's -100 replaced, in training only
        first = last - row["length"] + 1
        stored = float(rows["reward"][first:last + 1].astype(np.float64).sum())
        assert row["training_return"] == pytest.approx(stored, abs=1e-3)
        assert row["return"] == pytest.approx(stored - (-1.0) + (-100.0), abs=1e-3)  # the env paid -100 for it
    # within an episode, each row's observation is the row before's next one; across an episode's end
    # it is the new episode's first, not the last row's next observation
    ends = {last for _, last in ended}
    for i in range(len(rows["obs"]) - 1):
        same = np.array_equal(rows["obs"][i + 1], rows["next_obs"][i])
        assert same != (i in ends), i


def test_a_time_out_is_stored_as_not_terminal():
    config = TD3Config.preset("td3").override("env.id", "Pendulum-v1").override("algorithm.learning_starts", 10**6)
    rows, ended = collect_episodes(config, 448)
    assert [last for _, last in ended] == [199, 399]  # two 200-step episodes, ended by the time limit
    assert not rows["terminal"].any()
    assert not np.array_equal(rows["obs"][200], rows["next_obs"][199])

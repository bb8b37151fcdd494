"""The paper's training wrappers on real gymnasium BipedalWalker episodes."""

import numpy as np
import pytest

from td3walker.envs import GOAL_X, make_env
from td3walker.errors import EnvError


def run_random(env, seed, max_steps=2000):
    """Random actions until the episode ends; returns the last step."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for t in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4))
        if terminated or truncated:
            return t + 1, reward, terminated, truncated, info
    raise AssertionError("episode did not end")


def force_goal(env, seed=0):
    """Move the whole walker past the finish line, then take one step."""
    env.reset(seed=seed)
    walker = env.unwrapped
    dx = GOAL_X + 1 - walker.hull.position[0]
    for body in [walker.hull] + walker.legs:
        body.position = (body.position[0] + dx, body.position[1])
    return env.step(np.zeros(4))


FALL_SEED, TIMEOUT_SEED = 0, 2  # random actions from these seeds fall / survive 1600 steps


@pytest.mark.parametrize("terminal_on_fall_only", [False, True])
def test_fall_is_terminal_and_penalty_replaced(terminal_on_fall_only):
    env = make_env("BipedalWalker-v3", fall_reward=-1.0, terminal_on_fall_only=terminal_on_fall_only)
    _, reward, terminated, truncated, info = run_random(env, FALL_SEED)
    assert info["fell"] and not info["reached_goal"]
    assert info["true_reward"] == -100.0 and reward == -1.0
    assert terminated and not truncated


def test_leaving_the_course_backwards_is_a_fall():
    env = make_env("BipedalWalker-v3", fall_reward=-1.0, terminal_on_fall_only=True)
    env.reset(seed=0)
    walker = env.unwrapped
    dx = -1 - walker.hull.position[0]  # the whole walker to x = -1, behind the start, upright
    for body in [walker.hull] + walker.legs:
        body.position = (body.position[0] + dx, body.position[1])
    _, reward, terminated, truncated, info = env.step(np.zeros(4))
    assert not walker.game_over  # so it is the position that counts, as in gymnasium
    assert info["fell"] and not info["reached_goal"] and terminated and not truncated
    assert info["true_reward"] == -100.0 and reward == -1.0


def test_unmodified_env_keeps_true_reward_and_termination():
    env = make_env("BipedalWalker-v3")
    _, reward, terminated, _, info = run_random(env, FALL_SEED)
    assert info["fell"] and reward == -100.0 and terminated
    _, _, terminated, _, info = force_goal(env)
    assert info["reached_goal"] and terminated  # gymnasium: the goal is terminal


def test_goal_is_not_terminal_with_terminal_on_fall_only():
    env = make_env("BipedalWalker-v3", terminal_on_fall_only=True)
    _, reward, terminated, truncated, info = force_goal(env)
    assert info["reached_goal"] and not info["fell"]
    assert not terminated and truncated
    assert reward == info["true_reward"]


def test_timeout_is_truncated_not_terminal():
    env = make_env("BipedalWalker-v3", fall_reward=-1.0, terminal_on_fall_only=True)
    length, reward, terminated, truncated, info = run_random(env, TIMEOUT_SEED)
    assert length == 1600 and truncated and not terminated
    assert not info["fell"] and not info["reached_goal"]
    assert reward == info["true_reward"]  # a non-fall reward is never changed


def test_hardcore_registered_id_has_2000_step_limit():
    env = make_env("BipedalWalkerHardcore-v3")
    assert env.spec.max_episode_steps == 2000
    assert env.unwrapped.hardcore


def test_fall_reward_alone_leaves_termination_alone():
    env = make_env("BipedalWalker-v3", fall_reward=-1.0)
    _, reward, terminated, _, info = force_goal(env)
    assert terminated and info["reached_goal"] and reward == info["true_reward"]


def test_unknown_env_and_walker_only_switches_are_clear_errors():
    with pytest.raises(EnvError, match="NoSuchEnv-v0"):
        make_env("NoSuchEnv-v0")
    with pytest.raises(EnvError, match="need a task whose failure td3walker knows"):
        make_env("Pendulum-v1", fall_reward=-1.0)
    with pytest.raises(EnvError, match="continuous"):
        make_env("CartPole-v1")
    env = make_env("Pendulum-v1")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert info["fell"] is False and info["reached_goal"] is False


def test_an_episode_depends_on_its_seed_and_actions_only():
    # gymnasium keeps one Box2D world per env: without a new world each episode, after these
    # two episodes the same seed and actions gave another first observation
    used, fresh = make_env("BipedalWalker-v3"), make_env("BipedalWalker-v3")
    for seed in (0, 1):
        run_random(used, seed)
    actions = 0.3 * np.random.default_rng(7).uniform(-1, 1, (300, 4))
    obs_a, _ = used.reset(seed=7)
    obs_b, _ = fresh.reset(seed=7)
    for t, action in enumerate(actions):
        np.testing.assert_array_equal(obs_a, obs_b, err_msg=f"step {t}")
        obs_a, reward_a, end_a, _, _ = used.step(action)
        obs_b, reward_b, end_b, _, _ = fresh.step(action)
        assert (reward_a, end_a) == (reward_b, end_b)
        if end_a:
            break
    assert t >= 40, "the episode ended too soon to show anything"

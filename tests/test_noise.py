import numpy as np
import pytest

from td3walker.collect import Collector
from td3walker.config import NoiseConfig, TD3Config
from td3walker.counters import Counters
from td3walker.noise import exploration_sigma


def test_constant():
    noise = NoiseConfig(schedule="constant", sigma=0.3)
    assert exploration_sigma(noise, 0, 0) == 0.3
    assert exploration_sigma(noise, 10**6, 5000) == 0.3


def test_linear_per_step_to_floor():
    noise = NoiseConfig(schedule="linear", sigma=0.2, sigma_final=0.02, decay_steps=1000)
    assert exploration_sigma(noise, -50, 0) == pytest.approx(0.2)  # before learning starts
    assert exploration_sigma(noise, 0, 0) == pytest.approx(0.2)
    assert exploration_sigma(noise, 500, 99) == pytest.approx(0.11)
    assert exploration_sigma(noise, 1000, 0) == pytest.approx(0.02)
    assert exploration_sigma(noise, 10**6, 0) == pytest.approx(0.02)
    steps = np.arange(0, 1200, 7)
    values = [exploration_sigma(noise, int(s), 0) for s in steps]
    assert all(a >= b for a, b in zip(values, values[1:]))


def test_exponential_per_episode_to_floor():
    noise = NoiseConfig(schedule="exponential", sigma=0.2, sigma_final=0.05, decay_rate=0.9)
    assert exploration_sigma(noise, 12345, 0) == pytest.approx(0.2)
    assert exploration_sigma(noise, 0, 3) == pytest.approx(0.2 * 0.9 ** 3)
    assert exploration_sigma(noise, 0, 1000) == pytest.approx(0.05)
    assert exploration_sigma(noise, 10**6, 3) == exploration_sigma(noise, 0, 3)  # steps do not matter


def collected_actions(sigma: float, steps: int, actor) -> np.ndarray:
    """The actions a real Collector takes on Pendulum-v1 (actions in [-2, 2]) once learning has started."""
    config = TD3Config.preset("td3").override("env.id", "Pendulum-v1").override("noise.sigma", sigma)
    collector, counters = Collector(config), Counters(env_steps=config.algorithm.learning_starts)
    collector.reset(seed=0)
    chunk = config.training.chunk_size
    return np.concatenate([collector.collect(chunk, actor, counters, lambda row: None).action[:, 0]
                           for _ in range(steps // chunk)])


def test_the_exploration_noise_is_gaussian_in_units_of_the_action_half_range_around_the_actor():
    actions = collected_actions(0.3, 4000, lambda obs: np.array([0.5], np.float32))
    assert abs(actions.mean() - 0.5) < 0.04 and abs(actions.std() - 0.3 * 2) < 0.03  # sigma x half-range 2
    assert abs(((actions - 0.5) ** 4).mean() / actions.var() ** 2 - 3) < 0.3  # a normal's kurtosis
    exact = collected_actions(0.0, 200, lambda obs: np.array([0.5], np.float32))
    assert (exact == np.float32(0.5)).all()  # no noise: the actor's own action
    clipped = collected_actions(0.5, 2000, lambda obs: np.array([1.8], np.float32))
    assert clipped.max() == 2.0 and clipped.min() >= -2.0 and (clipped == 2.0).mean() > 0.3

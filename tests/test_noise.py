import numpy as np
import pytest

from td3walker.config import NoiseConfig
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


def spectrum_slope(x):
    """Slope of log power against log frequency, over the sequences' rows (numpy's FFT)."""
    power = (np.abs(np.fft.rfft(x, axis=-1)) ** 2).mean(axis=0)[1:]
    freqs = np.fft.rfftfreq(x.shape[-1])[1:]
    return np.polyfit(np.log(freqs), np.log(power), 1)[0]


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_episode_noise_is_unit_variance_with_power_falling_as_one_over_f_to_the_beta(beta):
    from td3walker.noise import episode_noise

    rng = np.random.default_rng(7)
    rows = np.stack([episode_noise(beta, 1600, 4, rng) for _ in range(64)])  # 64 episodes
    assert rows.shape == (64, 1600, 4)
    assert abs(rows.std(axis=1).mean() - 1.0) < (0.05 if beta < 2 else 0.25)  # red noise wanders: looser
    slope = spectrum_slope(rows.transpose(0, 2, 1).reshape(-1, 1600))
    assert abs(slope + beta) < 0.1, slope
    lag1 = np.mean([np.corrcoef(r[:-1, 0], r[1:, 0])[0, 1] for r in rows])
    assert (lag1 < 0.1) if beta == 0 else (lag1 > (0.6 if beta == 1 else 0.95)), lag1
    again = episode_noise(beta, 1600, 4, np.random.default_rng(7))
    np.testing.assert_array_equal(again, rows[0])  # the generator fixes it

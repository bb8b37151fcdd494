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

"""Exploration-noise schedules: the sigma of the Gaussian added to the actor's action.

Sigma is in units of the action half-range. ``linear`` decays per env step (counted from
the first learning step) to ``sigma_final``; ``exponential`` multiplies by ``decay_rate``
at the end of every episode, down to ``sigma_final``; ``constant`` stays at ``sigma``.

``beta`` colours the noise (not in the paper; Eberhard et al., "Pink Noise Is All You Need",
ICLR 2023): 0 is the paper's Gaussian, drawn afresh every step; beta > 0 draws each
episode's noise at its start as one unit-variance Gaussian sequence per action dimension
whose power falls as 1/f^beta (1: pink, 2: red, like Brownian motion), so that consecutive
steps push the same way for a while.
"""

from __future__ import annotations

import colorednoise
import numpy as np

from td3walker.config import NoiseConfig


def exploration_sigma(noise: NoiseConfig, learning_steps: int, episodes: int) -> float:
    """Sigma after ``learning_steps`` env steps since learning started and ``episodes``
    finished episodes since then."""
    if noise.schedule == "constant":
        return noise.sigma
    if noise.schedule == "linear":
        progress = min(max(learning_steps, 0) / noise.decay_steps, 1.0)
        return noise.sigma + progress * (noise.sigma_final - noise.sigma)
    if noise.schedule == "exponential":
        return max(noise.sigma * noise.decay_rate ** max(episodes, 0), noise.sigma_final)
    raise ValueError(f"unknown noise schedule {noise.schedule!r}")


def episode_noise(beta: float, steps: int, act_dim: int, rng: np.random.Generator) -> np.ndarray:
    """One episode's coloured noise, ``steps`` rows of ``act_dim``, unit variance (times sigma
    at each step)."""
    return colorednoise.powerlaw_psd_gaussian(beta, (act_dim, steps), random_state=rng).T.copy()

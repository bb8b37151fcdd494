"""Exploration-noise schedules: the sigma of the Gaussian added to the actor's action.

Sigma is in units of the action half-range. ``linear`` decays per env step (counted from
the first learning step) to ``sigma_final``; ``exponential`` multiplies by ``decay_rate``
at the end of every episode, down to ``sigma_final``; ``constant`` stays at ``sigma``.
"""

from __future__ import annotations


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

"""The training loop's counters: one dataclass, saved in every checkpoint and restored whole."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from td3walker.errors import CheckpointError


@dataclass
class Counters:
    env_steps: int = 0
    episodes: int = 0  # episodes ended
    learning_episodes: int = 0  # episodes ended after learning started (the exponential noise counts them)
    updates_dispatched: int = 0  # critic updates sent to the learner
    best_eval: float | None = None  # the best evaluation's mean so far
    last_return: float | None = None  # the true return of the last episode ended
    wall_seconds: float = 0.0  # the run's clock when these were taken

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, saved: dict, source: str) -> Counters:
        """The counters a checkpoint saved (other keys, the collector's, are left alone)."""
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [name for name in names if name not in saved]
        if missing:
            raise CheckpointError(f"{source}: corrupt checkpoint metadata (missing {', '.join(missing)})")
        return cls(**{name: saved[name] for name in names})

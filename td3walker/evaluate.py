"""Deterministic evaluation on the unmodified env and its true reward."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from td3walker.envs import env_sizes, make_env, outcome_reader
from td3walker.errors import PolicyFileError, TD3WalkerError

# Seeds of periodic evaluations during training: far from the training env's seed.
EVAL_SEED_OFFSET = 1_000_000


def training_eval_seed(training_seed: int) -> int:
    """The seed of the first episode of every evaluation in a run trained with ``training_seed``."""
    return EVAL_SEED_OFFSET + 1000 * training_seed


@dataclass(frozen=True)
class EvalResult:
    """Each episode's true return, length and outcome, with their mean, std, min, max and rates."""

    env_id: str
    seed: int
    returns: tuple[float, ...]
    lengths: tuple[int, ...]
    fell: tuple[bool, ...]  # the task's failure: a walker's fall, a lander's crash
    reached_goal: tuple[bool, ...]  # its success: the end of the course, a landing at rest
    outcome_names: tuple[str, str] | None = ("falls", "goals")  # what they are called (None: the task has neither)

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def min(self) -> float:
        return float(np.min(self.returns))

    @property
    def max(self) -> float:
        return float(np.max(self.returns))

    @property
    def fall_rate(self) -> float:
        return float(np.mean(self.fell))

    @property
    def goal_rate(self) -> float:
        return float(np.mean(self.reached_goal))

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))

    def summary(self) -> dict:
        rates = {} if self.outcome_names is None else {"fall_rate": self.fall_rate, "goal_rate": self.goal_rate}
        return {"env_id": self.env_id, "episodes": self.episodes, "seed": self.seed, "mean": self.mean,
                "std": self.std, "min": self.min, "max": self.max, **rates, "mean_length": self.mean_length}


def percent(share: float) -> str:
    """A share of episodes in whole percent, or to a tenth where that would round an episode away (1 in 200: 0.5%)."""
    return f"{share:.0%}" if round(float(share) * 100, 6).is_integer() else f"{share:.1%}"


def check_policy_fits(policy, env, env_id: str) -> None:
    obs_dim, act_dim, _, _ = env_sizes(env)
    if (policy.obs_dim, policy.act_dim) != (obs_dim, act_dim):
        raise PolicyFileError(f"policy takes {policy.obs_dim} observations and gives {policy.act_dim} actions, "
                              f"but '{env_id}' has {obs_dim} and {act_dim}")


def run_episodes(act: Callable[[np.ndarray], np.ndarray], env_id: str, episodes: int, seed: int,
                 on_frame: Callable[[int, object], None] | None = None, policy=None,
                 on_episode_end: Callable[[int, object], None] | None = None) -> EvalResult:
    """Play ``episodes`` episodes, episode i reset with seed ``seed + i``; sum the true reward.
    With ``policy`` (a ``Policy``), its sizes are checked against the env. ``on_episode_end(i, env)`` is called when
    episode i has ended, before the next reset, to read the env's final state."""
    env = make_env(env_id, render_mode="rgb_array" if on_frame else None)
    try:
        if policy is not None:
            check_policy_fits(policy, env, env_id)
        returns, lengths, fell, goal = [], [], [], []
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            total, length, done, info = 0.0, 0, False, {}
            while not done:
                if on_frame is not None and i == 0:
                    on_frame(length, env)
                action = act(obs)
                if not np.isfinite(action).all():  # NaN would reach the physics engine and crash it
                    raise PolicyFileError(f"the policy gave a non-finite action in episode {i} (seed {seed + i}), "
                                          f"step {length}: its weights are corrupt")
                obs, _, terminated, truncated, info = env.step(action)
                total += info["true_reward"]
                length += 1
                done = terminated or truncated
            if on_frame is not None and i == 0:
                on_frame(length, env)
            returns.append(total)
            lengths.append(length)
            fell.append(info["fell"])
            goal.append(info["reached_goal"])
            if on_episode_end is not None:
                on_episode_end(i, env)
        known = outcome_reader(env)
        return EvalResult(env_id, seed, tuple(returns), tuple(lengths), tuple(fell), tuple(goal),
                          known[1] if known else None)
    finally:
        env.close()


class VideoRecorder:
    """Collects every ``frame_skip``-th rendered frame of an episode and writes MP4 or GIF
    (by the file's suffix) at real-time speed."""

    SUFFIXES = (".mp4", ".gif")

    def __init__(self, path: str | Path, frame_skip: int = 2):
        self.path = Path(path)
        if self.path.suffix.lower() not in self.SUFFIXES:
            raise TD3WalkerError(f"video file must end in .mp4 or .gif, got '{self.path.name}'")
        if not self.path.parent.is_dir():
            raise TD3WalkerError(f"folder for the video does not exist: {self.path.parent}")
        existed = self.path.exists()
        try:  # before the episode is played, not after
            with open(self.path, "ab"):
                pass
        except OSError as exc:
            raise TD3WalkerError(f"cannot write the video {self.path}: {exc.strerror or exc}") from None
        if not existed:
            self.path.unlink()
        self.frame_skip = frame_skip
        self.frames: list[np.ndarray] = []
        self.fps = 50

    def __call__(self, step: int, env) -> None:
        self.fps = env.metadata.get("render_fps", 50)
        if step % self.frame_skip == 0:
            self.frames.append(env.render())

    def write(self) -> Path:
        import imageio.v2 as imageio

        fps = self.fps / self.frame_skip
        try:
            if self.path.suffix.lower() == ".gif":
                imageio.mimsave(self.path, self.frames, duration=1000 / fps, loop=0)
            else:
                imageio.mimsave(self.path, self.frames, fps=fps, macro_block_size=8)
        except OSError as exc:
            raise TD3WalkerError(f"cannot write the video {self.path}: {exc.strerror or exc}") from None
        return self.path


def evaluate_policy(policy, env_id: str | None = None, episodes: int = 10, seed: int = 0,
                    video: str | Path | None = None) -> EvalResult:
    """Evaluate a ``Policy`` (deterministic actions) on ``env_id`` (default: the policy's own env);
    with ``video``, the first episode is also recorded to that MP4 or GIF file."""
    env_id = env_id or policy.env_id
    if not env_id:
        raise PolicyFileError("the policy file names no env: give one (--env ID on the command line, env_id in Python)")
    if episodes < 1:
        raise TD3WalkerError(f"episodes must be >= 1, got {episodes}")
    recorder = VideoRecorder(video) if video is not None else None
    result = run_episodes(policy, env_id, episodes, seed, on_frame=recorder, policy=policy)
    if recorder is not None:
        recorder.write()
    return result

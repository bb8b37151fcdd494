"""The functions ``td3walker`` exports; each resolves its arguments and calls one module."""

from __future__ import annotations

from pathlib import Path

from td3walker.config import TD3Config
from td3walker.errors import PolicyFileError, TD3WalkerError
from td3walker.evaluate import EvalResult, evaluate_policy
from td3walker.policy import Policy, load_policy_file
from td3walker.train import BEST_NAME, POLICY_NAME, RunResult
from td3walker.train import train as _train


def train(config: TD3Config | None = None, run_dir: str | Path | None = None, progress: bool = False,
          tensorboard: bool = True) -> RunResult:
    """Train on ``config`` (default: the ``walker`` preset)."""
    return _train(config or TD3Config.preset("walker"), run_dir, progress, tensorboard)


def policy_path(path: str | Path) -> Path:
    """A policy file itself, or a run directory's best policy (its final one if it has no best)."""
    path = Path(path)
    if path.is_dir():
        for name in (BEST_NAME, POLICY_NAME):
            if (path / name).is_file():
                return path / name
        raise PolicyFileError(f"run directory {path} holds no {BEST_NAME} or {POLICY_NAME}")
    if not path.exists():
        raise PolicyFileError(f"policy not found: {path} (give a .safetensors policy file or a run directory)")
    return path


def load_policy(path: str | Path) -> Policy:
    return load_policy_file(policy_path(path))


def evaluate(policy: Policy | str | Path, env_id: str | None = None, episodes: int = 10, seed: int = 0) -> EvalResult:
    """Mean, std, min, max of the true return, fall and goal rate over ``episodes`` deterministic
    episodes; episode i is reset with seed ``seed + i``."""
    if not isinstance(policy, Policy):
        policy = load_policy(policy)
    if episodes < 1:
        raise TD3WalkerError(f"episodes must be >= 1, got {episodes}")
    return evaluate_policy(policy, env_id, episodes, seed)

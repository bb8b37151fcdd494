"""The functions ``td3walker`` exports; each resolves its arguments and calls one module."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from td3walker.config import DEFAULT_PRESET, TD3Config
from td3walker.errors import PolicyFileError, TD3WalkerError
from td3walker.evaluate import EvalResult, evaluate_policy
from td3walker.policy import (AVERAGE_NAME, BEST_NAME, POLICY_NAME, Ensemble, Policy, average_evaluated_policies,
                              load_policy_file)

if TYPE_CHECKING:
    from td3walker.loop import RunResult

# td3walker.loop (and with it JAX) is imported only to train: acting, evaluating and the
# demo need numpy and gymnasium alone.


def train(config: TD3Config | None = None, run_dir: str | Path | None = None, progress: bool = False,
          tensorboard: bool = True) -> RunResult:
    """Train on ``config`` (default: the ``walker`` preset)."""
    from td3walker.loop import train as train_loop

    return train_loop(config or TD3Config.preset(DEFAULT_PRESET), run_dir, progress, tensorboard)


def resume(run_dir: str | Path, total_steps: int | None = None, progress: bool = False,
           tensorboard: bool = True) -> RunResult:
    """Continue a run from its last checkpoint; ``total_steps`` may extend its budget."""
    from td3walker.loop import resume as resume_loop

    return resume_loop(run_dir, total_steps, progress, tensorboard)


def restart(run_dir: str | Path, progress: bool = False, tensorboard: bool = True) -> RunResult:
    """Start again, from its config, a run that was stopped before its first checkpoint."""
    from td3walker.loop import restart as restart_loop

    return restart_loop(run_dir, progress, tensorboard)


def branch(source: str | Path, run_dir: str | Path, changes: dict[str, object] | None = None,
           config_file: str | Path | None = None, progress: bool = False, tensorboard: bool = True) -> RunResult:
    """Continue ``source`` from its last checkpoint in the new directory ``run_dir`` with some
    settings changed, e.g. ``{"algorithm.actor_lr": 3e-4, "training.total_steps": 3_000_000}``;
    ``source`` is left as it is."""
    from td3walker.loop import branch as branch_loop

    return branch_loop(source, run_dir, list((changes or {}).items()), config_file, progress, tensorboard)


SHIPPED_POLICIES = {
    "BipedalWalker-v3": "bipedalwalker-v3.safetensors",
    "BipedalWalkerHardcore-v3": "bipedalwalkerhardcore-v3.safetensors",
    "LunarLanderContinuous-v3": "lunarlandercontinuous-v3.safetensors",
}


def shipped_policy_path(env_id: str) -> Path:
    """The pretrained policy shipped in ``td3walker/policies`` for ``env_id``."""
    name = SHIPPED_POLICIES.get(env_id)
    path = Path(str(resources.files("td3walker.policies").joinpath(name))) if name else None
    if path is None or not path.is_file():
        have = [e for e, n in SHIPPED_POLICIES.items()
                if resources.files("td3walker.policies").joinpath(n).is_file()]
        raise PolicyFileError(f"no shipped policy for '{env_id}' (shipped: {', '.join(have) or 'none'})")
    return path


# what a run directory stands for, the first that exists: the average its recipe asked for
# (training.average_from), else its best policy by evaluation, else its final policy
RUN_POLICIES = (AVERAGE_NAME, BEST_NAME, POLICY_NAME)


def run_policy(run_dir: Path) -> Path | None:
    """The policy file ``run_dir`` stands for (RUN_POLICIES' first that exists), or None."""
    return next((run_dir / name for name in RUN_POLICIES if (run_dir / name).is_file()), None)


def policy_path(path: str | Path) -> Path:
    """A policy file itself, a run directory's policy (its ``average.safetensors`` if training kept
    one, else its best, else its final one), or, given an env id such as ``BipedalWalker-v3``, the
    policy shipped for it."""
    if not Path(path).exists() and str(path) in SHIPPED_POLICIES:
        return shipped_policy_path(str(path))
    path = Path(path)
    if path.is_dir():
        found = run_policy(path)
        if found is None:
            raise PolicyFileError(f"run directory {path} holds no {' or '.join(RUN_POLICIES)}")
        return found
    if not path.exists():
        raise PolicyFileError(f"policy not found: {path} (give a .safetensors policy file, a run directory "
                              f"or an env id with a shipped policy: {', '.join(SHIPPED_POLICIES)})")
    return path


def load_policy(path: str | Path) -> Policy:
    """A policy file, a run directory, or an env id with a shipped policy."""
    return load_policy_file(policy_path(path))


def average(run_dir: str | Path, from_step: int = 0, to_step: int | None = None) -> Policy:
    """The weight average of the policies ``run_dir`` evaluated at env steps ``from_step`` to
    ``to_step`` (both included; default: to the last). See ``policy.average_policies``."""
    return average_evaluated_policies(run_dir, from_step, to_step)


def evaluate(policy: Policy | Ensemble | str | Path, env_id: str | None = None, episodes: int = 10, seed: int = 0,
             video: str | Path | None = None) -> EvalResult:
    """Mean, std, min, max of the true return, fall and goal rate over ``episodes`` deterministic
    episodes; episode i is reset with seed ``seed + i``. ``video`` records the first episode."""
    if not isinstance(policy, (Policy, Ensemble)):
        policy = load_policy(policy)
    return evaluate_policy(policy, env_id, episodes, seed, video)


def compare(policies: list[str | Path], env_id: str | None = None, episodes: int = 100, seed: int = 0):
    """Every policy on the same ``episodes`` fresh episodes (seeds ``seed`` and up), with each one's
    paired difference to the first: a list of ``td3walker.comparison.Compared``. A policy is a file, a
    run directory, an env id, ``"RUN_DIR@FROM:TO"`` (that window of its evaluated policies, averaged), or
    ``"A+B+..."`` (the mean action of those policies: an ensemble)."""
    from td3walker.comparison import compare as compare_policies

    if episodes < 1:
        raise TD3WalkerError(f"episodes must be >= 1, got {episodes}", argument="episodes")
    return compare_policies([str(p) for p in policies], env_id, episodes, seed)


def report(run_dir: str | Path, thresholds: list[float] | None = None, snapshots: bool = False,
           windows=()):
    """When the run first evaluated at or above each threshold (default on the walkers: 250, 280,
    300) and how well it held it: a ``td3walker.reports.RunReport``. ``snapshots``: also on its
    snapshots, played on its own evaluation episodes. ``windows``: (after, until] spans of env
    steps (until None: to the end), each with its evaluations' mean and its training falls."""
    from td3walker.reports import report_run

    return report_run(run_dir, thresholds, snapshots, windows)


def export_onnx(policy: Policy | str | Path, path: str | Path) -> Path:
    """Write ``policy`` (or the policy at that path, run directory or env id) as an ONNX model."""
    from td3walker.export import export_onnx as write_onnx

    return write_onnx(policy if isinstance(policy, Policy) else load_policy(policy), path)

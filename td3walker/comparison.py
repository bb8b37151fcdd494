"""Policies side by side on the same fresh episodes, with each one's paired difference to the first.

Playing every policy on the same terrain (episode i reset with seed ``seed + i``) makes the
difference of two means far more precise than either mean: the hard courses are hard for all.
A policy is a file, a run directory, an env id (its shipped policy), a run's window of
evaluated policies averaged, written ``RUN_DIR@FROM:TO`` (``td3walker average``), or the mean
action of several of those, written ``A+B+...`` (an ensemble).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from pathlib import Path

from td3walker.errors import TD3WalkerError
from td3walker.evaluate import EvalResult, evaluate_policy
from td3walker.policy import Ensemble, Policy, average_evaluated_policies


@dataclass(frozen=True)
class Compared:
    """One policy of a comparison: its result and its paired difference to the first policy."""

    name: str
    result: EvalResult
    difference: float | None  # mean of (its return - the first's), episode by episode; None for the first
    stderr: float | None  # the standard error of that paired difference

    def summary(self) -> dict:
        return dict(self.result.summary(), policy=self.name, difference=self.difference, stderr=self.stderr)


def resolve(spec: str) -> tuple[str, Policy | Ensemble]:
    """(name, policy) for a policy file, run directory, env id, ``RUN_DIR@FROM:TO``, or ``A+B+...``
    (the mean action of those; a path that exists is a path, even with a '+' in it)."""
    if "+" in spec and not Path(spec).exists():
        parts = spec.split("+")
        if "" in parts:
            raise TD3WalkerError(f"'{spec}': an ensemble is two or more policies joined by '+', "
                                 f"e.g. a.safetensors+b.safetensors")
        return f"{spec} (mean action of {len(parts)})", Ensemble([resolve_one(part)[1] for part in parts])
    return resolve_one(spec)


def resolve_one(spec: str) -> tuple[str, Policy]:
    """(name, policy) for a policy file, run directory, env id, or ``RUN_DIR@FROM:TO``."""
    from td3walker.api import load_policy

    if "@" not in spec:
        return spec, load_policy(spec)
    run_dir, _, window = spec.rpartition("@")
    start, sep, end = window.partition(":")
    if not sep or not start.isdigit() or not (end.isdigit() or end == ""):
        raise TD3WalkerError(f"'{spec}': a window of evaluated policies is RUN_DIR@FROM:TO, e.g. runs/a@1000000:2000000")
    if not Path(run_dir).is_dir():
        raise TD3WalkerError(f"'{spec}': no run directory {run_dir}")
    averaged = average_evaluated_policies(run_dir, int(start), int(end) if end else None)
    steps = averaged.metadata["averaged_steps"]
    return f"{spec} (average of {len(steps)})", averaged


def paired(returns: tuple[float, ...], reference: tuple[float, ...]) -> tuple[float, float | None]:
    """Mean of returns[i] - reference[i] and its standard error (None from one episode)."""
    diffs = [a - b for a, b in zip(returns, reference)]
    if len(diffs) < 2:
        return diffs[0], None
    return statistics.mean(diffs), statistics.stdev(diffs) / math.sqrt(len(diffs))


def compare(specs: list[str], env_id: str | None = None, episodes: int = 100, seed: int = 0) -> list[Compared]:
    """Every policy of ``specs`` on the same ``episodes`` deterministic episodes of the true reward."""
    if not specs:
        raise TD3WalkerError("give at least one policy to compare")
    policies = [resolve(spec) for spec in specs]  # all found before the first is played
    env_id = env_id or policies[0][1].env_id
    compared = []
    for name, policy in policies:
        result = evaluate_policy(policy, env_id, episodes, seed)
        if compared:
            difference, stderr = paired(result.returns, compared[0].result.returns)
        else:
            difference = stderr = None
        compared.append(Compared(name, result, difference, stderr))
    return compared

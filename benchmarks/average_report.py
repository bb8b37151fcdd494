"""Weight averaging against single policies: one run's evaluated policies, averaged over
windows of env steps, played on the same fresh episodes as single policies of that run.

    python benchmarks/average_report.py runs/hardcore-seed0-lr3e-4 \
        --windows 1000000:2000000 1000000:2775000 --single 1200000 --episodes 50
    python benchmarks/average_report.py runs/hardcore-plus-seed1-lr3e-4 \
        --policy BipedalWalkerHardcore-v3 --windows 1000000:2775000 --episodes 100 --seed 9000000

Each window FROM:TO is ``td3walker average RUN_DIR --from-step FROM --to-step TO``; each
``--single`` step is RUN_DIR/eval-policies/step-N.safetensors alone; each ``--policy`` is any
policy file, run dir or env id (its shipped policy), played first. Every policy plays the
same ``--episodes`` deterministic episodes of the true reward, seeds ``--seed`` (default
4,000,000: disjoint from training, the evaluations during training, ship_policy.py's selection
and its card) and up. Prints one markdown table; its last column is each policy's mean
return minus the first policy's, episode by episode on the same terrain, with the standard
error of that paired difference.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ship_policy import step_window  # noqa: E402  (benchmarks/ is on sys.path)

REPORT_SEED = 4_000_000


def main() -> None:
    import td3walker
    from td3walker.errors import TD3WalkerError

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--windows", type=step_window, nargs="+", default=[], metavar="FROM:TO")
    parser.add_argument("--single", type=int, nargs="*", default=[], metavar="STEP",
                        help="also play these evaluated policies alone")
    parser.add_argument("--policy", nargs="*", default=[], metavar="POLICY",
                        help="also play these (policy file, run dir or env id), first")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=REPORT_SEED)
    args = parser.parse_args()
    if args.episodes < 1 or not (args.windows or args.single or args.policy):
        parser.error("give --windows, --single or --policy, and --episodes >= 1")

    try:
        candidates = load_candidates(args, parser)
    except TD3WalkerError as error:
        parser.error(str(error))

    print(f"{args.run_dir}: {args.episodes} episodes, seeds {args.seed}-{args.seed + args.episodes - 1}\n")
    print("| policy | mean +- std | min | falls | goals | minus the first (paired) |")
    print("|---|---|---|---|---|---|")
    first = None
    for name, policy in candidates:
        r = td3walker.evaluate(policy, episodes=args.episodes, seed=args.seed)
        if first is None:
            first = r.returns
        print(f"| {name} | {r.mean:.1f} +- {r.std:.1f} | {r.min:.1f} | {r.fall_rate:.0%} | {r.goal_rate:.0%} "
              f"| {paired_difference(r.returns, first)} |", flush=True)


def load_candidates(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list:
    """(name, policy) for every --policy, --single and --windows, in that order."""
    import td3walker
    from td3walker.policy import evaluated_policy_files

    candidates = [(str(path), td3walker.load_policy(path)) for path in args.policy]
    files = evaluated_policy_files(args.run_dir) if args.single else {}
    for step in args.single:
        if step not in files:
            parser.error(f"--single: {args.run_dir} evaluated no policy at step {step}")
        candidates.append((f"step {step} alone", td3walker.load_policy(files[step])))
    for start, end in args.windows:
        averaged = td3walker.average(args.run_dir, start, end)
        candidates.append((f"average of {averaged.metadata['averaged_policies']} from {start} to {end}", averaged))
    return candidates


def paired_difference(returns: tuple[float, ...], reference: tuple[float, ...]) -> str:
    """Mean of returns[i] - reference[i] +- its standard error ("-" for the reference itself)."""
    if returns is reference:
        return "-"
    diffs = [a - b for a, b in zip(returns, reference)]
    if len(diffs) < 2:
        return f"{diffs[0]:+.1f}"
    return f"{statistics.mean(diffs):+.1f} +- {statistics.stdev(diffs) / math.sqrt(len(diffs)):.1f}"


if __name__ == "__main__":
    main()

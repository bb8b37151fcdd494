"""Milestones of one training run, to set beside a paper's learning curve.

    python benchmarks/curve_report.py runs/hardcore-seed0 [--every 500 | --every-steps 250000] [--fresh 50 --fresh-every 4]

Prints two markdown tables: the first evaluation at or above 250, 280 and 300 (env steps,
episodes, wall hours), and the 100-episode moving average of the true training return every
``--every`` episodes with the env steps and wall hours at that point (the paper's figures
plot the return per episode), or with ``--every-steps N`` at the first episode to end at or past
every N env steps, to set runs whose episodes differ in length side by side at equal budgets.

With ``--fresh N`` it also plays every ``--fresh-every``-th evaluated policy (and the best) of
RUN_DIR/eval-policies/ on N fresh episodes (seeds 3,000,000 and up, the ones
ship_policy.py selects on): the evaluations during training replay the same few seeds every
time, so their best is flattered; this curve is not.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ship_policy import SELECT_SEED, THRESHOLDS, first_row_reaching  # noqa: E402  (benchmarks/ is on sys.path)


def main() -> None:
    import numpy as np

    from td3walker.plots import load_run_curves, moving_average

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--every", type=int, default=500, help="episodes between rows of the second table")
    parser.add_argument("--every-steps", type=int, default=0, metavar="N",
                        help="rows at the first episode ending at or past every N env steps instead")
    parser.add_argument("--fresh", type=int, default=0, metavar="N", help="re-evaluate policies on N fresh episodes")
    parser.add_argument("--fresh-every", type=int, default=4, metavar="K", help="every K-th evaluated policy")
    parser.add_argument("--fresh-from", type=int, default=0, metavar="STEPS",
                        help="only policies evaluated at or after this many env steps")
    args = parser.parse_args()
    if args.every < 1 or args.fresh < 0 or args.fresh_every < 1 or args.every_steps < 0:
        parser.error("--every and --fresh-every must be >= 1, --fresh and --every-steps >= 0")
    episodes, evals = load_run_curves(args.run_dir)
    if not episodes:
        parser.error(f"{args.run_dir} has no finished episode yet")

    print("| first evaluation >= | env steps | episodes | wall hours | eval mean |")
    print("|---|---|---|---|---|")
    for threshold in THRESHOLDS:
        row = first_row_reaching(evals, threshold)
        if row is None:
            print(f"| {threshold} | - | - | - | - |")
        else:
            print(f"| {threshold} | {int(row['env_steps'])} | {int(row['episodes'])} | "
                  f"{row['wall_seconds'] / 3600:.2f} | {row['mean']:.1f} |")
    best = max(evals, key=lambda r: r["mean"]) if evals else None
    if best:
        print(f"\nbest evaluation: {best['mean']:.1f} at {int(best['env_steps'])} env steps "
              f"({int(best['episodes'])} episodes); evaluations: {len(evals)}")

    average = moving_average(np.array([r["return"] for r in episodes]), 100)
    print("\n| episode | env steps | wall hours | 100-episode mean return | falls in those 100 |")
    print("|---|---|---|---|---|")
    if args.every_steps:
        steps = np.array([r["env_steps"] for r in episodes])
        targets = range(args.every_steps, int(steps[-1]) + 1, args.every_steps)
        marks = [int(np.searchsorted(steps, target)) + 1 for target in targets]
    else:
        marks = list(range(args.every, len(episodes) + 1, args.every))
    if not marks or marks[-1] != len(episodes):
        marks.append(len(episodes))
    for n in marks:
        row = episodes[n - 1]
        falls = sum(int(r["fell"]) for r in episodes[max(0, n - 100):n])
        print(f"| {n} | {int(row['env_steps'])} | {row['wall_seconds'] / 3600:.2f} | {average[n - 1]:.1f} | {falls} |")

    if args.fresh:
        fresh_curve(args.run_dir, [r for r in evals if r['env_steps'] >= args.fresh_from], args.fresh,
                    args.fresh_every)


def fresh_curve(run_dir: Path, evals: list[dict], episodes: int, every: int) -> None:
    import td3walker
    from td3walker.policy import eval_policy_path

    if not evals:
        return
    best = max(evals, key=lambda r: r["mean"])
    rows = [r for i, r in enumerate(evals) if (i + 1) % every == 0 or r is best or i == len(evals) - 1]
    print(f"\n| env steps | episodes | wall hours | evaluation in training | {episodes} fresh episodes | falls | goals |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        path = eval_policy_path(run_dir, int(row['env_steps']))
        if not path.exists():
            print(f"| {int(row['env_steps'])} | - | - | {row['mean']:.1f} | (no {path.name}) | - | - |")
            continue
        result = td3walker.evaluate(path, episodes=episodes, seed=SELECT_SEED)
        print(f"| {int(row['env_steps'])} | {int(row['episodes'])} | {row['wall_seconds'] / 3600:.2f} | "
              f"{row['mean']:.1f} | {result.mean:.1f} +- {result.std:.1f} | {result.fall_rate:.0%} | "
              f"{result.goal_rate:.0%} |", flush=True)


if __name__ == "__main__":
    main()

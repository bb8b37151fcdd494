"""The first evaluation >= 300 on a finer grid than a run's own: its snapshots, evaluated afterwards.

    python benchmarks/snapshots.py runs/learning/VARIANT-seed0 runs/learning/VARIANT-seed1 ... [--to 40000]

A run trained with `training.snapshot_every = N` keeps the policy an evaluation would take (the
actor, or its moving average) at the first chunk end at or past every multiple of N, as
snapshots/step-K.safetensors, with the run's clock then; it trains exactly as without them (an
evaluation cuts a chunk, so a finer `eval_every` would change the run). This plays each
snapshot up to --to (default: the run's first own evaluation >= 300, or its last) on the
episodes of the run's own evaluations (the same seeds, its `eval_episodes`), keeps the results
in RUN_DIR/snapshot-evaluations.csv (a snapshot evaluated before is not played again), and
prints per run the first own evaluation >= 300 and the first snapshot >= 300 (with the training
episodes ended by then), with the run's clock at that snapshot plus the seconds its evaluation
took here (when its score would have been known, had training stopped there to evaluate it) and
how many of the later snapshots scored >= 300 too; then the median over the runs of the sooner
of the two (a run with neither counting as later than any).
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from td3walker.config import TD3Config  # noqa: E402
from td3walker.errors import TD3WalkerError  # noqa: E402
from td3walker.logs import read_csv  # noqa: E402
from td3walker.policy import load_policy_file, snapshot_files  # noqa: E402

RESULTS = "snapshot-evaluations.csv"
COLUMNS = ["env_steps", "mean", "std", "min", "fall_rate", "episodes", "run_seconds", "eval_seconds"]
SOLVED = 300.0


def evaluate_snapshot(path: Path, env_id: str, episodes: int, training_seed: int) -> dict:
    from td3walker.evaluate import run_episodes, training_eval_seed

    policy = load_policy_file(path)
    start = time.perf_counter()
    result = run_episodes(policy, env_id, episodes, training_eval_seed(training_seed), policy=policy)
    return {"env_steps": policy.metadata["steps_trained"], "mean": result.mean, "std": result.std, "min": result.min,
            "fall_rate": result.fall_rate, "episodes": result.episodes,
            "run_seconds": policy.metadata["wall_seconds"], "eval_seconds": time.perf_counter() - start}


def first_solved(rows: list[dict]) -> dict | None:
    return next((row for row in sorted(rows, key=lambda r: r["env_steps"]) if row["mean"] >= SOLVED), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    parser.add_argument("--to", type=int, help="the last env step to evaluate snapshots at (default: the run's "
                                               "first own evaluation >= 300, or its last)")
    parser.add_argument("--jobs", type=int, default=2, help="evaluations at once, one process each (default 2)")
    args = parser.parse_args()
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    if args.to is not None and args.to < 1:
        parser.error("--to must be a positive number of env steps")
    runs = []
    for run_dir in args.run_dirs:
        try:
            config = TD3Config.from_toml(run_dir / "config.toml")
            snapshots = snapshot_files(run_dir)
            own = read_csv(run_dir / "evaluations.csv") if (run_dir / "evaluations.csv").exists() else []
        except (TD3WalkerError, OSError) as exc:
            parser.error(f"{run_dir}: {exc}")
        done = {int(row["env_steps"]): row for row in read_csv(run_dir / RESULTS)} if (run_dir / RESULTS).exists() else {}
        solved = first_solved(own)
        last = args.to if args.to is not None else int(solved["env_steps"]) if solved else math.inf
        todo = [path for step, path in snapshots.items() if step <= last and step not in done]
        runs.append((run_dir, config, own, done, todo, last))

    with ProcessPoolExecutor(args.jobs) as pool:
        for run_dir, config, _, done, todo, _ in runs:
            t = config.training
            futures = [pool.submit(evaluate_snapshot, path, config.env.id, t.eval_episodes, t.seed) for path in todo]
            for future in futures:
                row = future.result()
                done[row["env_steps"]] = row
            with (run_dir / RESULTS).open("w", newline="") as f:
                writer = csv.DictWriter(f, COLUMNS)
                writer.writeheader()
                writer.writerows(done[step] for step in sorted(done))

    print(f"| run | first own evaluation >= {SOLVED:.0f} | first snapshot >= {SOLVED:.0f} (mean, falls, episodes) | "
          f"run's clock + evaluation s | later snapshots >= {SOLVED:.0f} | snapshots evaluated |")
    print("|---|---|---|---|---|---|")
    soonest = []
    for run_dir, _, own, done, _, last in runs:
        rows = [row for step, row in done.items() if step <= last]
        solved_own, solved_snap = first_solved(own), first_solved(rows)
        steps = [int(r["env_steps"]) for r in (solved_own, solved_snap) if r]
        soonest.append(min(steps) if steps else math.inf)
        own_cell = f"{int(solved_own['env_steps'])} ({solved_own['mean']:.1f})" if solved_own else "none"
        snap_cell, clock, held = "none", "-", "-"
        if solved_snap:
            step = solved_snap["env_steps"]
            episodes = sum(row["env_steps"] <= step for row in read_csv(run_dir / "episodes.csv"))  # ended by then
            snap_cell = f"{int(step)} ({solved_snap['mean']:.1f}, {solved_snap['fall_rate']:.0%}, {episodes})"
            clock = f"{solved_snap['run_seconds'] + solved_snap['eval_seconds']:.1f}"
            later = [row["mean"] >= SOLVED for row in rows if row["env_steps"] > solved_snap["env_steps"]]
            held = f"{sum(later)} of {len(later)}" if later else "-"
        evaluated = [int(row["env_steps"]) for row in rows]
        span = f"{min(evaluated)}-{max(evaluated)}" if rows else "-"
        print(f"| {run_dir.name} | {own_cell} | {snap_cell} | {clock} | {held} | {len(rows)} ({span}) |")
    median = statistics.median(soonest)
    print(f"\nmedian over {len(runs)} runs of the sooner of the two: {'-' if math.isinf(median) else f'{median:.0f}'} "
          f"env steps ({sum(s < 40_000 for s in soonest)} of {len(runs)} under 40k)")


if __name__ == "__main__":
    main()

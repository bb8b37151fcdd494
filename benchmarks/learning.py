"""Time to solve, stability and the ablation of the paper's three improvements on BipedalWalker-v3.

    python benchmarks/learning.py run --variants walker --seeds 0 1 2 3 4 --jobs 2
    python benchmarks/learning.py run --variants walker-baseline fall-only terminal-only noise-only --seeds 0
    python benchmarks/learning.py run --runs walker:1 walker-baseline:0 --jobs 2   # explicit pairs, in order
    python benchmarks/learning.py report            # table (markdown) and benchmarks/learning.png
    python benchmarks/learning.py report --plot-variants walker walker-gamma-0.97 --out discount.png

`run` trains each (variant, seed) with `td3walker train` into runs/learning/VARIANT-seedN (a
finished run is kept, an interrupted one is resumed from its checkpoint), two at a time with --jobs 2, and copies each run's CSVs to
benchmarks/learning-runs/ so the report can be rebuilt from the repository alone. Every
variant uses the same budget and evaluation (20 deterministic episodes of the true reward
every 10k steps):

- walker: the paper's three improvements (preset `walker`)
- walker-baseline: plain TD3 (preset `walker-baseline`)
- fall-only / terminal-only / noise-only: the baseline plus one improvement.
- walker-actor-lr-3e-4 / walker-fall-10: `walker` with the actor's learning rate at 3e-4
  (reference TD3) or a fall reward of -10: candidate fixes for the reward cliff.
- walker-quick: `walker` with learning from 2k env steps (not 10k) and the exploration noise
  decayed by 60k steps (not 150k): a candidate for solving in fewer steps.
- walker-starts-2k: `walker` with learning from 2k env steps, the noise decay as in `walker`.
- walker-utd2: `walker` with two updates per env step (not one): another candidate for
  solving in fewer steps, at the cost of update time.
- walker-gamma-0.98 / walker-gamma-0.97: `walker` with a discount of 0.98 (RL Zoo's value for
  TD3 on BipedalWalker) or 0.97, not 0.99: a shorter horizon, candidates for solving in fewer
  steps and for a higher return.
- walker-ln / walker-ln-utd2 / walker-ln-utd4: layer-normed critics, with 1, 2 or 4 updates per env step.
- walker-tau-0.02 / walker-tau-0.05: `walker` with a target rate of 0.02 or 0.05 (not 0.005).
- walker-tau-0.02-decay-60k / walker-tau-0.05-decay-60k: tau 0.02 or 0.05 with the exploration
  noise decayed by 60k steps (not 150k); the second is the preset `walker-fast` without its
  moving average of the actor (`training.policy_ema_steps`).
  walker-tau-0.05-decay-40k: tau 0.05, the noise decayed by 40k.
- walker-tau-0.02-then-0.005: tau 0.02 for the first 50k steps, then a branch of it with tau 0.005
  (the first part is trained into runs/learning/first-parts/; the branch's logs hold both parts).
- walker-tau-0.02-utd2-b128: tau 0.02 with two updates per env step on batches of 128 (not one
  of 256), about the same compute per env step.
- fast-starts-2k / fast-sigma-0.1 / fast-delay-1 / fast-tau-0.1 / fast-fall-10 / fast-fall-30:
  `walker-fast` with learning from 2k env steps, exploration noise from 0.1 (not 0.2), an actor
  update after every critic update, a target rate of 0.1, or a fall reward of -10 or -30: short
  screens (60k steps, 3-5 seeds) for the goal of a median first 300 under 40k env steps.
- walker-fast-ema: the preset `walker-fast`, whose evaluated and saved policy is the moving
  average of its actor over about 1,280 env steps (`training.policy_ema_steps`); it trains
  exactly as walker-tau-0.05-decay-60k, so the two are compared seed by seed.
- fast-ema-starts-2k / fast-ema-sigma-0.1: two of the screens again on `walker-fast` as it is now
  (with the moving average).
- fast-critic-lr-2e-3 / fast-target-noise-0.1 / fast-batch-512 / fast-gamma-0.98 / fast-utd1.5 /
  fast-ln / fast-ln-utd1.5 / fast-ln-utd1.5-decay-40k / fast-ln-utd1.5-fall-10: `walker-fast`
  with a critic learning rate of 2e-3, target smoothing noise 0.1, batches of 512, a discount of
  0.98, 1.5 updates per env step, layer-normed critics, both, or both with the noise decayed by
  40k or a fall reward of -10: screens (50k steps).
- fast-ln-fall-10: `walker-fast` with layer-normed critics and a fall reward of -10 at one
  update per env step (fast-ln-utd1.5-fall-10 without its extra half update, for wall time).
- fast-ln-utd1.5-fall-10-vjp: fast-ln-utd1.5-fall-10 again after the layer norm's gradient was
  written out (commit 2b289a8; the same function to float rounding, so every run takes another course).
- fast-ln-b128-utd3-fall-10: fast-ln-utd1.5-fall-10 with twice the updates per env step on
  batches of 128 (not 256): more gradient steps for about the same update time per env step.
- fast-ln-utd1.5-fall-10-snap / fast-ln-b128-utd3-fall-10-snap: those two again, keeping a
  snapshot of the policy every 2,500 env steps (`training.snapshot_every`, which leaves training
  as it is), for `benchmarks/snapshots.py` to find the first 300 on a 2.5k grid.
- walker-fast-eval-5k: `walker-fast` evaluated every 5k env steps instead of 10k (its chunks are
  cut at every evaluation, so its runs are not those of walker-fast-ema).

`report` prints, per run: env steps, episodes and wall seconds to the first evaluation with
mean >= 300; best and final evaluation; the share of evaluations >= 300 after the first one
and the worst evaluation after it (stability: the "reward cliff"); and per variant the medians
(of the steps to 300 over all its runs, an unsolved run counting as the latest; of the rest over
its solved runs). It plots the evaluation curves overlaid.
"""

from __future__ import annotations

import argparse
import math
import shutil
import statistics
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "runs" / "learning"
KEPT = ROOT / "benchmarks" / "learning-runs"

WALKER_NOISE = ["noise.schedule=linear", "noise.sigma=0.2", "noise.sigma_final=0.02", "noise.decay_steps=150000"]
ONLINE_ACTOR = ["training.policy_ema_steps=0"]  # walker-fast as it was before its moving average
LN_UTD_1_5 = ["algorithm.critic_layer_norm=true", "algorithm.updates_per_step=1.5"]
LN_B128_UTD_3 = ["algorithm.critic_layer_norm=true", "algorithm.updates_per_step=3", "algorithm.batch_size=128"]
SNAPSHOTS_2_5K = "training.snapshot_every=2500"
VARIANTS = {
    "walker": ("walker", []),
    "walker-baseline": ("walker-baseline", []),
    "fall-only": ("walker-baseline", ["env.fall_reward=-1.0"]),
    "terminal-only": ("walker-baseline", ["env.terminal_on_fall_only=true"]),
    "noise-only": ("walker-baseline", WALKER_NOISE),
    # candidate fixes for the reward cliff (evaluations that drop after the first >= 300)
    "walker-actor-lr-3e-4": ("walker", ["algorithm.actor_lr=3e-4"]),
    "walker-fall-10": ("walker", ["env.fall_reward=-10.0"]),
    # a candidate for a shorter time to solve
    "walker-quick": ("walker", ["algorithm.learning_starts=2000", "noise.decay_steps=60000"]),
    "walker-utd2": ("walker", ["algorithm.updates_per_step=2"]),
    "walker-gamma-0.98": ("walker", ["algorithm.gamma=0.98"]),
    "walker-gamma-0.97": ("walker", ["algorithm.gamma=0.97"]),
    # layer-normed critics, alone and with 2 or 4 updates per env step (which they are said to make stable)
    "walker-ln": ("walker", ["algorithm.critic_layer_norm=true"]),
    "walker-ln-utd2": ("walker", ["algorithm.critic_layer_norm=true", "algorithm.updates_per_step=2"]),
    "walker-ln-utd4": ("walker", ["algorithm.critic_layer_norm=true", "algorithm.updates_per_step=4"]),
    # learning from 2k env steps instead of 10k, alone (walker-quick also shortened the noise decay)
    "walker-starts-2k": ("walker", ["algorithm.learning_starts=2000"]),
    # faster-moving targets (TD3-FORK's tau): values propagate in fewer updates
    "walker-tau-0.02": ("walker", ["algorithm.tau=0.02"]),
    "walker-tau-0.05": ("walker", ["algorithm.tau=0.05"]),
    # tau 0.02 finds a slow ~290 walk by 50k with sigma still 0.15: decay the noise by 60k too
    "walker-tau-0.02-decay-60k": ("walker", ["algorithm.tau=0.02", "noise.decay_steps=60000"]),
    # the next: `walker-fast` less its moving average of the actor
    "walker-tau-0.05-decay-60k": ("walker", ["algorithm.tau=0.05", "noise.decay_steps=60000"]),
    # tau 0.05 with decay-60k evaluates ~295-300 by 40k on some seeds: decay by 40k
    "walker-tau-0.05-decay-40k": ("walker", ["algorithm.tau=0.05", "noise.decay_steps=40000"]),
    # or find the walk with tau 0.02 and refine it with the paper's slow targets (a branch, below)
    "walker-tau-0.02-then-0.005": ("walker", ["algorithm.tau=0.02"]),
    # twice the updates at half the batch: about the same update time per env step
    "walker-tau-0.02-utd2-b128": ("walker", ["algorithm.tau=0.02", "algorithm.updates_per_step=2",
                                             "algorithm.batch_size=128"]),
    # screens on top of walker-fast (as it was when they ran: the online actor evaluated) for the
    # goal of a median first 300 under 40k env steps
    "fast-starts-2k": ("walker-fast", ONLINE_ACTOR + ["algorithm.learning_starts=2000"]),
    "fast-sigma-0.1": ("walker-fast", ONLINE_ACTOR + ["noise.sigma=0.1"]),
    "fast-delay-1": ("walker-fast", ONLINE_ACTOR + ["algorithm.policy_delay=1"]),
    "fast-tau-0.1": ("walker-fast", ONLINE_ACTOR + ["algorithm.tau=0.1"]),
    "fast-fall-10": ("walker-fast", ONLINE_ACTOR + ["env.fall_reward=-10.0"]),
    "fast-fall-30": ("walker-fast", ONLINE_ACTOR + ["env.fall_reward=-30.0"]),
    # walker-fast evaluating (and saving) the moving average of its actor over ~1,280 env steps
    "walker-fast-ema": ("walker-fast", ["training.policy_ema_steps=1280"]),
    # and the same screens with the moving average (walker-fast as it is now)
    "fast-ema-starts-2k": ("walker-fast", ["algorithm.learning_starts=2000"]),
    "fast-ema-sigma-0.1": ("walker-fast", ["noise.sigma=0.1"]),
    # more one-setting screens on walker-fast (with its moving average), 50k steps
    "fast-critic-lr-2e-3": ("walker-fast", ["algorithm.critic_lr=2e-3"]),
    "fast-target-noise-0.1": ("walker-fast", ["algorithm.target_noise=0.1"]),
    "fast-batch-512": ("walker-fast", ["algorithm.batch_size=512"]),
    "fast-gamma-0.98": ("walker-fast", ["algorithm.gamma=0.98"]),
    "fast-ln-utd1.5": ("walker-fast", LN_UTD_1_5),
    "fast-utd1.5": ("walker-fast", ["algorithm.updates_per_step=1.5"]),
    "fast-ln": ("walker-fast", ["algorithm.critic_layer_norm=true"]),
    "fast-ln-utd1.5-decay-40k": ("walker-fast", LN_UTD_1_5 + ["noise.decay_steps=40000"]),
    "fast-ln-utd1.5-fall-10": ("walker-fast", LN_UTD_1_5 + ["env.fall_reward=-10.0"]),
    "fast-ln-fall-10": ("walker-fast", ["algorithm.critic_layer_norm=true", "env.fall_reward=-10.0"]),
    # the same settings as fast-ln-utd1.5-fall-10, trained after 2b289a8 (the layer norm's written-out
    # gradient): equal to float rounding, so other runs
    "fast-ln-utd1.5-fall-10-vjp": ("walker-fast", LN_UTD_1_5 + ["env.fall_reward=-10.0"]),
    # twice the candidate's updates per env step on half its batch: more gradient steps for about
    # the same update time per env step (1.54 ms per update at batch 256 with layer norm, 0.86 at 128)
    "fast-ln-b128-utd3-fall-10": ("walker-fast", LN_B128_UTD_3 + ["env.fall_reward=-10.0"]),
    # the same runs as fast-ln-utd1.5-fall-10-vjp and fast-ln-b128-utd3-fall-10 (snapshots leave
    # training as it is), keeping a snapshot every 2,500 env steps for benchmarks/snapshots.py
    "fast-ln-utd1.5-fall-10-snap": ("walker-fast", LN_UTD_1_5 + ["env.fall_reward=-10.0", SNAPSHOTS_2_5K]),
    "fast-ln-b128-utd3-fall-10-snap": ("walker-fast", LN_B128_UTD_3 + ["env.fall_reward=-10.0", SNAPSHOTS_2_5K]),
    # walker-fast evaluated every 5k env steps, not 10k (chunks cut at 5k too, so runs differ from walker-fast-ema)
    "walker-fast-eval-5k": ("walker-fast", ["training.eval_every=5000"]),
}
# variants trained in two parts: to AT env steps as in VARIANTS, then branched (`td3walker train
# --resume FIRST --run-dir RUN`) with these settings changed; the first part is not kept
BRANCHED = {
    "walker-tau-0.02-then-0.005": (50_000, ["algorithm.tau=0.005"]),
}


def train_one(variant: str, seed: int, steps: int) -> str:
    run_dir = RUNS / f"{variant}-seed{seed}"
    if finished_steps(run_dir) >= steps and (run_dir / "policy.safetensors").exists():
        keep(run_dir)
        return f"{run_dir.name}: kept"
    if variant in BRANCHED and not (run_dir / "checkpoint.safetensors").exists():
        at, changes = BRANCHED[variant]
        first = RUNS / "first-parts" / run_dir.name
        message = f"{first.name} (first part): kept"
        if finished_steps(first) < at:
            message = run_command(train_command(variant, seed, at, first), first)
            if finished_steps(first) < at:
                return message
        shutil.rmtree(run_dir, ignore_errors=True)  # a branch starts in a new directory
        branch = ["td3walker", "train", "--resume", str(first), "--run-dir", str(run_dir), "--steps", str(steps),
                  "--quiet"] + [arg for item in changes for arg in ("--set", item)]
        return message + "\n" + run_command(branch, run_dir)
    return run_command(train_command(variant, seed, steps, run_dir), run_dir)


def train_command(variant: str, seed: int, steps: int, run_dir: Path) -> list[str]:
    """`td3walker train` of VARIANTS[variant] with `seed` for `steps` env steps into run_dir,
    resumed from its checkpoint if it was interrupted."""
    if (run_dir / "checkpoint.safetensors").exists():  # an interrupted run: continue it exactly
        return ["td3walker", "train", "--resume", str(run_dir), "--steps", str(steps), "--quiet"]
    if run_dir.exists():
        shutil.rmtree(run_dir)  # started but never checkpointed: start it again
    preset, overrides = VARIANTS[variant]
    cmd = ["td3walker", "train", "--preset", preset, "--seed", str(seed), "--steps", str(steps),
           "--run-dir", str(run_dir), "--quiet"]
    # the benchmark's evaluation first, so that a variant's own settings (last) win
    for item in ["training.eval_episodes=20", "training.eval_every=10000"] + overrides:
        cmd += ["--set", item]
    return cmd


def run_command(cmd: list[str], run_dir: Path) -> str:
    """Run a training; keep the CSVs of a run under RUNS itself (not of a first part)."""
    out = subprocess.run(cmd, capture_output=True, text=True)
    if run_dir.parent == RUNS:
        keep(run_dir)
    return f"{run_dir.name}: exit {out.returncode}\n{out.stdout}{out.stderr[-2000:]}"


def finished_steps(run_dir: Path) -> int:
    """Env steps of the run's last evaluation (a run ends with one), 0 if none."""
    path = run_dir / "evaluations.csv"
    if not path.exists():
        return 0
    from td3walker.logs import read_csv

    rows = read_csv(path)
    return int(rows[-1]["env_steps"]) if rows else 0


def keep(run_dir: Path) -> None:
    dest = KEPT / run_dir.name
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("config.toml", "episodes.csv", "evaluations.csv", "snapshot-evaluations.csv"):
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, dest / name)


def summarise(run_dir: Path) -> dict:
    """The run's first evaluation >= 300 and how it held, as `td3walker report` computes it."""
    from td3walker.logs import read_run
    from td3walker.reports import milestones

    episodes, evals = read_run(run_dir)
    (solved,) = milestones(evals, [300.0], episodes)
    return {
        "run": run_dir.name,
        "steps_to_300": solved.env_steps,
        "episodes_to_300": solved.episodes,
        "seconds_to_300": solved.wall_seconds,
        "best": max(row["mean"] for row in evals),
        "final": evals[-1]["mean"],
        "final_steps": int(evals[-1]["env_steps"]),
        "stable_share": solved.later_share,
        "worst_after": solved.later_worst,
        "episodes": len(episodes),
    }


def variant_of(run_name: str) -> str:
    """walker-actor-lr-3e-4-seed1 -> walker-actor-lr-3e-4."""
    return run_name.rsplit("-seed", 1)[0]


def fmt(value, pattern="{:.0f}"):
    return "-" if value is None else pattern.format(value)


def report(out_png: Path, plotted: list[str]) -> None:
    from td3walker.plots import plot_runs

    dirs = sorted(d for d in KEPT.iterdir()  # the v3 variants' runs (hardcore runs are kept there too)
                  if (d / "evaluations.csv").exists() and variant_of(d.name) in VARIANTS)
    rows = [summarise(d) for d in dirs]
    print("| run | steps to 300 | episodes to 300 | wall s to 300 | best eval | final eval (steps) | "
          "evals >= 300 after first | worst eval after first |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {fmt(r['steps_to_300'])} | {fmt(r['episodes_to_300'])} | {fmt(r['seconds_to_300'])} | "
              f"{r['best']:.1f} | {r['final']:.1f} ({r['final_steps']}) | {fmt(r['stable_share'], '{:.0%}')} | {fmt(r['worst_after'], '{:.1f}')} |")
    print()
    print("| variant | runs | solved | median steps to 300 (all runs) | range | median episodes | median wall s | "
          "median best | median final | median share >= 300 after first | median worst after first |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for variant in VARIANTS:
        group = [r for r in rows if variant_of(r["run"]) == variant]
        if not group:
            continue
        solved = [r for r in group if r["steps_to_300"] is not None]
        def med(key):  # over the solved runs that have the value (a run solved at its last evaluation has no "after")
            values = [r[key] for r in solved if r[key] is not None]
            return statistics.median(values) if values else None
        steps = [r["steps_to_300"] for r in solved]
        span = f"{min(steps)}-{max(steps)}" if steps else "-"
        # over all the runs, an unsolved one counting as later than any: "-" if half are unsolved
        median_all = statistics.median(steps + [math.inf] * (len(group) - len(solved)))
        print(f"| {variant} | {len(group)} | {len(solved)} | {fmt(None if math.isinf(median_all) else median_all)} | {span} | "
              f"{fmt(med('episodes_to_300'))} | {fmt(med('seconds_to_300'))} | "
              f"{statistics.median(r['best'] for r in group):.1f} | {statistics.median(r['final'] for r in group):.1f} | "
              f"{fmt(med('stable_share'), '{:.0%}')} | {fmt(med('worst_after'), '{:.1f}')} |")
    plot_runs([d for d in dirs if variant_of(d.name) in plotted], out_png, x_axis="env_steps", window=50,
              title="BipedalWalker-v3: td3walker variants")
    print(f"\nplot: {out_png}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run")
    run.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    run.add_argument("--seeds", nargs="+", type=int, default=[0])
    run.add_argument("--steps", type=int, default=300_000)
    run.add_argument("--jobs", type=int, default=1)
    run.add_argument("--runs", nargs="+", metavar="VARIANT:SEED",
                     help="explicit (variant, seed) pairs in this order, instead of --variants x --seeds")
    rep = sub.add_parser("report")
    rep.add_argument("--out", default=str(ROOT / "benchmarks" / "learning.png"))
    rep.add_argument("--plot-variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS),
                     help="the variants whose runs the plot overlays (default: all; the table has all)")
    args = parser.parse_args()
    if args.command == "run":
        jobs = [(v, s) for s in args.seeds for v in args.variants]
        if args.runs:
            jobs = [(item.split(":")[0], int(item.split(":")[1])) for item in args.runs]
            unknown = [v for v, _ in jobs if v not in VARIANTS]
            if unknown:
                parser.error(f"unknown variant(s) {', '.join(unknown)} (known: {', '.join(VARIANTS)})")
        with ThreadPoolExecutor(args.jobs) as pool:
            for message in pool.map(lambda job: train_one(*job, args.steps), jobs):
                print(message, flush=True)
    else:
        report(Path(args.out), args.plot_variants)


if __name__ == "__main__":
    main()

"""Ship a run's best policy in the package, with its model card and training curve.

    python benchmarks/ship_policy.py runs/walker-seed0 --name bipedalwalker-v3 \
        --command "td3walker train --preset walker --seed 0 --run-dir runs/walker-seed0"

Copies RUN_DIR/best.safetensors to td3walker/policies/NAME.safetensors, re-evaluates it on
100 fresh deterministic episodes of the true reward (seeds 2,000,000 and up: disjoint from
the training env's seed and from the evaluations during training, which use 1,000,000 and
up), plots the run's curve to NAME.png and writes the card NAME.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CARD_SEED = 2_000_000


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores ({cpu}), no GPU, Python {platform.python_version()}"


def main() -> None:
    import td3walker
    from td3walker.logs import read_csv
    from td3walker.plots import plot_runs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--name", required=True, help="file stem, e.g. bipedalwalker-v3")
    parser.add_argument("--command", required=True, help="the exact training command, for the card")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--note", default="", help="extra paragraph for the card")
    args = parser.parse_args()

    run = args.run_dir
    policy = td3walker.load_policy(run / "best.safetensors")
    evals = read_csv(run / "evaluations.csv")
    episodes = read_csv(run / "episodes.csv")
    best = max(evals, key=lambda row: row["mean"])
    result = td3walker.evaluate(policy, policy.env_id, episodes=args.episodes, seed=CARD_SEED)

    folder = ROOT / "td3walker" / "policies"
    shutil.copy2(run / "best.safetensors", folder / f"{args.name}.safetensors")
    plot_runs([run], folder / f"{args.name}.png", labels=[args.name], title=f"{policy.env_id}: training of the shipped policy")
    solved = next((row for row in evals if row["mean"] >= 300), None)
    last = episodes[-1]
    final = td3walker.load_policy(run / "policy.safetensors").metadata
    card = f"""# {args.name}: TD3 policy for {policy.env_id}

Deterministic actor (numpy) trained by td3walker. Load it with
`td3walker.load_policy("{policy.env_id}")`, watch it with `td3walker demo --env {policy.env_id}`.

## Evaluation

{args.episodes} deterministic episodes of the unmodified env (true reward), seeds {CARD_SEED}-{CARD_SEED + args.episodes - 1}
(disjoint from the training seed and from the evaluations during training):

| mean +- std | min | max | fall rate | goal rate | mean length |
|---|---|---|---|---|---|
| {result.mean:.1f} +- {result.std:.1f} | {result.min:.1f} | {result.max:.1f} | {result.fall_rate:.0%} | {result.goal_rate:.0%} | {result.mean_length:.0f} |

Reproduce: `td3walker evaluate {policy.env_id} --episodes {args.episodes} --seed {CARD_SEED}`

## Training

- command: `{args.command}`
- preset `{policy.metadata.get('preset')}`, seed {policy.metadata.get('seed')}, network width {policy.layers[0]['w'].shape[1]}
- this policy: the best of the run's evaluations ({int(best['episodes'])} episodes into training,
  {int(best['env_steps'])} env steps, {best['wall_seconds']:.0f} s), scoring {best['mean']:.1f} on that
  {int(policy.metadata.get('eval_episodes', 0))}-episode evaluation
- whole run: {final['steps_trained']} env steps, {final['episodes_trained']} episodes (the last one ended at
  {last['wall_seconds']:.0f} s wall)
- first evaluation >= 300: {f"{int(solved['env_steps'])} env steps, {int(solved['episodes'])} episodes, {solved['wall_seconds']:.0f} s" if solved else "none"}
- machine: {machine()}; card written {datetime.date.today()}

{args.note}

![training curve]({args.name}.png)
"""
    (folder / f"{args.name}.md").write_text(card)
    print(card)


if __name__ == "__main__":
    main()

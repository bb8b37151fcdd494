"""Kill -9 at random moments, resume after each: nothing is lost beyond one checkpoint interval.

    python benchmarks/kill_probe.py [--kills 20] [--seed 0] [--out DIR]

Trains a Pendulum run (checkpoints every 1,000 env steps) while killing it with SIGKILL
at ``--kills`` random moments, resuming it after each; then trains the same config straight
through. Prints, per kill, the env steps checkpointed before and after it and any temporary
file left behind, and at the end whether the killed-and-resumed run's arrays equal the
straight run's, bit for bit.
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    import numpy as np
    from safetensors.numpy import load_file

    import td3walker
    from td3walker import checkpoint

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="where the two runs go (default: a temporary folder)")
    parser.add_argument("--min-seconds", type=float, default=10.0, help="earliest kill after a start")
    parser.add_argument("--max-seconds", type=float, default=40.0, help="latest kill after a start")
    args = parser.parse_args()
    config = td3walker.TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"},
        "algorithm": {"hidden_width": 256, "learning_starts": 1000, "replay_size": 50_000},
        "training": {"total_steps": 40_000, "eval_every": 5000, "eval_episodes": 2, "checkpoint_every": 1000,
                     "chunk_size": 50},
    })
    folder = args.out or Path(tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.toml").write_text(config.to_toml())
    run = folder / "killed"
    rng = random.Random(args.seed)
    command = [sys.executable, "-m", "td3walker.cli", "train", "--quiet"]
    first = ["--config", str(folder / "config.toml"), "--run-dir", str(run)]
    print("| kill | after s | env steps logged at the kill | checkpointed | lost env steps | temporaries left |")
    print("|---|---|---|---|---|---|")
    for kill in range(1, args.kills + 1):
        if (run / checkpoint.CHECKPOINT_NAME).exists():
            how = ["--resume", str(run)]
        else:  # killed before its first checkpoint, or not begun
            how = ["--restart", str(run)] if run.exists() else first
        proc = subprocess.Popen(command + how, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        delay = rng.uniform(args.min_seconds, args.max_seconds)
        time.sleep(delay)
        progress = 0
        if (run / "episodes.csv").exists():
            rows = (run / "episodes.csv").read_text().splitlines()[1:]
            progress = int(rows[-1].split(",")[1]) if rows else 0
        proc.kill()
        proc.wait()
        left = [p.name for p in run.rglob(".*") if "tmp" in p.name]
        saved = checkpoint.read_loop_state(checkpoint.usable(run / checkpoint.CHECKPOINT_NAME))["env_steps"] \
            if (run / checkpoint.CHECKPOINT_NAME).exists() else 0
        print(f"| {kill} | {delay:.1f} | {progress} | {saved} | {max(0, progress - saved)} | "
              f"{', '.join(left) or 'none'} |", flush=True)
        if saved >= config.training.total_steps:
            break
    if checkpoint.read_loop_state(run / checkpoint.CHECKPOINT_NAME)["env_steps"] < config.training.total_steps:
        subprocess.run(command + ["--resume", str(run)], check=True)
    td3walker.train(config, folder / "straight", tensorboard=False)
    a = load_file(str(run / checkpoint.CHECKPOINT_NAME))
    b = load_file(str(folder / "straight" / checkpoint.CHECKPOINT_NAME))
    same = a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    orphans = [p.name for p in run.rglob("*") if "tmp" in p.name]
    print(f"\nkilled-and-resumed run equals the straight run, array for array: {same}; "
          f"temporaries left at the end: {', '.join(orphans) or 'none'}")


if __name__ == "__main__":
    main()

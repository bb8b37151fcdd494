"""Where a hardcore walker falls: the obstacle under or just before it at each fall.

    python benchmarks/falls.py BipedalWalkerHardcore-v3 --episodes 100 --seed 12000000

POLICY is a policy file, a run directory or an env id (its shipped policy). It plays
``--episodes`` deterministic episodes of the true reward (episode i reset with seed
``--seed + i``) and prints one markdown table: how each episode ended (goal, time limit, or a
fall, and then at which obstacle), the count, the share, the mean return and the mean length of
those episodes.

gymnasium's hardcore course has three kinds of obstacle, each built from static boxes: a stump
(a square box of 1 or 2 terrain steps), stairs (3-4 boxes 4 steps wide and 1 high) and a pit
(two walls 1 step wide and 4 deep). A fall is put down to the nearest obstacle box whose span
along the course is within ``--reach`` terrain steps of the hull, else to open ground.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gymnasium.envs.box2d.bipedal_walker import TERRAIN_STEP  # noqa: E402

OBSTACLE_COLOR = (255, 255, 255)  # gymnasium's fill for stump, stair and pit-wall boxes
OUTCOMES = ("goal", "time limit", "fall: stump", "fall: stairs", "fall: pit", "fall: open ground")


def obstacles(walker) -> list[tuple[str, float, float]]:
    """(kind, x_min, x_max) of every obstacle box of the env's current course."""
    found = []
    for body in walker.terrain:
        if tuple(body.color1) != OBSTACLE_COLOR:
            continue
        xs, ys = zip(*body.fixtures[0].shape.vertices)
        width, height = (max(xs) - min(xs)) / TERRAIN_STEP, (max(ys) - min(ys)) / TERRAIN_STEP
        kind = "pit" if height > 3.5 else "stairs" if width > 3.5 else "stump"
        found.append((kind, min(xs), max(xs)))
    return found


def where_it_fell(walker, reach: float) -> str:
    x = walker.hull.position[0]
    best, best_distance = "open ground", reach * TERRAIN_STEP
    for kind, x_min, x_max in obstacles(walker):
        distance = max(x_min - x, x - x_max, 0.0)
        if distance <= best_distance:
            best, best_distance = kind, distance
    return best


def main() -> None:
    import td3walker
    from td3walker.envs import is_bipedal_walker
    from td3walker.errors import TD3WalkerError
    from td3walker.evaluate import run_episodes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="a policy file, run directory or env id")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=12_000_000)
    parser.add_argument("--reach", type=float, default=4.0, help="terrain steps from the hull to an obstacle")
    args = parser.parse_args()
    if args.episodes < 1 or args.reach < 0:
        parser.error("--episodes must be >= 1 and --reach >= 0")

    nearest = {}  # episode -> the obstacle nearest the hull where it ended (read for falls only)

    def record(i: int, env) -> None:
        if not is_bipedal_walker(env):
            parser.error(f"{args.policy} is for {policy.env_id}, not a BipedalWalker")
        nearest[i] = where_it_fell(env.unwrapped, args.reach)

    try:
        policy = td3walker.load_policy(args.policy)
        result = run_episodes(policy, policy.env_id, args.episodes, args.seed, policy=policy, on_episode_end=record)
    except TD3WalkerError as exc:
        parser.error(str(exc))
    returns, lengths = defaultdict(list), defaultdict(list)
    for i, (total, length, goal) in enumerate(zip(result.returns, result.lengths, result.reached_goal)):
        outcome = f"fall: {nearest[i]}" if result.fell[i] else "goal" if goal else "time limit"
        returns[outcome].append(total)
        lengths[outcome].append(length)

    print(f"{args.policy} on {policy.env_id}, {args.episodes} episodes (seeds {args.seed}..{args.seed + args.episodes - 1})\n")
    print("| outcome | episodes | share | mean return | mean length |")
    print("|---|---|---|---|---|")
    for outcome in OUTCOMES:
        values, steps = returns.get(outcome, []), lengths.get(outcome, [])
        mean, length = (f"{np.mean(values):.1f}", f"{np.mean(steps):.0f}") if values else ("-", "-")
        print(f"| {outcome} | {len(values)} | {len(values) / args.episodes:.0%} | {mean} | {length} |")
    print(f"| all | {result.episodes} | 100% | {result.mean:.1f} | {result.mean_length:.0f} |")


if __name__ == "__main__":
    main()

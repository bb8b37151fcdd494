"""How episodes ended: a walker's goal, time limit or fall (on hardcore, where on the course it
fell), a lander's landing, time limit or crash (on its hull, or off the screen).

gymnasium's hardcore course has three kinds of obstacle, each built from static boxes: a
stump (a square box of 1 or 2 terrain steps), stairs (3-4 boxes 4 steps wide and 1 high) and
a pit (two walls 1 step wide and 4 deep). A fall is put down to the nearest obstacle box whose
span along the course is within ``reach`` terrain steps of the hull, else to open ground.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from gymnasium.envs.box2d.bipedal_walker import TERRAIN_STEP, BipedalWalker
from gymnasium.envs.box2d.lunar_lander import LunarLander

from td3walker.envs import lander_outcome, make_env, outcome_reader, walker_outcome
from td3walker.errors import TD3WalkerError
from td3walker.evaluate import EvalResult, run_episodes

OBSTACLE_COLOR = (255, 255, 255)  # gymnasium's fill for stump, stair and pit-wall boxes
WALKER = ("goal", "time limit", "fall")
HARDCORE = ("goal", "time limit", "fall: stump", "fall: stairs", "fall: pit", "fall: open ground")
LANDER = ("landing", "time limit", "crash: on its hull", "crash: off the screen")
REACH = 4.0  # terrain steps from the hull to the obstacle a fall is put down to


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


def where_it_fell(walker, reach: float = REACH) -> str:
    x = walker.hull.position[0]
    best, best_distance = "open ground", reach * TERRAIN_STEP
    for kind, x_min, x_max in obstacles(walker):
        distance = max(x_min - x, x - x_max, 0.0)
        if distance <= best_distance:
            best, best_distance = kind, distance
    return best


def walker_failure(walker: BipedalWalker) -> str:
    return f"fall: {where_it_fell(walker)}" if walker.hardcore else "fall"


def lander_failure(lander: LunarLander) -> str:
    return LANDER[2] if lander.game_over else LANDER[3]  # gymnasium's game_over: its hull touched the moon


# for each task envs.OUTCOMES reads, keyed by its reader: the ways its episodes end (its success, the time
# limit, its failures), and what the failure that just ended an episode is called
ENDINGS = {walker_outcome: (lambda walker: HARDCORE if walker.hardcore else WALKER, walker_failure),
           lander_outcome: (lambda lander: LANDER, lander_failure)}


def endings(env):
    """(the task's outcomes, its failure namer), each called on the unwrapped env; None for a task td3walker
    does not read (not in envs.OUTCOMES)."""
    known = outcome_reader(env)
    return ENDINGS[known[0]] if known else None


def task_endings(env_id: str) -> tuple[tuple[str, ...], Callable[[object], str]] | None:
    """(the ways an episode of ``env_id`` ends, its failure namer), or None for a task td3walker does not read."""
    env = make_env(env_id)
    try:
        known = endings(env)
        return None if known is None else (known[0](env.unwrapped), known[1])
    finally:
        env.close()


def reads(env_id: str) -> bool:
    """Whether ``evaluate_by_outcome`` can say how the episodes of ``env_id`` end."""
    return task_endings(env_id) is not None


@dataclass(frozen=True)
class OutcomeRow:
    outcome: str
    episodes: int
    share: float
    mean_return: float | None
    mean_length: float | None


def evaluate_by_outcome(policy, env_id: str, episodes: int, seed: int) -> tuple[EvalResult, list[OutcomeRow]]:
    """Play the episodes as ``evaluate`` does and say how each ended (a BipedalWalker or a LunarLander)."""
    known = task_endings(env_id)
    if known is None:
        raise TD3WalkerError(f"--by-outcome reads how a BipedalWalker or a LunarLander episode ended, not '{env_id}'")
    names, failure = known
    failures: dict[int, str] = {}  # what each episode's failure, if it failed, is called

    def record(i: int, env) -> None:
        failures[i] = failure(env.unwrapped)

    result = run_episodes(policy, env_id, episodes, seed, policy=policy, on_episode_end=record)
    success, time_limit = names[:2]
    ended = [failures[i] if fell else success if goal else time_limit
             for i, (fell, goal) in enumerate(zip(result.fell, result.reached_goal))]
    rows = []
    for outcome in names:
        chosen = [i for i, how in enumerate(ended) if how == outcome]
        returns = [result.returns[i] for i in chosen]
        lengths = [result.lengths[i] for i in chosen]
        rows.append(OutcomeRow(outcome, len(chosen), len(chosen) / result.episodes,
                               float(np.mean(returns)) if chosen else None,
                               float(np.mean(lengths)) if chosen else None))
    return result, rows

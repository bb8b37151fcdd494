"""Evaluations during training: run in the background, kept as the best, average and snapshot policies.

Each evaluation plays ``training.eval_episodes`` deterministic episodes of the true reward
in a thread, on a copy of the policy, while training goes on (the learner computes in XLA's
threads, the env in Python's). One is collected before the next starts, before a
checkpoint and at the end; its ``wall_seconds`` is when its score was known. Every
evaluated policy is kept (``eval-policies/``), so the best can be chosen again on more
episodes or a window of them averaged.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future, wait
from typing import Callable

from td3walker.counters import Counters
from td3walker.evaluate import EvalResult, run_episodes, training_eval_seed
from td3walker.policy import Policy
from td3walker.rundir import RunDir


class Evaluator:
    def __init__(self, run_dir: RunDir, clock: Callable[[], float]):
        self.run_dir, self.clock = run_dir, clock
        self.config = run_dir.config
        self.last: EvalResult | None = None
        self.last_at: int | None = None  # the env steps it was taken at
        # the evaluation in flight: (its future, the policy, env steps, episodes)
        self.pending: tuple[Future, Policy, int, int] | None = None

    def start(self, policy: Policy, counters: Counters) -> None:
        """Evaluate ``policy`` in the background (the evaluation before it must be collected)."""
        if self.pending is not None:
            raise RuntimeError("internal error: an evaluation is already running")
        t = self.config.training
        future: Future = Future()

        def run() -> None:  # in the eval thread: numpy and the env only
            try:
                result = run_episodes(policy.act_float32, self.config.env.id, t.eval_episodes, training_eval_seed(t.seed),
                                      policy=policy)
                future.set_result((result, self.clock()))
            except BaseException as exc:
                future.set_exception(exc)

        # a daemon thread: a skipped evaluation does not hold the process at exit
        threading.Thread(target=run, name="td3walker-eval", daemon=True).start()
        self.pending = (future, policy, counters.env_steps, counters.episodes)

    def poll(self, counters: Counters) -> None:
        """Collect the evaluation in flight if it has finished (never waits)."""
        if self.pending is not None and self.pending[0].done():
            self.finish(counters)

    def wait(self, stop_waiting: Callable[[], bool]) -> bool:
        """Wait for the evaluation in flight until it is done (True) or ``stop_waiting()`` (False;
        it goes on running, still to be collected)."""
        while self.pending is not None and not self.pending[0].done():
            if stop_waiting():
                return False
            wait([self.pending[0]], timeout=0.1)
        return True

    def finish(self, counters: Counters, skip: Callable[[], bool] = lambda: False) -> None:
        """Wait for the evaluation in flight, if any (unless ``skip()`` turns true), then log
        it, keep its policy and update the best and average policies."""
        if self.pending is None:
            return
        future, policy, env_steps, episodes = self.pending
        if not self.wait(skip):
            print(f"td3walker: skipped the evaluation at step {env_steps}", flush=True)
            self.pending = None
            return
        self.pending = None
        result, wall_seconds = future.result()
        self.last, self.last_at = result, env_steps
        self.run_dir.logger.evaluation({"env_steps": env_steps, "episodes": episodes, "mean": result.mean,
                                        "std": result.std, "min": result.min, "max": result.max,
                                        "fall_rate": result.fall_rate, "goal_rate": result.goal_rate,
                                        "mean_length": result.mean_length, "wall_seconds": wall_seconds})
        scored = {"eval_score": result.mean, "eval_episodes": result.episodes}
        policy.save(self.run_dir.eval_policy_path(env_steps), **scored)
        if counters.best_eval is None or result.mean > counters.best_eval:
            counters.best_eval = result.mean
            policy.save(self.run_dir.best_path, **scored)
        average_from = self.config.training.average_from
        if average_from and env_steps >= average_from:  # stochastic weight averaging, as `td3walker average`
            self.run_dir.save_average(average_from)

    def finish_after_error(self, counters: Counters, skip: Callable[[], bool]) -> None:
        """After an error: wait for the evaluation in flight (unless told to skip) and keep it
        if it went well, so that the checkpoint's best score includes it."""
        if self.pending is not None:
            print(f"td3walker: training stopped by an error; waiting for the evaluation at step "
                  f"{self.pending[2]} (Ctrl-C to skip it)", flush=True)
            try:
                self.finish(counters, skip)
            except Exception:
                pass
        self.pending = None

    def snapshot(self, policy: Policy, env_steps: int) -> None:
        """Keep ``policy`` unevaluated, as an evaluation at ``env_steps`` would have taken it."""
        policy.save(self.run_dir.snapshot_path(env_steps), eval_score=None, wall_seconds=self.clock())


def run_clock(already: float = 0.0) -> Callable[[], float]:
    """Seconds on the run's clock: ``already`` (a resumed run's) plus those since now."""
    start = time.perf_counter() - already
    return lambda: time.perf_counter() - start

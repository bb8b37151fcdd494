"""The training loop: Algorithm 1 of the TD3 paper, a chunk of env steps at a time.

``run_loop`` reads as the paper's algorithm: act with exploration noise, store the transitions,
update the critics, and every ``policy_delay``-th update the actor and the targets, with
the evaluations, checkpoints and snapshots that are due between two chunks. Each part
owns its state: the ``Collector`` (env, noise, the episode in hand), the ``Learner``
(networks, optimisers, replay, update schedule), the ``Evaluator`` (background evaluations,
best, average and snapshot policies) and the ``RunDir`` (files, logs, lock). The loop's
counters are one ``Counters``.

Ctrl-C and SIGTERM stop the loop at the next chunk boundary; the checkpoint and policy are
then written as at the end of a run, and ``RunResult.interrupted`` is set. A crash writes
them too, as of the start of the chunk in hand, so that a resume stays exact.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from td3walker import checkpoint
from td3walker.collect import Collector
from td3walker.config import TD3Config
from td3walker.counters import Counters
from td3walker.errors import ARG, ARG_RESUME, CheckpointError, TD3WalkerError, TrainingDiverged
from td3walker.evaluate import EvalResult
from td3walker.evaluator import Evaluator, run_clock
from td3walker.hosts import record_host
from td3walker.learner import Learner
from td3walker.policy import BEST_NAME, POLICY_NAME, Policy
from td3walker.rundir import CONFIG_NAME, RunDir, copy_for_branch, default_run_dir
from td3walker.signals import StopFlag

BRANCH_FIXED = {  # settings a branch cannot change, and why
    "env.id": "the task it was trained on",
    "algorithm.hidden_width": "the checkpoint's array shapes",
    "algorithm.hidden_depth": "the checkpoint's array shapes",
    "algorithm.critic_layer_norm": "what the checkpoint's critics compute",
    "algorithm.actor_layer_norm": "what the checkpoint's actor computes",
    "algorithm.learning_starts": "the update count, counted from it",
    "algorithm.updates_per_step": "the update count, counted with it",
    "training.seed": "the evaluation episodes",
}


@dataclass
class RunResult:
    """What ``train``, ``resume``, ``restart`` and ``branch`` return: the run directory, its
    counters, the best evaluation and whether a stop signal ended it."""

    run_dir: Path
    env_steps: int
    episodes: int
    updates: int
    actor_updates: int
    wall_seconds: float
    best_eval: float | None
    last_eval: EvalResult | None
    interrupted: bool
    # env steps/s once learning started, without the time spent checkpointing or waiting for
    # an evaluation (evaluations run beside training, in a thread)
    learning_steps_per_second: float | None = None
    timed_out: bool = False  # ended by training.time_limit before its env steps were spent

    @property
    def policy_path(self) -> Path:
        return self.run_dir / POLICY_NAME

    @property
    def best_path(self) -> Path:
        return self.run_dir / BEST_NAME


@dataclass
class ChunkStart:
    """What a checkpoint holds of the loop, as a chunk began (all cheap references)."""

    counters: Counters
    episode: dict
    episode_actions: list[np.ndarray]
    actors: tuple


class Training:
    """One run's parts, and what the loop does between two chunks."""

    def __init__(self, run_dir: RunDir, collector: Collector, learner: Learner, counters: Counters):
        self.config, self.run_dir = run_dir.config, run_dir
        self.collector, self.learner, self.counters = collector, learner, counters
        self.clock = run_clock(counters.wall_seconds)
        self.evaluator = Evaluator(run_dir, self.clock)
        self.stop = StopFlag()
        self.chunk_start: ChunkStart | None = None  # while a chunk is in hand: where a crash rolls back to
        self.saved: tuple | None = None  # (env steps, best evaluation) of the checkpoint last written

    def mark_chunk_start(self) -> None:
        counters = dataclasses.replace(self.counters, wall_seconds=self.clock())
        episode, actions = self.collector.state()
        self.chunk_start = ChunkStart(counters, episode, actions, self.learner.actors())

    def actor_metadata(self) -> dict:
        """What a Policy must know of the actor to compute it (nothing, without the norm: files stay as they were)."""
        return {"actor_layer_norm": True} if self.config.algorithm.actor_layer_norm else {}

    def exploring_policy(self) -> Policy:
        return Policy(self.learner.exploring, self.collector.low, self.collector.high, self.actor_metadata())

    def output_policy(self) -> Policy:
        """The policy evaluated and saved, with what it is in its metadata."""
        counted = self.chunk_start.counters if self.chunk_start else self.counters
        last = self.evaluator.last
        return Policy(self.learner.output_layers(), self.collector.low, self.collector.high, {
            "env_id": self.config.env.id, "preset": self.config.training.preset,
            "steps_trained": counted.env_steps, "episodes_trained": counted.episodes,
            "seed": self.config.training.seed, "eval_score": last.mean if last else None, **self.actor_metadata()})

    def log_episode(self, row: dict) -> None:
        self.run_dir.logger.episode(dict(row, wall_seconds=self.clock()))

    def log_learner(self) -> None:
        metrics = self.learner.take_metrics()
        if metrics is not None:
            self.run_dir.logger.scalars(self.counters.env_steps, metrics)

    def skip_waiting(self) -> bool:
        return self.stop.hurry

    def start_evaluation(self) -> None:
        if not self.evaluator.wait(lambda: self.stop.signal is not None):
            return  # stopping while the one before runs: the checkpoint comes first, this one is not begun
        self.evaluator.finish(self.counters, self.skip_waiting)  # one at a time
        self.learner.check_finite(self.counters.env_steps)
        self.evaluator.start(self.output_policy(), self.counters)

    def save_checkpoint(self, wait_for_evaluation: bool = True) -> None:
        """Write the checkpoint, after the evaluation in flight (its best score belongs to it), unless
        a stop signal comes first: a container's stop gives seconds, so then the checkpoint goes first."""
        if wait_for_evaluation and self.evaluator.pending is not None:
            if self.evaluator.wait(lambda: self.stop.signal is not None):
                self.evaluator.finish(self.counters, self.skip_waiting)
            else:
                print(f"td3walker: stopping; the checkpoint is written first, before the evaluation at step "
                      f"{self.evaluator.pending[2]}", flush=True)
        self.learner.check_finite(self.counters.env_steps)
        if self.chunk_start is None and self.saved == (self.counters.env_steps, self.counters.best_eval):
            return  # written already as it is
        if self.chunk_start is None:
            self.mark_chunk_start()
            at, self.chunk_start = self.chunk_start, None
        else:
            at = self.chunk_start
        arrays = Learner.actor_arrays(at.actors)
        arrays["episode_actions"] = np.array(at.episode_actions, np.float32).reshape(-1, self.collector.act_dim)
        self.run_dir.write_checkpoint(self.learner.state, self.learner.replay, {**at.counters.to_dict(), **at.episode},
                                      arrays)
        self.saved = (at.counters.env_steps, at.counters.best_eval)

    def save_all(self) -> None:
        self.save_checkpoint()
        self.output_policy().save(self.run_dir.policy_path)

    def postfix(self) -> str:
        parts = [] if self.counters.last_return is None else [f"return {self.counters.last_return:.1f}"]
        if self.evaluator.last is not None:
            parts.append(f"eval {self.evaluator.last.mean:.1f}")
        if self.counters.best_eval is not None:
            parts.append(f"best {self.counters.best_eval:.1f}")
        return ", ".join(parts)

    def close(self) -> None:
        self.collector.close()
        self.run_dir.close()


class Throughput:
    """Env steps/s since the first update, without the time spent checkpointing or evaluating."""

    def __init__(self) -> None:
        self.start: tuple[float, int] | None = None  # (clock, env steps) at the first update
        self.paused = 0.0

    def count_from(self, env_steps: int, n_updates: int) -> None:
        if n_updates and self.start is None:
            self.start = (time.perf_counter(), env_steps)

    def steps_per_second(self, env_steps: int, learner: Learner) -> float | None:
        if self.start is None:
            return None
        jax.block_until_ready(learner.state)
        clock, steps = self.start
        seconds = time.perf_counter() - clock - self.paused
        return (env_steps - steps) / seconds if seconds > 0 else None


class EvaluationLines:
    """Progress where no terminal redraws a bar (a log file, a pipe): a line per evaluation."""

    def __init__(self, total_steps: int) -> None:
        self.total_steps = total_steps
        self.shown: int | None = None  # the env steps of the evaluation last shown

    def show(self, run: Training) -> None:
        at = run.evaluator.last_at
        if at is not None and at != self.shown:
            self.shown = at
            print(f"env steps {at:,} of {self.total_steps:,}: eval {run.evaluator.last.mean:.1f}, best "
                  f"{run.counters.best_eval:.1f}  ({run.clock() / 60:.1f} min)", file=sys.stderr, flush=True)


def crossed(every: int, before: int, now: int) -> bool:
    """Whether the steps from ``before`` to ``now`` passed a multiple of ``every`` (0: never)."""
    return bool(every) and now // every > before // every


def chunk_length(config: TD3Config, env_steps: int) -> int:
    """Env steps in the next chunk: chunk_size, cut short to land on the next evaluation."""
    t = config.training
    n = min(t.chunk_size, t.total_steps - env_steps)
    return min(n, t.eval_every - env_steps % t.eval_every) if t.eval_every else n


def run_loop(training: Training, progress: bool = False) -> RunResult:
    """Algorithm 1, a chunk of env steps at a time, until the budget is spent or a signal stops it."""
    from tqdm import tqdm

    run, t, counters = training, training.config.training, training.counters
    speed = Throughput()
    lines = EvaluationLines(t.total_steps) if progress and not sys.stderr.isatty() else None
    bar = tqdm(total=t.total_steps, initial=counters.env_steps, unit="step", disable=not progress or lines is not None,
               dynamic_ncols=True, smoothing=0.05)
    with run.stop as stop:
        try:
            run.learner.start()
            record_host(run.run_dir.path, counters.env_steps)  # where this part of the run trains: for its cards
            while not t.budget_spent(counters.env_steps, run.clock()) and stop.signal is None:
                before, n = counters.env_steps, chunk_length(run.config, counters.env_steps)
                run.mark_chunk_start()
                # select actions with exploration noise and observe reward and new state
                chunk = run.collector.collect(n, run.exploring_policy().act_float32, counters, run.log_episode)
                run.learner.refresh_actor(n)  # waits for the chunk in flight: one chunk of updates old
                run.log_learner()
                # store the transitions; update the critics, every policy_delay-th time the actor and targets
                n_updates = run.learner.learn(chunk, n, counters)
                run.chunk_start = None
                speed.count_from(before, n_updates)
                paused = time.perf_counter()
                run.evaluator.poll(counters)
                if t.eval_every and counters.env_steps % t.eval_every == 0:
                    run.start_evaluation()
                if crossed(t.checkpoint_every, before, counters.env_steps):
                    run.save_checkpoint()
                if crossed(t.snapshot_every, before, counters.env_steps):
                    run.evaluator.snapshot(run.output_policy(), counters.env_steps)
                if speed.start is not None:
                    speed.paused += time.perf_counter() - paused
                bar.update(n)
                bar.set_postfix_str(run.postfix(), refresh=False)
                if lines:
                    lines.show(run)
            interrupted = stop.signal is not None
            timed_out = not interrupted and counters.env_steps < t.total_steps
            steps_per_second = speed.steps_per_second(counters.env_steps, run.learner)
            wind_down(run, interrupted)
            if lines:
                lines.show(run)
        except TrainingDiverged:  # the learner is NaN: keep the last checkpoint and policies as they are
            stop.saving = True
            run.evaluator.pending = None
            run.close()
            print(f"td3walker: training diverged; {run.run_dir.path} keeps its last checkpoint and evaluated policies")
            raise
        except BaseException:
            save_after_error(run)
            run.close()
            raise
        finally:
            bar.close()
        stop.saving = True  # a Ctrl-C now would cut the final checkpoint short
        try:
            run.save_all()
        finally:
            run.close()
    state = run.learner.state
    return RunResult(run.run_dir.path, counters.env_steps, counters.episodes, int(state.updates),
                     int(state.actor_updates), run.clock(), counters.best_eval, run.evaluator.last, interrupted,
                     steps_per_second, timed_out)


def wind_down(run: Training, interrupted: bool) -> None:
    """After the last chunk: a final evaluation (unless stopped), and the one in flight collected;
    when stopped, the checkpoint is written before that wait (a SIGKILL may follow a SIGTERM)."""
    t, stop = run.config.training, run.stop
    stop.winding_down = True
    if t.eval_every and not interrupted and run.counters.env_steps % t.eval_every:
        run.start_evaluation()  # a final score for the final policy
    if interrupted and run.evaluator.pending is not None:
        stop.saving = True
        run.save_checkpoint(wait_for_evaluation=False)
        stop.saving = False
        print(f"td3walker: waiting for the evaluation at step {run.evaluator.pending[2]} "
              "(Ctrl-C again to skip it)", flush=True)
    run.evaluator.finish(run.counters, run.skip_waiting)


def save_after_error(run: Training) -> None:
    """Nothing trained is lost to a crash: the checkpoint and policy as of the chunk in hand's start."""
    run.stop.winding_down = True
    try:
        run.evaluator.finish_after_error(run.counters, run.skip_waiting)
        if run.chunk_start is not None:  # the evaluation began before the chunk in hand
            run.chunk_start.counters.best_eval = run.counters.best_eval
        run.stop.saving = True
        run.save_all()
        print(f"td3walker: training stopped by an error; checkpoint and policy saved in {run.run_dir.path}")
    except Exception as exc:  # the state itself may be what broke
        print(f"td3walker: could not save the run after the error: {exc}")


# -- starting, resuming and branching a run ----------------------------------------------

def train(config: TD3Config, run_dir: str | Path | None = None, progress: bool = False,
          tensorboard: bool = True) -> RunResult:
    """Train TD3 as ``config`` says; write everything into ``run_dir`` and return a summary."""
    path = Path(run_dir) if run_dir is not None else default_run_dir(config)
    RunDir.check_new(path)
    collector = Collector(config)  # env, learner, buffer: before anything is written
    if config.training.total_steps <= config.algorithm.learning_starts:
        warnings.warn(f"training.total_steps {config.training.total_steps:,} is not above algorithm.learning_starts "
                      f"{config.algorithm.learning_starts:,}: this run takes random actions only and learns nothing",
                      UserWarning, stacklevel=3)
    try:
        learner = Learner(config, collector.obs_dim, collector.act_dim, collector.low, collector.high)
        collector.reset(seed=config.training.seed)
        directory = RunDir.create(path, config, tensorboard)
        directory.check_room(learner.checkpoint_bytes(0))
    except BaseException:
        collector.close()
        raise
    return run_loop(Training(directory, collector, learner, Counters()), progress)


def resume(run_dir: str | Path, total_steps: int | None = None, progress: bool = False,
           tensorboard: bool = True) -> RunResult:
    """Continue a run from its last checkpoint exactly where it stopped (``total_steps``
    may raise the run's budget)."""
    directory = RunDir.open(Path(run_dir))  # locked before anything is read or cut back
    collector = None
    try:
        path = directory.resumable_checkpoint()
        config, loop = directory.config, checkpoint.read_loop_state(path)
        done = loop["env_steps"]
        if config.training.time_spent(loop["wall_seconds"]):
            raise TD3WalkerError(f"{run_dir} has trained for its time limit (training.time_limit = "
                                 f"{config.training.time_limit} s on its clock): branch it into a new directory "
                                 f"with a higher one (`td3walker train "
                                 f"--resume {run_dir} --run-dir NEW_DIR --time-limit DURATION`)")
        if total_steps is None and done >= config.training.total_steps:
            raise TD3WalkerError(f"{run_dir} has already trained its {done} env steps: raise its budget with "
                                 f"{ARG}", argument="total_steps")
        if total_steps is not None and total_steps <= done:
            raise TD3WalkerError(f"{ARG} {total_steps} is not above the {done} env steps {run_dir} has trained",
                                 argument="total_steps")
        if total_steps is not None:
            config = config.override("training.total_steps", total_steps)
        collector = Collector(config)
        learner = Learner(config, collector.obs_dim, collector.act_dim, collector.low, collector.high)
        directory.check_room(learner.checkpoint_bytes(done))
        state, replay, loop, arrays = checkpoint.load(path, learner.state, config.algorithm.replay_size)
        source = str(path)
        counters = Counters.from_dict(loop, source)
        missing = [f"loop.{name}" for name in ("episode_actions", "actor.0.w") if name not in arrays]
        if missing:
            raise CheckpointError(f"{source}: corrupt checkpoint metadata (missing {', '.join(missing)})")
        learner.restore(state, replay, arrays)
        collector.restore(loop, arrays["episode_actions"], source)
        if total_steps is not None:  # the raised budget, once the checkpoint has loaded
            directory.set_budget(total_steps)
        directory.cut_back(counters.env_steps, tensorboard)
    except BaseException:
        if collector is not None:
            collector.close()
        directory.close()
        raise
    return run_loop(Training(directory, collector, learner, counters), progress)


def restart(run_dir: str | Path, progress: bool = False, tensorboard: bool = True) -> RunResult:
    """Start again, from its config, a run that stopped before its first checkpoint (its logs go)."""
    path = Path(run_dir)
    return train(clear_unchecked(path), path, progress, tensorboard)


def clear_unchecked(path: Path) -> TD3Config:
    """Empty the directory of a run that stopped before its first checkpoint; its config, to train again."""
    directory = RunDir.open(path)  # not while another process trains in it
    try:
        if directory.checkpoint_path.exists() or (path / checkpoint.PREVIOUS_NAME).exists():
            raise TD3WalkerError(f"{path} has a checkpoint: continue it with {ARG_RESUME} {path}")
        config = directory.config
        for entry in path.iterdir():
            if entry.name not in (".lock",):
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    finally:
        directory.close()
    (path / ".lock").unlink(missing_ok=True)
    return config


def branch(source: str | Path, run_dir: str | Path, changes: list[tuple[str, object]] | None = None,
           config_file: str | Path | None = None, progress: bool = False, tensorboard: bool = True) -> RunResult:
    """Continue the run in ``source`` from its last checkpoint in a new directory ``run_dir``,
    with ``config_file`` merged over its settings and then each ``(key, value)`` of ``changes``
    (a fine-tune: another learning rate, fall reward, noise or budget). ``source`` is left
    as it is. ``run_dir`` gets a copy of it without its TensorBoard events (TensorBoard shows
    the branch beside its source), cut back to the checkpoint as a resume does, and
    ``branch.json``: where it came from, at which env step, and what changed."""
    source, run_dir = Path(source), Path(run_dir)
    if not (source / CONFIG_NAME).is_file():
        raise CheckpointError(f"{source} is not a run directory (no {CONFIG_NAME})")
    at = checkpoint.read_loop_state(checkpoint.usable(source / checkpoint.CHECKPOINT_NAME))
    if run_dir.resolve() == source.resolve() or run_dir.resolve().is_relative_to(source.resolve()):
        raise TD3WalkerError(f"{ARG} {run_dir} is {source} or inside it: a branch starts in a new directory",
                             argument="run_dir")
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise TD3WalkerError(f"{ARG} {run_dir} already exists and is not an empty directory", argument="run_dir")
    base = TD3Config.from_toml(source / CONFIG_NAME)
    config = TD3Config.from_toml(config_file, base=base) if config_file is not None else base
    config = config.overrides(changes or [])
    old, new = base.flat(), config.flat()
    fixed = [f"{key} (it fixes {why})" for key, why in BRANCH_FIXED.items() if old[key] != new[key]]
    if new["algorithm.replay_size"] < old["algorithm.replay_size"]:
        fixed.append(f"algorithm.replay_size to less than {old['algorithm.replay_size']} (it can only grow: "
                     f"the checkpoint's buffer holds that many transitions)")
    if fixed:
        raise TD3WalkerError(f"a branch cannot change {'; '.join(fixed)}")
    if config.training.total_steps <= at["env_steps"]:
        raise TD3WalkerError(f"nothing to train: training.total_steps {config.training.total_steps} is not above "
                             f"the {at['env_steps']} env steps of {source}'s checkpoint; raise it", argument="total_steps")
    changed = {key: [old[key], new[key]] for key in new if old[key] != new[key]}
    copy_for_branch(source, run_dir, config, {"source": str(source.resolve()), "changed": changed})
    return resume(run_dir, None, progress, tensorboard)

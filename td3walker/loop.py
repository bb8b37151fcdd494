"""The training loop: act, store, update in chunks, evaluate, log, checkpoint.

Env steps are collected ``chunk_size`` at a time with a numpy copy of the actor. After
each chunk one jitted call appends the chunk to the replay buffer and runs the updates
that are due (``updates_per_step`` per env step after ``learning_starts``). JAX runs that
call asynchronously, so the env collects the next chunk while the learner works: the
exploring actor is at most one chunk of updates old.

Evaluations run in a background thread on a copy of the actor while training goes on;
one is collected before the next starts, before a checkpoint and at the end.

Ctrl-C and SIGTERM stop the loop at the next chunk boundary; the checkpoint and policy are
then written like at the end of a run, and ``RunResult.interrupted`` is set.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import threading
import time
from collections import deque
from concurrent.futures import Future, wait
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import jax
import numpy as np

from td3walker import checkpoint, compile_cache, td3, threads
from td3walker import replay as replay_lib
from td3walker.config import TD3Config
from td3walker.envs import env_sizes, make_env
from td3walker.errors import CheckpointError, ConfigError, TD3WalkerError, TrainingDiverged
from td3walker.evaluate import EvalResult, run_episodes, training_eval_seed
from td3walker.logs import RunLogger
from td3walker.noise import episode_noise, exploration_sigma
from td3walker.policy import (AVERAGE_NAME, BEST_NAME, EVAL_POLICIES, POLICY_NAME, Policy, average_evaluated_policies,
                              SNAPSHOTS, eval_policy_path, evaluated_policy_files, layer_tensors, layers_from_tensors,
                              load_policy_file, snapshot_files, snapshot_path)

CONFIG_NAME = "config.toml"
BRANCH_NAME = "branch.json"  # in a branched run: where it came from and what changed
LOCK_NAME = ".lock"  # held (flock) by the process training in the run directory
BRANCH_FIXED = {  # settings a branch cannot change, and why
    "env.id": "the task it was trained on",
    "env.obs_history": "the checkpoint's array shapes",
    "algorithm.hidden_width": "the checkpoint's array shapes",
    "algorithm.hidden_depth": "the checkpoint's array shapes",
    "algorithm.fork_model_width": "the checkpoint's array shapes",
    "algorithm.critic_layer_norm": "what the checkpoint's critics compute",
    "algorithm.replay_size": "the checkpoint's array shapes",
    "algorithm.keep_successes_every": "the transitions waiting on the host",
    "algorithm.learning_starts": "the update count, counted from it",
    "algorithm.updates_per_step": "the update count, counted with it",
    "training.seed": "the evaluation episodes",
}


@dataclass
class RunResult:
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

    @property
    def policy_path(self) -> Path:
        return self.run_dir / POLICY_NAME

    @property
    def best_path(self) -> Path:
        return self.run_dir / BEST_NAME


def spec_from_config(config: TD3Config, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray) -> td3.TD3Spec:
    a = config.algorithm
    return td3.TD3Spec(obs_dim, act_dim, tuple(map(float, low)), tuple(map(float, high)), width=a.hidden_width,
                       depth=a.hidden_depth, gamma=a.gamma, tau=a.tau, actor_lr=a.actor_lr, critic_lr=a.critic_lr,
                       batch_size=a.batch_size, target_noise=a.target_noise, target_noise_clip=a.target_noise_clip,
                       policy_delay=a.policy_delay, fork_width=a.fork_model_width,
                       critic_layer_norm=a.critic_layer_norm, n_step=a.n_step)


def fork_weight(recent_returns, fade_return: float) -> float:
    """FORK's weight: 1 - (mean of ``recent_returns``) / ``fade_return``, clipped to [0, 1]
    (1 before any episode ended), as TD3-FORK's hardcore solver."""
    if not recent_returns:
        return 1.0
    return float(1.0 - np.clip(np.mean(recent_returns) / fade_return, 0.0, 1.0))


def updates_due(config: TD3Config, env_steps: int) -> int:
    """Updates owed after ``env_steps`` env steps: ``updates_per_step`` for every step past
    ``learning_starts`` (as in the reference TD3, which trains once t >= start_timesteps)."""
    a = config.algorithm
    return math.floor(max(0, env_steps - a.learning_starts) * a.updates_per_step + 1e-9)


def default_run_dir(config: TD3Config) -> Path:
    name = config.training.preset or config.env.id
    return Path("runs") / f"{name}-seed{config.training.seed}-{datetime.now():%Y%m%d-%H%M%S}"


class _StopFlag:
    """Set by SIGINT/SIGTERM while training, so the loop can stop at a safe point (the end of
    the chunk in hand). A second signal, or one once the loop is ``winding_down``, sets
    ``hurry``: skip the evaluation being waited for. While ``saving``, signals never raise:
    the run's files are being written."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self.hurry = False
        self.winding_down = False
        self.saving = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "_StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.saving:
            print("td3walker: saving the run, a few seconds more", flush=True)
        if self.signal is not None or self.winding_down or self.saving:
            self.hurry = True  # never raised mid-chunk: the checkpoint must match the buffer
        self.signal = self.signal or signum

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def train(config: TD3Config, run_dir: str | Path | None = None, progress: bool = False,
          tensorboard: bool = True) -> RunResult:
    """Train TD3 as ``config`` says; write everything into ``run_dir`` and return a summary."""
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(config)
    if (run_dir / checkpoint.CHECKPOINT_NAME).exists() or (run_dir / POLICY_NAME).exists():
        raise TD3WalkerError(f"run directory {run_dir} already holds a run: choose another --run-dir, "
                             f"or continue it with --resume {run_dir}")
    if run_dir.exists() and not run_dir.is_dir():
        raise TD3WalkerError(f"--run-dir {run_dir} is a file, not a directory")
    held_files = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else []
    if held_files:  # e.g. the logs of a run killed before its first checkpoint: not to be appended to
        shown = ", ".join(held_files[:4]) + (", ..." if len(held_files) > 4 else "")
        raise TD3WalkerError(f"--run-dir {run_dir} is not empty (it holds {shown}): a new run starts in a new "
                             f"or empty directory")
    loop = _Loop(config, run_dir, progress, tensorboard)  # env, learner, buffer: before anything is written
    loop.reset_env(seed=config.training.seed)
    loop.draw_episode_noise()
    with contextlib.ExitStack() as held:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            held.enter_context(lock_run_dir(run_dir))
            (run_dir / CONFIG_NAME).write_text(config.to_toml())
        except OSError as exc:
            loop.env.close()
            raise TD3WalkerError(f"cannot write the run directory {run_dir}: {exc.strerror or exc}") from None
        except TD3WalkerError:  # the lock is another process's
            loop.env.close()
            raise
        loop.logger = RunLogger(run_dir, tensorboard)
        return loop.run()


def resume(run_dir: str | Path, total_steps: int | None = None, progress: bool = False,
           tensorboard: bool = True) -> RunResult:
    """Continue a run from its last checkpoint exactly where it stopped (``total_steps``
    may raise the run's budget)."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_NAME).is_file():
        raise CheckpointError(f"{run_dir} is not a run directory (no {CONFIG_NAME})")
    config = TD3Config.from_toml(run_dir / CONFIG_NAME)
    done = checkpoint.read_loop_state(run_dir / checkpoint.CHECKPOINT_NAME)["env_steps"]
    if total_steps is None and done >= config.training.total_steps:
        raise TD3WalkerError(f"{run_dir} has already trained its {done} env steps: raise its budget with --steps")
    if total_steps is not None:
        if total_steps <= done:
            raise TD3WalkerError(f"--steps {total_steps} is not above the {done} env steps {run_dir} has trained")
        config = config.override("training.total_steps", total_steps)
    with lock_run_dir(run_dir):  # before the logs are cut back: not while another process trains here
        loop = _Loop(config, run_dir, progress, tensorboard)
        loop.restore(run_dir / checkpoint.CHECKPOINT_NAME)
        if total_steps is not None:  # the raised budget, once the checkpoint has loaded
            (run_dir / CONFIG_NAME).write_text(config.to_toml())
        return loop.run()


def lock_run_dir(run_dir: Path):
    """Take the run directory's lock, held until the returned file is closed (or the process
    ends): a second process that would train in it fails here instead of both writing the
    same logs and checkpoint. No lock where the OS has no ``fcntl``."""
    try:
        import fcntl
    except ImportError:
        return contextlib.nullcontext()
    try:
        lock = open(run_dir / LOCK_NAME, "a+")
    except OSError as exc:
        raise TD3WalkerError(f"cannot write the run directory {run_dir}: {exc.strerror or exc}") from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.seek(0)
        pid = lock.read().strip()
        lock.close()
        raise TD3WalkerError(f"{run_dir} is being trained by another process{f' (pid {pid})' if pid else ''}: "
                             f"wait for it to finish or stop it first") from None
    lock.seek(0)
    lock.truncate()
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    return lock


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
    at = checkpoint.read_loop_state(source / checkpoint.CHECKPOINT_NAME)
    if run_dir.resolve() == source.resolve() or run_dir.resolve().is_relative_to(source.resolve()):
        raise TD3WalkerError(f"--run-dir {run_dir} is {source} or inside it: a branch starts in a new directory")
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise TD3WalkerError(f"--run-dir {run_dir} already exists and is not an empty directory")
    base = TD3Config.from_toml(source / CONFIG_NAME)
    config = TD3Config.from_toml(config_file, base=base) if config_file is not None else base
    for key, value in changes or []:
        config = config.override(key, value)
    old, new = _flat(base), _flat(config)
    fixed = [f"{key} (it fixes {why})" for key, why in BRANCH_FIXED.items() if old[key] != new[key]]
    if fixed:
        raise TD3WalkerError(f"a branch cannot change {'; '.join(fixed)}")
    if config.training.total_steps <= at["env_steps"]:
        raise TD3WalkerError(f"nothing to train: training.total_steps {config.training.total_steps} is not above "
                             f"the {at['env_steps']} env steps of {source}'s checkpoint; raise it with --steps")
    # made beside its place and renamed into it, so that a failed copy leaves no half a branch
    staging = run_dir.with_name(f".{run_dir.name}.branching")
    try:
        shutil.rmtree(staging, ignore_errors=True)
        shutil.copytree(source, staging, ignore=shutil.ignore_patterns("tb", "*.tmp", LOCK_NAME))
        at = checkpoint.read_loop_state(staging / checkpoint.CHECKPOINT_NAME)  # the checkpoint copied
        (staging / CONFIG_NAME).write_text(config.to_toml())
        record = {"source": str(source.resolve()), "env_steps": at["env_steps"], "episodes": at["episodes"],
                  "changed": {key: [old[key], new[key]] for key in new if old[key] != new[key]}}
        if (source / BRANCH_NAME).is_file():  # the source was itself a branch: keep the chain
            record["source_branch"] = json.loads((source / BRANCH_NAME).read_text())
        (staging / BRANCH_NAME).write_text(json.dumps(record, indent=1) + "\n")
        if run_dir.exists():
            run_dir.rmdir()
        os.replace(staging, run_dir)
    except OSError as exc:
        raise TD3WalkerError(f"could not copy {source} to {run_dir}: {exc}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return resume(run_dir, None, progress, tensorboard)


def _flat(config: TD3Config) -> dict[str, object]:
    return {f"{section}.{key}": value for section, table in config.to_dict().items() for key, value in table.items()}


def _empty_replay(capacity: int, obs_dim: int, act_dim: int) -> replay_lib.Replay:
    """The buffer, or a ConfigError if it cannot fit in this machine's memory."""
    need = capacity * (2 * obs_dim + act_dim + 2) * 4
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not every OS tells
        have = None
    problem = (f"'algorithm.replay_size' {capacity:,} needs {need / 2**30:,.1f} GiB for its buffer, more than "
               f"{'the' if have is None else f'the {have / 2**30:,.1f} GiB of'} memory this machine has")
    if have is not None and need > have:
        raise ConfigError(problem)
    try:
        return replay_lib.empty(capacity, obs_dim, act_dim)
    except MemoryError:
        raise ConfigError(problem) from None


class _Loop:
    def __init__(self, config: TD3Config, run_dir: Path, progress: bool, tensorboard: bool):
        self.config, self.run_dir = config, run_dir
        c, t = config, config.training
        threads.start_backend(t.learner_threads)  # before anything here uses JAX
        compile_cache.enable()  # before the first compile
        self.env = make_env(c.env.id, fall_reward=c.env.fall_reward, reward_scale=c.env.reward_scale,
                            terminal_on_fall_only=c.env.terminal_on_fall_only, obs_history=c.env.obs_history)
        obs_dim, act_dim, self.low, self.high = env_sizes(self.env)
        self.spec = spec_from_config(c, obs_dim, act_dim, self.low, self.high)
        self.scale = (self.high - self.low) / 2
        self.state = td3.init(self.spec, jax.random.PRNGKey(t.seed))
        self.replay = _empty_replay(c.algorithm.replay_size, obs_dim, act_dim)
        # a chunk of n env steps owes at most ceil(n * updates_per_step) updates
        self.max_updates = math.ceil(config.training.chunk_size * config.algorithm.updates_per_step)
        self.learn = td3.make_learn(self.spec, self.max_updates)
        self.rng = np.random.default_rng(t.seed)
        self.tensorboard = tensorboard
        self.logger: RunLogger | None = None  # made once the run directory is written (train) or cut back (restore)
        self.progress = progress
        # loop counters
        self.env_steps = self.episodes = self.learning_episodes = self.updates_dispatched = 0
        self.best_eval: float | None = None
        self.last_eval: EvalResult | None = None
        self.pending_eval: tuple[Future, Policy, int, int] | None = None  # (result, policy, env steps, episodes)
        self.stop: _StopFlag | None = None
        # while a chunk is in hand: the loop's part of a checkpoint as the chunk began (its state
        # and what its arrays are made from), for the error path (the buffer and learner are
        # still as they were then)
        self.chunk_start: tuple[dict, tuple] | None = None
        self.wall_start = time.perf_counter()
        self.learning_start: tuple[float, int] | None = None  # (clock, env steps) at the first update
        self.paused_seconds = 0.0  # time spent checkpointing or waiting for an evaluation, after learning started
        self.ep_return = self.ep_training_return = 0.0
        self.ep_length = 0
        self.last_return: float | None = None
        self.recent_returns: deque[float] = deque(maxlen=100)  # true returns, for FORK's weight
        self.actor: Policy | None = None  # the exploring actor: one chunk of updates behind the learner
        self.ema_layers: list[dict[str, np.ndarray]] | None = None  # training.policy_ema_steps > 0: the output policy
        # how the current episode began and what it did, so a resumed run can replay it exactly
        self.episode_reset: dict = {}
        self.episode_actions: list[np.ndarray] = []
        self.episode_noise: np.ndarray | None = None  # noise.beta > 0: this episode's coloured noise, a row per step
        # algorithm.keep_successes_every > 1: an episode's transitions wait on the host until it
        # ends and is kept or dropped; kept ones queue for the buffer, a few chunks' worth per call
        self.keep_every = c.algorithm.keep_successes_every
        self.chunk_rows = t.chunk_size * (4 if self.keep_every > 1 else 1)
        self.episode_transitions: list[tuple] = []
        self.pending: deque[tuple] = deque()
        self.successes_seen = self.episodes_stored = 0
        self.rows_stored = 0  # transitions sent to the buffer (while it is empty, updates are skipped)

    def reset_env(self, seed: int | None = None) -> None:
        if seed is not None:
            self.episode_reset = {"seed": seed}
        else:
            self.episode_reset = {"rng_state": self.env.unwrapped.np_random.bit_generator.state}
        self.episode_actions = []
        self.obs, _ = self.env.reset(seed=seed)

    def draw_episode_noise(self) -> None:
        if self.config.noise.beta:
            steps = self.env.spec.max_episode_steps or 2_000  # longer episodes reuse it from the start
            self.episode_noise = episode_noise(self.config.noise.beta, steps, self.spec.act_dim, self.rng)

    def restore(self, path: Path) -> None:
        """Load learner, buffer and counters, cut the logs back to the checkpoint, and replay the
        unfinished episode's actions so the env is where the checkpoint left it."""
        self.state, self.replay, loop, arrays = checkpoint.load(path, self.state, self.config.algorithm.replay_size)
        counters = ("env_steps", "episodes", "learning_episodes", "updates_dispatched", "best_eval",
                    "ep_return", "ep_training_return", "ep_length", "last_return")
        missing = [key for key in counters + ("numpy_rng", "wall_seconds", "episode_reset") if key not in loop]
        missing += [f"loop.{name}" for name in ("episode_actions", "actor.0.w") if name not in arrays]
        if missing:
            raise CheckpointError(f"{path}: corrupt checkpoint metadata (missing {', '.join(missing)})")
        for key in counters:
            setattr(self, key, loop[key])
        self.recent_returns.extend(loop.get("recent_returns", []))
        self.successes_seen = loop.get("successes_seen", 0)
        self.episodes_stored = loop.get("episodes_stored", 0)
        self.rows_stored = int(self.replay.size)
        if self.keep_every > 1 and "pending.obs" in arrays:
            columns = [arrays[f"pending.{name}"] for name in replay_lib.Batch._fields]
            self.pending = deque((o, a, float(r), n, float(d)) for o, a, r, n, d in zip(*columns))
        self.rng.bit_generator.state = loop["numpy_rng"]
        self.wall_start = time.perf_counter() - loop["wall_seconds"]
        n_layers = len(self.state.actor)
        self.actor = Policy(layers_from_tensors(arrays, n_layers), self.low, self.high)
        if self.config.training.policy_ema_steps and "ema.0.w" in arrays:  # else (a branch that turns it on): from the actor
            self.ema_layers = layers_from_tensors(arrays, n_layers, prefix="ema")
        reset = loop["episode_reset"]
        if "seed" in reset:
            self.reset_env(seed=reset["seed"])
        else:
            self.env.unwrapped.np_random.bit_generator.state = reset["rng_state"]
            self.reset_env()
        for action in arrays["episode_actions"]:
            next_obs, reward, terminated, _, _ = self.env.step(action)
            if self.keep_every > 1:  # this episode's transitions were waiting on the host
                self.episode_transitions.append((self.obs, action, reward, next_obs, float(terminated)))
            self.obs = next_obs
            self.episode_actions.append(action)
        if self.config.noise.beta:  # the unfinished episode's coloured noise (a branch that turns it on draws one)
            if "episode_noise" in arrays:
                self.episode_noise = arrays["episode_noise"]
            else:
                self.draw_episode_noise()
        truncate_logs(self.run_dir, self.env_steps)
        roll_back_policies(self.run_dir, self.env_steps, self.config.training.average_from)
        self.logger = RunLogger(self.run_dir, self.tensorboard)

    # -- acting -------------------------------------------------------------------------
    def sigma(self) -> float:
        learning_steps = self.env_steps - self.config.algorithm.learning_starts
        return exploration_sigma(self.config.noise, learning_steps, self.learning_episodes)

    def collect(self, n: int, actor: Policy) -> tuple[replay_lib.Batch, int]:
        """``n`` env steps; returns a fresh chunk (padded to ``chunk_rows`` rows) of the
        transitions for the buffer, and how many rows of it are filled."""
        size = self.chunk_rows
        obs_dim, act_dim = self.spec.obs_dim, self.spec.act_dim
        chunk = replay_lib.Batch(np.zeros((size, obs_dim), np.float32), np.zeros((size, act_dim), np.float32),
                                 np.zeros(size, np.float32), np.zeros((size, obs_dim), np.float32),
                                 np.zeros(size, np.float32))
        starts = self.config.algorithm.learning_starts
        for i in range(n):
            if self.env_steps < starts:
                action = self.rng.uniform(self.low, self.high).astype(np.float32)
            else:
                if self.episode_noise is None:
                    noise = self.rng.normal(0.0, self.sigma(), self.spec.act_dim) * self.scale
                else:
                    noise = self.episode_noise[self.ep_length % len(self.episode_noise)] * self.sigma() * self.scale
                action = np.clip(actor(self.obs) + noise, self.low, self.high).astype(np.float32)
                if not np.isfinite(action).all():  # NaN would reach the physics engine and crash it
                    raise TrainingDiverged(f"training diverged: the actor's action is not finite at env step "
                                           f"{self.env_steps} (try a lower algorithm.actor_lr or critic_lr)")
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            self.episode_actions.append(action)
            if self.keep_every > 1:
                self.episode_transitions.append((self.obs, action, reward, next_obs, float(terminated)))
            else:
                chunk.obs[i], chunk.action[i], chunk.reward[i] = self.obs, action, reward
                chunk.next_obs[i], chunk.terminal[i] = next_obs, float(terminated)
            self.env_steps += 1
            self.ep_return += info["true_reward"]
            self.ep_training_return += float(reward)
            self.ep_length += 1
            if terminated or truncated:
                self.end_episode(info)
            else:
                self.obs = next_obs
        if self.keep_every == 1:
            return chunk, n
        filled = min(len(self.pending), size)
        for row in range(filled):
            chunk.obs[row], chunk.action[row], chunk.reward[row], chunk.next_obs[row], chunk.terminal[row] = \
                self.pending.popleft()
        return chunk, filled

    def keep_episode(self, fell: bool) -> None:
        """keep_successes_every > 1: queue the ended episode for the buffer if it fell, or if it
        is the first of every ``keep_every`` episodes that did not."""
        keep = fell or self.successes_seen % self.keep_every == 0
        self.successes_seen += not fell
        if keep:
            self.pending.extend(self.episode_transitions)
            self.episodes_stored += 1
        self.episode_transitions = []

    def end_episode(self, info: dict) -> None:
        self.episodes += 1
        self.logger.episode({
            "episode": self.episodes, "env_steps": self.env_steps, "return": self.ep_return,
            "training_return": self.ep_training_return, "length": self.ep_length, "fell": info["fell"],
            "reached_goal": info["reached_goal"], "sigma": self.sigma(),
            "wall_seconds": time.perf_counter() - self.wall_start})
        if self.keep_every > 1:
            self.keep_episode(bool(info["fell"]))
        if self.env_steps > self.config.algorithm.learning_starts:
            self.learning_episodes += 1
        self.last_return = self.ep_return
        self.recent_returns.append(self.ep_return)
        self.ep_return = self.ep_training_return = 0.0
        self.ep_length = 0
        self.reset_env()
        self.draw_episode_noise()

    # -- the loop -------------------------------------------------------------------------
    def run(self) -> RunResult:
        t = self.config.training
        bar = _progress_bar(t.total_steps, self.env_steps, self.progress)
        interrupted = False
        with _StopFlag() as stop:
            self.stop = stop
            try:
                if self.actor is None:
                    self.actor = self.policy()
                if t.policy_ema_steps and self.ema_layers is None:
                    self.ema_layers = self.actor.layers
                pending_metrics = None
                while self.env_steps < t.total_steps and stop.signal is None:
                    before = self.env_steps
                    n = self.chunk_length()
                    self.chunk_start = self.loop_state(), self.array_sources()
                    chunk, n_new = self.collect(n, self.actor)
                    self.actor = self.policy()  # waits for the chunk in flight; one chunk old from here on
                    if t.policy_ema_steps:
                        self.ema_layers = ema_update(self.ema_layers, self.actor.layers, n, t.policy_ema_steps)
                    if pending_metrics is not None:
                        self.log_learner(*pending_metrics)
                    n_updates = updates_due(self.config, self.env_steps) - self.updates_dispatched
                    if not 0 <= n_updates <= self.max_updates:  # cannot happen: updates_due grows by <= this
                        raise TD3WalkerError(f"internal error: {n_updates} updates due for one chunk "
                                             f"(at most {self.max_updates})")
                    self.rows_stored += n_new
                    if self.rows_stored == 0:  # nothing to sample yet (only with keep_successes_every > 1)
                        self.updates_dispatched, n_updates = self.updates_dispatched + n_updates, 0
                    if n_updates and self.learning_start is None:
                        self.learning_start = (time.perf_counter(), before)
                    weight = np.float32(fork_weight(self.recent_returns, self.config.algorithm.fork_fade_return))
                    self.state, self.replay, metrics = self.learn(self.state, self.replay, chunk, n_new, n_updates,
                                                                  weight)
                    self.updates_dispatched += n_updates
                    self.chunk_start = None
                    pending_metrics = (metrics, weight) if n_updates else None
                    paused = time.perf_counter()
                    if t.eval_every and self.env_steps % t.eval_every == 0:
                        self.start_evaluation()
                    if t.checkpoint_every and self.env_steps // t.checkpoint_every > before // t.checkpoint_every:
                        self.save_checkpoint()
                    if t.snapshot_every and self.env_steps // t.snapshot_every > before // t.snapshot_every:
                        self.output_policy().save(snapshot_path(self.run_dir, self.env_steps),
                                                  wall_seconds=time.perf_counter() - self.wall_start)
                    if self.learning_start is not None:
                        self.paused_seconds += time.perf_counter() - paused
                    bar.update(n)
                    bar.set_postfix_str(self.postfix(), refresh=False)
                interrupted = stop.signal is not None
                stop.winding_down = True
                speed = self.learning_speed()
                if t.eval_every and not interrupted and self.env_steps % t.eval_every:
                    self.start_evaluation()  # a final score for the final policy
                if interrupted and self.pending_eval is not None:
                    stop.saving = True  # the training is on disk before the wait (a SIGKILL may follow a SIGTERM)
                    self.save_checkpoint(wait_for_evaluation=False)
                    stop.saving = False
                    print(f"td3walker: waiting for the evaluation at step {self.pending_eval[2]} "
                          "(Ctrl-C again to skip it)", flush=True)
                self.finish_evaluation()
            except TrainingDiverged:  # the learner is NaN: keep the last checkpoint and policies as they are
                stop.saving = True
                self.pending_eval = None
                self.logger.close()
                self.env.close()
                print(f"td3walker: training diverged; {self.run_dir} keeps its last checkpoint and evaluated policies")
                raise
            except BaseException:
                stop.winding_down = True  # nothing trained is lost to a crash
                try:
                    self.finish_evaluation_after_error()
                    stop.saving = True
                    self.save_all(final=False)
                    print(f"td3walker: training stopped by an error; checkpoint and policy saved in {self.run_dir}")
                except Exception as exc:  # the state itself may be what broke
                    print(f"td3walker: could not save the run after the error: {exc}")
                raise
            finally:
                bar.close()
            stop.saving = True  # a Ctrl-C now would cut the final checkpoint short
            self.save_all(final=True)
        return RunResult(self.run_dir, self.env_steps, self.episodes, int(self.state.updates),
                         int(self.state.actor_updates), time.perf_counter() - self.wall_start,
                         self.best_eval, self.last_eval, interrupted, speed)

    def learning_speed(self) -> float | None:
        """Env steps/s since the first update, waiting for the learner's last chunk."""
        if self.learning_start is None:
            return None
        jax.block_until_ready(self.state)
        clock, steps = self.learning_start
        seconds = time.perf_counter() - clock - self.paused_seconds
        return (self.env_steps - steps) / seconds if seconds > 0 else None

    def chunk_length(self) -> int:
        """Env steps in the next chunk: chunk_size, cut short to land on the next evaluation."""
        t = self.config.training
        n = min(t.chunk_size, t.total_steps - self.env_steps)
        if t.eval_every:
            n = min(n, t.eval_every - self.env_steps % t.eval_every)
        return n

    def policy(self) -> Policy:
        """The online actor (the one that explores)."""
        return Policy(td3.actor_numpy(self.state), self.low, self.high, self.policy_metadata())

    def output_policy(self) -> Policy:
        """The policy evaluated and saved: the online actor, or its moving average."""
        if self.ema_layers is None:
            return self.policy()
        return Policy(self.ema_layers, self.low, self.high, self.policy_metadata())

    def policy_metadata(self) -> dict:
        counted = self.chunk_start[0] if self.chunk_start else {"env_steps": self.env_steps, "episodes": self.episodes}
        return {"env_id": self.config.env.id, "preset": self.config.training.preset,
                "steps_trained": counted["env_steps"], "episodes_trained": counted["episodes"],
                "seed": self.config.training.seed, "obs_history": self.config.env.obs_history,
                "eval_score": self.last_eval.mean if self.last_eval else None}

    def log_learner(self, metrics: td3.Metrics, weight: float) -> None:
        scalars = {"losses/critic": float(metrics.critic_loss), "losses/actor": float(metrics.actor_loss),
                   "losses/q1_mean": float(metrics.q_mean)}
        if self.spec.fork_width:  # the model's loss and the weight its chunk was given
            scalars["losses/fork_model"] = float(metrics.model_loss)
            scalars["fork/weight"] = float(weight)
        self.logger.scalars(self.env_steps, scalars)

    def start_evaluation(self) -> None:
        """Evaluate the current actor in the background (after collecting the previous result)."""
        self.finish_evaluation()
        self.check_finite()
        t = self.config.training
        policy = self.output_policy()
        def evaluate() -> tuple[EvalResult, float]:  # in the eval thread: numpy and the env only
            result = run_episodes(policy, self.config.env.id, t.eval_episodes, training_eval_seed(t.seed),
                                  policy=policy)
            return result, time.perf_counter() - self.wall_start

        future: Future = Future()

        def run() -> None:
            try:
                future.set_result(evaluate())
            except BaseException as exc:
                future.set_exception(exc)

        # a daemon thread: a skipped evaluation does not hold the process at exit
        threading.Thread(target=run, name="td3walker-eval", daemon=True).start()
        self.pending_eval = (future, policy, self.env_steps, self.episodes)

    def finish_evaluation(self) -> None:
        """Wait for the evaluation in flight, if any, then log it and keep its policy."""
        if self.pending_eval is None:
            return
        future, policy, env_steps, episodes = self.pending_eval
        while not future.done():
            if self.stop is not None and self.stop.hurry:  # a second signal
                print(f"td3walker: skipped the evaluation at step {env_steps}", flush=True)
                self.pending_eval = None
                return
            wait([future], timeout=0.1)
        result, wall_seconds = future.result()
        self.pending_eval = None
        self.last_eval = result
        self.logger.evaluation({"env_steps": env_steps, "episodes": episodes, "mean": result.mean,
                                "std": result.std, "min": result.min, "max": result.max,
                                "fall_rate": result.fall_rate, "goal_rate": result.goal_rate,
                                "mean_length": result.mean_length,
                                "wall_seconds": wall_seconds})  # when the score was known
        # every evaluated policy is kept, so that the best can be chosen later on more episodes
        policy.save(eval_policy_path(self.run_dir, env_steps),
                    eval_score=result.mean, eval_episodes=result.episodes)
        if self.best_eval is None or result.mean > self.best_eval:
            self.best_eval = result.mean
            policy.save(self.run_dir / BEST_NAME, eval_score=result.mean, eval_episodes=result.episodes)
        average_from = self.config.training.average_from
        if average_from and env_steps >= average_from:  # stochastic weight averaging, as `td3walker average`
            average_evaluated_policies(self.run_dir, average_from).save(self.run_dir / AVERAGE_NAME)

    def finish_evaluation_after_error(self) -> None:
        """After an error: wait for the evaluation in flight (unless a signal says hurry) and
        keep it if it went well, so that the checkpoint's best score includes it."""
        if self.pending_eval is not None:
            print(f"td3walker: training stopped by an error; waiting for the evaluation at step "
                  f"{self.pending_eval[2]} (Ctrl-C to skip it)", flush=True)
            try:
                self.finish_evaluation()
            except Exception:
                pass
        self.pending_eval = None
        if self.chunk_start is not None:  # the evaluation began before the chunk in hand
            self.chunk_start[0]["best_eval"] = self.best_eval

    def check_finite(self) -> None:
        """Raise TrainingDiverged if any learner weight or optimiser moment is NaN or infinite."""
        if not all(bool(np.isfinite(leaf).all()) for leaf in jax.tree_util.tree_leaves(self.state)
                   if np.issubdtype(np.asarray(leaf).dtype, np.floating)):
            raise TrainingDiverged(f"training diverged: the learner's weights are not finite at env step "
                                   f"{self.env_steps} (try a lower algorithm.actor_lr or critic_lr)")

    def postfix(self) -> str:
        parts = []
        if self.last_return is not None:
            parts.append(f"return {self.last_return:.1f}")
        if self.last_eval is not None:
            parts.append(f"eval {self.last_eval.mean:.1f}")
        return ", ".join(parts)

    def loop_state(self) -> dict:
        return {"env_steps": self.env_steps, "episodes": self.episodes, "learning_episodes": self.learning_episodes,
                "updates_dispatched": self.updates_dispatched, "best_eval": self.best_eval,
                "ep_return": self.ep_return, "ep_training_return": self.ep_training_return,
                "ep_length": self.ep_length, "last_return": self.last_return,
                "numpy_rng": self.rng.bit_generator.state, "episode_reset": self.episode_reset,
                "successes_seen": self.successes_seen, "episodes_stored": self.episodes_stored,
                "recent_returns": list(self.recent_returns),
                "wall_seconds": time.perf_counter() - self.wall_start}

    def array_sources(self) -> tuple[Policy, list[np.ndarray], list[tuple], list[dict] | None, np.ndarray | None]:
        """What ``loop_arrays`` is made from, copied as lists of references: cheap enough for
        every chunk, and the arrays are only built when a checkpoint is written."""
        return (self.actor or self.policy(), list(self.episode_actions), list(self.pending), self.ema_layers,
                self.episode_noise)

    def loop_arrays(self, sources: tuple | None = None) -> dict[str, np.ndarray]:
        actor, episode_actions, pending, ema_layers, noise = sources or self.array_sources()
        arrays = layer_tensors(actor.layers)
        if ema_layers is not None:
            arrays.update(layer_tensors(ema_layers, prefix="ema"))
        arrays["episode_actions"] = np.array(episode_actions, np.float32).reshape(-1, self.spec.act_dim)
        if noise is not None:
            arrays["episode_noise"] = noise
        if self.keep_every > 1:  # the transitions queued for the buffer
            for name, column in zip(replay_lib.Batch._fields, self.pending_columns(pending)):
                arrays[f"pending.{name}"] = column
        return arrays

    def pending_columns(self, rows: list[tuple]) -> list[np.ndarray]:
        obs_dim, act_dim = self.spec.obs_dim, self.spec.act_dim
        shapes = ((obs_dim,), (act_dim,), (), (obs_dim,), ())
        return [np.array([row[k] for row in rows], np.float32).reshape((len(rows),) + shape)
                for k, shape in enumerate(shapes)]

    def save_checkpoint(self, wait_for_evaluation: bool = True) -> None:
        if wait_for_evaluation:
            self.finish_evaluation()  # its result (best score) belongs to the state being saved
        self.check_finite()
        loop_state, sources = self.chunk_start or (self.loop_state(), None)
        checkpoint.save(self.run_dir / checkpoint.CHECKPOINT_NAME, self.state, self.replay, loop_state,
                        self.loop_arrays(sources))

    def save_all(self, final: bool) -> None:
        try:
            self.save_checkpoint()
            self.output_policy().save(self.run_dir / POLICY_NAME)
        finally:
            if final:
                self.logger.close()
                self.env.close()


def ema_update(average: list[dict[str, np.ndarray]], layers: list[dict[str, np.ndarray]], steps: int,
               horizon: int) -> list[dict[str, np.ndarray]]:
    """The moving average of the actor's weights after ``steps`` more env steps: it keeps
    exp(-steps / horizon) of itself and takes the rest from ``layers``, the actor now (new
    arrays: the old ones may be held by a checkpoint being written)."""
    keep = np.float32(math.exp(-steps / horizon))
    return [{k: keep * a[k] + (1 - keep) * layer[k] for k in ("w", "b")} for a, layer in zip(average, layers)]


def truncate_logs(run_dir: Path, env_steps: int) -> None:
    """Drop CSV rows logged after the checkpoint (a run killed between two checkpoints
    logged episodes that the resumed run will play again), and any row cut short."""
    for name in ("episodes.csv", "evaluations.csv"):
        path = run_dir / name
        if not path.exists():
            continue
        with path.open(newline="") as f:  # keep the csv writer's line ends ("\r\n") as they are
            lines = f.read().splitlines(keepends=True)
        if not lines:
            continue
        header = lines[0].rstrip("\r\n").split(",")
        column = header.index("env_steps")

        def before_checkpoint(line: str) -> bool:  # a line cut short by a kill mid-write is dropped too
            cells = line.rstrip("\r\n").split(",")
            return line.endswith("\n") and len(cells) == len(header) and cells[column].isdigit() \
                and int(cells[column]) <= env_steps

        kept = [lines[0]] + [line for line in lines[1:] if before_checkpoint(line)]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(kept), newline="")
        os.replace(tmp, path)


def roll_back_policies(run_dir: Path, env_steps: int, average_from: int) -> None:
    """Drop the evaluated policies (and snapshots) written after the checkpoint, as
    ``truncate_logs`` drops the log rows, and put back the best and average policies the
    checkpoint knew."""
    if (run_dir / SNAPSHOTS).is_dir():
        for step, path in snapshot_files(run_dir).items():
            if step > env_steps:
                path.unlink()
    if not (run_dir / EVAL_POLICIES).is_dir():
        return
    kept = {}
    for step, path in evaluated_policy_files(run_dir).items():
        if step > env_steps:
            path.unlink()
        else:
            kept[step] = path

    def written_after(path: Path) -> bool:
        return path.is_file() and (load_policy_file(path).metadata.get("steps_trained") or 0) > env_steps

    best, average = run_dir / BEST_NAME, run_dir / AVERAGE_NAME
    if written_after(best):
        if kept:  # the first of the highest evaluations, as the loop chose it
            scores = {step: load_policy_file(p).metadata.get("eval_score", -math.inf) for step, p in kept.items()}
            shutil.copyfile(kept[max(scores, key=scores.get)], best)
        else:
            best.unlink()
    if written_after(average):
        if average_from and any(step >= average_from for step in kept):
            average_evaluated_policies(run_dir, average_from).save(average)
        else:
            average.unlink()


def _progress_bar(total: int, done: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="step", disable=not enabled, dynamic_ncols=True, smoothing=0.05)

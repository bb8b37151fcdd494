"""The run directory: its config, lock, logs, checkpoint and policy files, and rolling it back.

A run directory holds ``config.toml`` (the resolved config), ``hosts.csv`` (the machines it
trained on: ``hosts``), ``episodes.csv`` and ``evaluations.csv``, TensorBoard events in
``tb/``, ``checkpoint.safetensors``, and the policy files (``policy``, ``best``, ``average``, ``eval-policies/``, ``snapshots/``). While a
process trains in it, it holds the directory's lock. Every file is written atomically.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from datetime import datetime
from pathlib import Path

from td3walker import checkpoint, files
from td3walker.config import TD3Config
from td3walker.errors import ARG, ARG_RESUME, CheckpointError, StorageError, TD3WalkerError
from td3walker.logs import RunLogger
from td3walker.policy import (AVERAGE_NAME, BEST_NAME, EVAL_POLICIES, POLICY_NAME, SNAPSHOTS,
                              average_evaluated_policies, eval_policy_path, evaluated_policy_files, load_policy_file,
                              snapshot_files, snapshot_path)

CONFIG_NAME = "config.toml"
BRANCH_NAME = "branch.json"  # in a branched run: where it came from and what changed
LOCK_NAME = ".lock"  # held (flock) by the process training in the run directory


def default_run_dir(config: TD3Config) -> Path:
    name = config.training.preset or config.env.id
    return Path("runs") / f"{name}-seed{config.training.seed}-{datetime.now():%Y%m%d-%H%M%S}"


class RunDir:
    """One run's directory, locked while open. ``create`` starts a new run, ``open`` an existing one."""

    def __init__(self, path: Path, config: TD3Config, lock):
        self.path, self.config, self._lock = path, config, lock
        self.logger: RunLogger | None = None  # opened once the directory is as training continues it

    @classmethod
    def check_new(cls, path: Path) -> None:
        """Raise unless ``path`` can hold a new run (new, or an empty directory)."""
        if (path / checkpoint.CHECKPOINT_NAME).exists() or (path / POLICY_NAME).exists():
            raise TD3WalkerError(f"{ARG} {path} already holds a run: choose another, or continue it with "
                                 f"{ARG_RESUME} {path}", argument="run_dir")
        if path.exists() and not path.is_dir():
            raise TD3WalkerError(f"{ARG} {path} is a file, not a directory", argument="run_dir")
        held = sorted(p.name for p in path.iterdir()) if path.is_dir() else []
        if held:  # e.g. the logs of a run killed before its first checkpoint: not to be appended to
            shown = ", ".join(held[:4]) + (", ..." if len(held) > 4 else "")
            raise TD3WalkerError(f"{ARG} {path} is not empty (it holds {shown}): a new run starts in a new "
                                 f"or empty directory", argument="run_dir")

    @classmethod
    def create(cls, path: Path, config: TD3Config, tensorboard: bool = True) -> RunDir:
        """Make the directory, take its lock and write its config (checked with ``check_new`` first)."""
        try:
            path.mkdir(parents=True, exist_ok=True)
            lock = lock_run_dir(path)
            try:
                files.write_text(path / CONFIG_NAME, config.to_toml())
            except BaseException:
                cls(path, config, lock).close()
                raise
        except OSError as exc:
            raise TD3WalkerError(f"cannot write the run directory {path}: {exc.strerror or exc}") from None
        run_dir = cls(path, config, lock)
        run_dir.logger = RunLogger(path, tensorboard)
        return run_dir

    @classmethod
    def open(cls, path: Path) -> RunDir:
        """Lock an existing run directory and read its config."""
        if not (path / CONFIG_NAME).is_file():
            raise CheckpointError(f"{path} is not a run directory (no {CONFIG_NAME})")
        config = TD3Config.from_toml(path / CONFIG_NAME)
        return cls(path, config, lock_run_dir(path))

    def set_budget(self, total_steps: int) -> None:
        self.config = self.config.override("training.total_steps", total_steps)
        files.write_text(self.path / CONFIG_NAME, self.config.to_toml())

    def close(self) -> None:
        if self.logger is not None:
            self.logger.close()
            self.logger = None
        if self._lock is not None and hasattr(self._lock, "close"):  # no lock file where the OS has no fcntl
            self._lock.close()
        self._lock = None

    # -- files --------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.path / checkpoint.CHECKPOINT_NAME

    @property
    def policy_path(self) -> Path:
        return self.path / POLICY_NAME

    @property
    def best_path(self) -> Path:
        return self.path / BEST_NAME

    def eval_policy_path(self, env_steps: int) -> Path:
        return eval_policy_path(self.path, env_steps)

    def snapshot_path(self, env_steps: int) -> Path:
        return snapshot_path(self.path, env_steps)

    def save_average(self, from_step: int) -> None:
        """average.safetensors: the weight average of the policies evaluated from ``from_step`` on."""
        average_evaluated_policies(self.path, from_step).save(self.path / AVERAGE_NAME)

    def resumable_checkpoint(self) -> Path:
        """The checkpoint a resume starts from (the one before the newest if that is unreadable)."""
        if not self.checkpoint_path.exists() and not (self.path / checkpoint.PREVIOUS_NAME).exists():
            raise CheckpointError(f"{self.path} has no checkpoint: it was stopped before its first one. Start it "
                                  f"again from its config with `td3walker train --restart {self.path}`, or remove it")
        return checkpoint.usable(self.checkpoint_path)

    def write_checkpoint(self, state, replay, loop: dict, arrays: dict) -> None:
        checkpoint.save(self.checkpoint_path, state, replay, loop, arrays)

    def check_room(self, bytes_needed: int) -> None:
        """Fail now, not at the next checkpoint, when the disk cannot hold that checkpoint."""
        free = files.free_bytes(self.path)
        if free is not None and free < bytes_needed:
            raise StorageError(f"{self.path}: {free / 2**20:,.0f} MiB free on its disk, but its next checkpoint "
                               f"needs about {bytes_needed / 2**20:,.0f} MiB: free some space, or move the run")

    # -- resume ---------------------------------------------------------------------------
    def cut_back(self, env_steps: int, tensorboard: bool = True) -> None:
        """Make the directory as it was at the checkpoint's ``env_steps``: drop the log rows and
        policies written after it, then open the logs to append."""
        for orphan in files.remove_orphans(self.path):  # what a killed write left behind
            print(f"td3walker: removed {orphan}, left by a write that was cut short", flush=True)
        truncate_logs(self.path, env_steps)
        roll_back_policies(self.path, env_steps, self.config.training.average_from)
        self.logger = RunLogger(self.path, tensorboard)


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
        files.write_text(path, "".join(kept))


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


def copy_for_branch(source: Path, run_dir: Path, config: TD3Config, record: dict) -> None:
    """``run_dir`` as a copy of ``source`` but for its TensorBoard events, with ``config`` and
    ``branch.json`` (``record``). Made beside its place and renamed into it, so that a failed
    copy leaves no half a branch."""
    staging = run_dir.with_name(f".{run_dir.name}.branching")
    try:
        shutil.rmtree(staging, ignore_errors=True)
        def ignored(folder: str, names: list[str]) -> list[str]:  # events, temporaries and the lock stay
            return files.ignore_temporaries(folder, names) + [n for n in names if n in ("tb", LOCK_NAME)]

        shutil.copytree(source, staging, ignore=ignored)
        at = checkpoint.read_loop_state(checkpoint.usable(staging / checkpoint.CHECKPOINT_NAME))  # as copied
        files.write_text(staging / CONFIG_NAME, config.to_toml())
        record = {"source": record["source"], "env_steps": at["env_steps"], "episodes": at["episodes"],
                  "changed": record["changed"]}
        if (source / BRANCH_NAME).is_file():  # the source was itself a branch: keep the chain
            record["source_branch"] = json.loads((source / BRANCH_NAME).read_text())
        files.write_text(staging / BRANCH_NAME, json.dumps(record, indent=1) + "\n")
        if run_dir.exists():
            run_dir.rmdir()
        os.replace(staging, run_dir)
    except OSError as exc:
        raise TD3WalkerError(f"could not copy {source} to {run_dir}: {exc}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)

"""Training metrics: one CSV row per episode, one per evaluation, and TensorBoard events.

Every row is flushed as it is written, so a crash loses nothing that was logged. TensorBoard
events are written in the training thread with tensorboardX's own event writer (not its
background thread, which hangs the run when the disk fills); a failed write raises
``StorageError``.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any

from td3walker.errors import StorageError

TB_FLUSH_SECONDS = 10

EPISODE_FIELDS = ("episode", "env_steps", "return", "training_return", "length", "fell", "reached_goal",
                  "sigma", "wall_seconds")
EVAL_FIELDS = ("env_steps", "episodes", "mean", "std", "min", "max", "fall_rate", "goal_rate",
               "mean_length", "wall_seconds")


class CsvLog:
    """Append-only CSV with a fixed header (written once, kept when reopened)."""

    def __init__(self, path: Path, fields: tuple[str, ...]):
        self.fields = fields
        new = not path.exists() or path.stat().st_size == 0
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=fields)
        if new:
            self._writer.writeheader()
            self._file.flush()

    def write(self, row: dict[str, Any]) -> None:
        try:
            self._writer.writerow({k: _fmt(row[k]) for k in self.fields})
            self._file.flush()
        except OSError as exc:
            raise StorageError(f"cannot write {self._file.name}: {exc.strerror or exc}") from None

    def close(self) -> None:
        try:
            self._file.close()
        except OSError:  # a full disk: what could be written was, row by row
            pass


class TensorBoardLog:
    """Scalars as TensorBoard events in ``folder``, written synchronously and flushed every few seconds."""

    def __init__(self, folder: Path):
        from tensorboardX.event_file_writer import EventsWriter

        try:
            folder.mkdir(parents=True, exist_ok=True)
            self._writer = EventsWriter(str(folder / "events"))
        except OSError as exc:
            raise StorageError(f"cannot write TensorBoard events in {folder}: {exc.strerror or exc}") from None
        self.folder, self._flushed = folder, time.monotonic()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        from tensorboardX.proto import event_pb2
        from tensorboardX.summary import scalar

        try:
            for name, value in values.items():
                self._writer.write_event(event_pb2.Event(wall_time=time.time(), step=int(step),
                                                         summary=scalar(name, float(value))))
            if time.monotonic() - self._flushed > TB_FLUSH_SECONDS:
                self._writer.flush()
                self._flushed = time.monotonic()
        except OSError as exc:
            raise StorageError(f"cannot write TensorBoard events in {self.folder}: {exc.strerror or exc}") from None

    def close(self) -> None:
        try:
            self._writer.close()
        except OSError:
            pass


def _fmt(value: Any) -> Any:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


def read_csv(path: Path) -> list[dict[str, float]]:
    with Path(path).open(newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def is_run_dir(path: Path) -> bool:
    return (Path(path) / "episodes.csv").is_file()


def read_run(run_dir: str | Path) -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """A run's logs as (episode rows, evaluation rows), numbers as floats: the one loader every
    report, plot and table reads runs with. A TD3WalkerError names what is missing or unreadable."""
    from td3walker.errors import TD3WalkerError

    run_dir = Path(run_dir)
    if not is_run_dir(run_dir):
        raise TD3WalkerError(f"{run_dir} is not a run directory (no episodes.csv)")
    evals_csv = run_dir / "evaluations.csv"
    try:
        episodes = read_csv(run_dir / "episodes.csv")
        evals = read_csv(evals_csv) if evals_csv.is_file() else []
    except (ValueError, KeyError, TypeError) as exc:  # TypeError: a row cut short
        raise TD3WalkerError(f"{run_dir}: unreadable CSV ({exc})") from None
    for name, rows, columns in (("episodes.csv", episodes, ("episode", "env_steps", "return")),
                                ("evaluations.csv", evals, ("episodes", "env_steps", "mean"))):
        missing = [column for column in columns if rows and column not in rows[0]]
        if missing:
            raise TD3WalkerError(f"{run_dir / name}: unreadable CSV (no column {', '.join(map(repr, missing))})")
    return episodes, evals


class RunLogger:
    """The run directory's ``episodes.csv``, ``evaluations.csv`` and ``tb/`` events."""

    def __init__(self, run_dir: Path, tensorboard: bool = True):
        self.episodes = CsvLog(run_dir / "episodes.csv", EPISODE_FIELDS)
        self.evaluations = CsvLog(run_dir / "evaluations.csv", EVAL_FIELDS)
        self._tb = TensorBoardLog(run_dir / "tb") if tensorboard else None

    def episode(self, row: dict[str, Any]) -> None:
        self.episodes.write(row)
        self.scalars(row["env_steps"], {"episode/return": row["return"], "episode/length": row["length"],
                                        "episode/training_return": row["training_return"],
                                        "train/sigma": row["sigma"]})

    def evaluation(self, row: dict[str, Any]) -> None:
        self.evaluations.write(row)
        self.scalars(row["env_steps"], {"eval/mean": row["mean"], "eval/std": row["std"],
                                        "eval/fall_rate": row["fall_rate"]})

    def scalars(self, step: int, values: dict[str, float]) -> None:
        if self._tb is not None:
            self._tb.scalars(step, values)

    def close(self) -> None:
        self.episodes.close()
        self.evaluations.close()
        if self._tb is not None:
            self._tb.close()

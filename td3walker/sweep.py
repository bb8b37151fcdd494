"""``td3walker sweep``: every (variant, seed) of a sweep file as a Ray task, on this machine or a cluster.

Each run is an ordinary run directory, ``OUT/VARIANT-seedS``, trained by one Ray task with one
CPU. Ray tasks, not Tune trials: a run already checkpoints, resumes bit for bit and logs
itself, so the sweep needs only what tasks give, scheduling over the machines and a retry when
a worker dies (``max_retries``); a retried task resumes from the run's last checkpoint. A run
already trained is kept; one stopped (Ctrl-C, a crash, a reboot) is resumed by the next sweep.

Ctrl-C asks every running run to save its checkpoint and stop (a file ``OUT/.stop`` that each
task watches; on a cluster OUT is on storage every machine shares).
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from td3walker import checkpoint
from td3walker.config import TD3Config
from td3walker.errors import ARG, TD3WalkerError, install_extra
from td3walker.rundir import CONFIG_NAME, LOCK_NAME
from td3walker.sweep_file import SWEEP_COPY, Sweep, SweepRun

STOP_NAME = ".stop"
RETRIES = 3  # a run's task is tried again this often when its worker process dies
WORKER_NICENESS = "RAY_worker_niceness"  # Ray's setting, read from the environment when it starts
STOP_WAIT_SECONDS = 300  # how long Ctrl-C waits for the runs to save their checkpoints


# -- what a run directory holds -----------------------------------------------------------

def trained(run_dir: Path) -> tuple[int, float] | None:
    """(env steps, seconds on the run's clock) of the run's last usable checkpoint; None when it has none."""
    path = run_dir / checkpoint.CHECKPOINT_NAME
    if not path.exists() and not path.with_name(checkpoint.PREVIOUS_NAME).exists():
        return None
    loop = checkpoint.read_loop_state(checkpoint.usable(path))
    return int(loop["env_steps"]), float(loop["wall_seconds"])


def trained_steps(run_dir: Path) -> int | None:
    """Env steps of the run's last usable checkpoint; None when it has none."""
    done = trained(run_dir)
    return None if done is None else done[0]


# how many threads compute a run: it sets the speed and, at some widths, the last bits of the learner's sums
# (docs/tried.md), not the recipe; a kept run trained with another count is kept
NOT_COMPARED = ("training.learner_threads",)


def _compared(config: TD3Config) -> dict[str, object]:
    return {key: value for key, value in config.flat().items() if key not in NOT_COMPARED}


def check_kept(run: SweepRun, run_dir: Path) -> str:
    """'new', 'restart' (never checkpointed), 'resume' or 'done'; a TD3WalkerError when the
    directory holds a run of other settings (only a budget below the sweep's may differ)."""
    if not (run_dir / CONFIG_NAME).is_file():
        held = sorted(p.name for p in run_dir.iterdir() if p.name != LOCK_NAME) if run_dir.is_dir() else []
        if held or (run_dir.exists() and not run_dir.is_dir()):
            raise TD3WalkerError(f"{run_dir} is in the sweep's way: it holds no run ({CONFIG_NAME}) but "
                                 f"{', '.join(held[:3]) or 'is a file'}; move it away")
        return "new"  # or created and stopped before its config was written: only its lock file
    kept = _compared(TD3Config.from_toml(run_dir / CONFIG_NAME))
    wanted = _compared(run.config)
    done = trained(run_dir)
    steps = None if done is None else done[0]
    if steps is not None and steps >= wanted["training.total_steps"]:
        wanted["training.total_steps"] = kept["training.total_steps"]  # trained past the budget: as good
    elif steps is not None and kept["training.total_steps"] < wanted["training.total_steps"]:
        wanted["training.total_steps"] = kept["training.total_steps"]  # a raised budget: resumed further
    changed = [f"{key} = {kept[key]!r}, the sweep's {wanted[key]!r}" for key in wanted if kept.get(key) != wanted[key]]
    if changed:
        raise TD3WalkerError(f"{run_dir} holds a run with other settings ({'; '.join(changed[:3])}): move it "
                             f"away, or give the sweep another --out")
    if steps is None:
        return "restart"
    return "done" if run.config.training.budget_spent(*done) else "resume"


# -- one run, in a Ray worker --------------------------------------------------------------

def _not_training_yet(signum, frame) -> None:
    """SIGTERM before the run's loop listens for it: ignored; the watcher sends it again once it does."""


def _watch_for_stop(stop_file: Path, finished: threading.Event) -> None:
    """SIGTERM this process once ``stop_file`` appears and the run's loop listens (its StopFlag):
    the run then saves its checkpoint at the end of its chunk and stops."""
    while not finished.wait(0.1):
        if stop_file.exists() and signal.getsignal(signal.SIGTERM) is not _not_training_yet:
            os.kill(os.getpid(), signal.SIGTERM)
            return


def settle(config: TD3Config, path: Path) -> str:
    """check_kept's state of ``path`` for ``config``, a run stopped before its first checkpoint (or before
    its config) cleared away first and then 'new': from here on the directory holds what the run to come logs."""
    from td3walker.loop import clear_unchecked

    state = check_kept(SweepRun("", 0, config), path)
    if state == "restart":
        clear_unchecked(path)
        state = "new"
    if state == "new" and path.exists():  # created and killed before its config: only its lock
        (path / LOCK_NAME).unlink(missing_ok=True)
        path.rmdir()
    return state


def train_or_continue(config: TD3Config, path: Path):
    """Train ``config`` in ``path``, or go on with the run there (resume, or start again one never
    checkpointed): (its state as settle says, the RunResult, None when it was trained already)."""
    from td3walker import api

    state = settle(config, path)
    if state == "done":
        return state, None
    return state, (api.train(config, path) if state == "new"
                   else api.resume(path, config.training.total_steps))  # check_kept: the kept budget is not above it


def train_run(run_dir: str, config_toml: str, stop_file: str) -> dict:
    """Train, resume or keep one sweep run; its summary. Runs in a Ray worker."""
    from td3walker.logs import read_run

    path = Path(run_dir)
    config = TD3Config.from_dict(tomllib.loads(config_toml), source=f"{path} (from the sweep)")
    if Path(stop_file).exists():  # the sweep is stopping: not started
        return {"state": "not started", "env_steps": trained_steps(path) or 0, "best_eval": None, "interrupted": True}
    finished = threading.Event()
    previous = signal.signal(signal.SIGTERM, _not_training_yet)
    threading.Thread(target=_watch_for_stop, args=(Path(stop_file), finished), daemon=True).start()
    try:
        state, result = train_or_continue(config, path)
        if result is None:
            evals = read_run(path)[1]
            return {"state": "kept", "env_steps": trained_steps(path), "interrupted": False,
                    "best_eval": max((row["mean"] for row in evals), default=None)}
        return {"state": "resumed" if state == "resume" else "trained", "env_steps": result.env_steps,
                "best_eval": result.best_eval, "interrupted": result.interrupted,
                "wall_seconds": result.wall_seconds}
    finally:
        finished.set()
        signal.signal(signal.SIGTERM, previous)


# -- the sweep, from the driver --------------------------------------------------------------

@dataclass
class SweepOutcome:
    out: Path
    finished: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False


class Progress:
    """A line per run started and finished, and a bar: runs done, running, queued; env steps/s."""

    def __init__(self, total: int, done: int, show: bool):
        from tqdm import tqdm

        show = show and sys.stderr.isatty()  # in a log file, the lines alone: a bar redrawn there piles up
        self.bar = tqdm(total=total, initial=done, unit="run", disable=not show, dynamic_ncols=True)
        self.show = show
        self._seen: dict[str, int] = {}  # a running run's env steps at the last reading
        self._rate_since = time.monotonic()
        self._stepped = 0

    def say(self, line: str) -> None:
        if self.show:
            self.bar.write(line)
        else:
            print(line, flush=True)

    def update(self, running: dict[str, Path], queued: int) -> None:
        for name, run_dir in running.items():
            steps = _last_env_steps(run_dir / "episodes.csv")
            if steps is not None:
                self._stepped += max(0, steps - self._seen.get(name, steps))
                self._seen[name] = steps
        elapsed = time.monotonic() - self._rate_since
        rate = self._stepped / elapsed if elapsed > 0 else 0.0
        if elapsed > 30:  # a rate over the last half minute or so
            self._rate_since, self._stepped = time.monotonic(), 0
        self.bar.set_postfix_str(f"running {len(running)}, queued {queued}, {rate:.0f} env steps/s", refresh=True)

    def done(self, name: str) -> None:
        self._seen.pop(name, None)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def _last_env_steps(episodes_csv: Path) -> int | None:
    """The env steps of the last episode logged (read from the file's end), None if none yet."""
    try:
        with episodes_csv.open("rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 512))
            lines = f.read().decode(errors="replace").splitlines()
        return int(lines[-1].split(",")[1]) if len(lines) >= 2 else None
    except (OSError, ValueError, IndexError):
        return None


def _check_reachable(address: str) -> None:
    """A HOST:PORT that nothing answers at, said at once (Ray itself retries for minutes)."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" and other forms Ray resolves itself
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as exc:
        raise TD3WalkerError(f"{ARG} {address}: no Ray head answers there ({exc.strerror or exc}); start one with "
                             f"`ray start --head` and give its address", argument="address") from None


def start_ray(address: str | None, jobs: int | None):
    try:
        import ray
    except ImportError:
        raise TD3WalkerError(f"td3walker sweep runs on Ray, which is not installed: {install_extra('sweep')}") from None
    options = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    try:
        if address is None:  # this machine: a CPU per run
            # Ray starts its workers at nice 15: beside any other work a run then compiles and trains
            # many times slower (measured: docs/guide.md, "Sweeps"); at 0 it runs as `td3walker train`
            os.environ.setdefault(WORKER_NICENESS, "0")
            # "local": a Ray of its own, even where `ray start` left one running
            ray.init(address="local", num_cpus=jobs or os.cpu_count(), object_store_memory=128 * 2**20, **options)
        else:
            _check_reachable(address)
            ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise TD3WalkerError(f"{'--address ' + address if address else 'Ray'}: cannot start ({exc})",
                             argument="address" if address else None) from None
    return ray


def run_sweep(sweep: Sweep, out: str | Path, address: str | None = None, jobs: int | None = None,
              progress: bool = True) -> SweepOutcome:
    """Train every run of ``sweep`` not yet trained into ``out``, ``jobs`` at a time (default:
    a run per CPU of this machine, or of the cluster at ``address``)."""
    out = Path(out).resolve()  # every machine of a cluster sees the runs at this path
    runs = sweep.runs()
    states = {run.name: check_kept(run, out / run.name) for run in runs}  # all checked before any trains
    outcome = SweepOutcome(out, finished=[r.name for r in runs if states[r.name] == "done"])
    queue = [run for run in runs if states[run.name] != "done"]
    ray = start_ray(address, jobs) if queue else None
    show = None
    try:
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / SWEEP_COPY).write_text(sweep.text)
            (out / STOP_NAME).unlink(missing_ok=True)  # left by a sweep stopped before
        except OSError as exc:
            raise TD3WalkerError(f"{ARG} {out}: cannot write it ({exc.strerror or exc})", argument="out") from None
        show = Progress(len(runs), len(outcome.finished), progress)
        show.say(f"sweep {sweep.name}: {len(runs)} runs in {out} ({len(outcome.finished)} already trained, "
                 f"{len(queue)} to train)")
        if ray is not None:
            _run_queue(ray, queue, states, out, jobs, outcome, show)
    finally:
        if show is not None:
            show.close()
        if ray is not None:
            (out / STOP_NAME).unlink(missing_ok=True)
            ray.shutdown()
    return outcome


def _run_queue(ray, queue: list[SweepRun], states: dict[str, str], out: Path, jobs: int | None,
               outcome: SweepOutcome, show: Progress) -> None:
    """Keep ``jobs`` runs going until the queue is trained (Ctrl-C: stop them cleanly)."""
    jobs = jobs or max(1, int(ray.cluster_resources().get("CPU", 1)))
    task = ray.remote(num_cpus=1, max_retries=RETRIES, max_calls=1)(train_run)
    running: dict = {}  # object ref -> run
    main_thread = threading.current_thread() is threading.main_thread()
    # Ctrl-C (or kill -INT) stops the sweep cleanly even where its shell ignores SIGINT, as a
    # script's background job (`td3walker sweep FILE &`) does; `td3walker train` takes it likewise
    previous = signal.signal(signal.SIGINT, signal.default_int_handler) if main_thread else None
    try:
        while queue or running:
            while queue and len(running) < jobs:
                run = queue.pop(0)
                running[task.remote(str(out / run.name), run.config.to_toml(), str(out / STOP_NAME))] = run
                show.say(f"started  {run.name} ({states[run.name].replace('restart', 'new')})")
            ready, _ = ray.wait(list(running), num_returns=1, timeout=2.0)
            for ref in ready:
                _collect(ray, ref, running.pop(ref), outcome, show)
            show.update({r.name: out / r.name for r in running.values()}, len(queue))
    except KeyboardInterrupt:
        outcome.interrupted = True
        _stop_running(ray, running, out, outcome, show)
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)


def _collect(ray, ref, run: SweepRun, outcome: SweepOutcome, show: Progress) -> None:
    try:
        result = ray.get(ref)
    except Exception as exc:  # the run's own error, or its worker died RETRIES + 1 times
        cause = getattr(exc, "cause", None) or exc
        message = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        outcome.failed[run.name] = message
        show.say(f"failed   {run.name}: {message}")
        show.done(run.name)
        return
    best = "none" if result["best_eval"] is None else f"{result['best_eval']:.1f}"
    if result["interrupted"]:
        outcome.interrupted = True
        show.say(f"stopped  {run.name} at {result['env_steps']:,} env steps (resumed by the next sweep)")
        return
    outcome.finished.append(run.name)
    took = f" in {result['wall_seconds']:.0f} s" if "wall_seconds" in result else ""
    show.say(f"finished {run.name}: {result['env_steps']:,} env steps{took}, best eval {best}")
    show.done(run.name)


def _stop_running(ray, running: dict, out: Path, outcome: SweepOutcome, show: Progress) -> None:
    """Ctrl-C: every running run saves its checkpoint and stops; a second Ctrl-C stops at once."""
    show.say(f"stopping: {len(running)} runs save their checkpoints (Ctrl-C again to stop now; "
             f"the same command resumes the sweep)")
    (out / STOP_NAME).touch()
    deadline = time.monotonic() + STOP_WAIT_SECONDS
    try:
        while running and time.monotonic() < deadline:
            ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for ref in ready:
                _collect(ray, ref, running.pop(ref), outcome, show)
    except KeyboardInterrupt:
        show.say("stopped now: those runs resume from their last periodic checkpoint")
    print(f"td3walker: sweep interrupted; run the same command to finish it", file=sys.stderr)

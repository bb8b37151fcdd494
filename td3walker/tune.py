"""``td3walker tune``: search a tune file's ranges with Optuna's sampler through Ray Tune, stop the
poor trials early (ASHA), then train the best settings and the preset as it is on every seed.

A trial is an ordinary run directory, ``OUT/trials/TRIAL``, trained on the file's first seed by
one Ray Tune trial with one CPU; each of its evaluations is reported to Tune as it is logged.
What a trial is scored by is the mean of its evaluations so far, the area under its learning
curve: a trial that learns fast and holds what it learned scores more than one that ends high
after a slow start. ASHA compares the trials at the same env steps and stops the worse ones.
The best trial that trained its whole budget is then confirmed as a sweep (``OUT/confirm.toml``,
its runs in ``OUT/confirm``): the preset as it is and the best settings, on every seed.
"""

from __future__ import annotations

import csv
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ray import tune
from ray.tune.schedulers import ASHAScheduler
from ray.tune.search.optuna import OptunaSearch

from td3walker.errors import ARG, TD3WalkerError
from td3walker.logs import read_csv
from td3walker.sweep import settle, start_ray, train_or_continue
from td3walker.tune_file import SearchRange, TuneFile, parse_tune

METRIC = "score"  # the mean of a trial's evaluations so far
TIME = "env_steps"  # what ASHA compares trials at
TUNE_DIR = "tune"  # Ray Tune's own experiment folder, under OUT
TRIALS_DIR = "trials"  # the trials' run directories, under OUT
TRIALS_CSV = "trials.csv"  # every trial's settings and scores
TUNE_COPY = "tune.toml"  # the tune file as run
CONFIRM = "confirm"  # the sweep of the best settings and the preset, OUT/confirm.toml and its runs OUT/confirm


@dataclass
class Trial:
    trial_id: str
    params: dict[str, Any]
    env_steps: int  # trained
    score: float | None  # the mean of its evaluations
    last: float | None  # its last evaluation
    stopped_early: bool
    error: str | None = None


@dataclass
class TuneOutcome:
    out: Path
    trials: list[Trial] = field(default_factory=list)
    best: Trial | None = None
    interrupted: bool = False


# -- one trial, in a Ray Tune worker -----------------------------------------------------------

def run_trial(params: dict[str, Any], *, tune_text: str, name: str, source: str, out: str) -> None:
    """Train the trial's settings in OUT/trials/TRIAL, reporting each evaluation to Tune as it is logged.
    A trial started again (a restored tune) resumes its run from the last checkpoint, or trains it again when
    it has none, and reports again from its first evaluation: ASHA has its earlier reports already, and they
    come out the same."""
    config = parse_tune(tune_text, name, source).trial_config(params)
    run_dir = Path(out) / TRIALS_DIR / tune.get_context().get_trial_id()
    settle(config, run_dir)  # before the first look: a trial started again reports none of the logs it drops
    failed: list[BaseException] = []

    def train() -> None:
        try:
            train_or_continue(config, run_dir)
        except BaseException as exc:
            failed.append(exc)

    worker = threading.Thread(target=train, name="td3walker-trial", daemon=True)
    worker.start()
    means: dict[int, float] = {}  # by env steps: a resume's cut-back rows, logged again, count once
    while True:
        ended = not worker.is_alive()  # before the last reading, so that it has every evaluation
        for row in _evaluations(run_dir):
            steps = int(row["env_steps"])
            if steps > max(means, default=-1):
                means[steps] = row["mean"]
                tune.report({TIME: steps, METRIC: sum(means.values()) / len(means), "eval": row["mean"]})
        if ended:
            break
        worker.join(1.0)
    if failed:
        raise failed[0]


def _evaluations(run_dir: Path) -> list[dict[str, float]]:
    """The evaluations logged so far (a row being written is read at the next look)."""
    try:
        rows = read_csv(run_dir / "evaluations.csv")
    except (OSError, ValueError, TypeError, KeyError):
        return []
    return [row for row in rows if row.get("mean") is not None]


# -- the search, from the driver ----------------------------------------------------------------

def _space(search: tuple[SearchRange, ...]) -> dict[str, Any]:
    space = {}
    for r in search:
        if r.choices is not None:
            space[r.key] = tune.choice(list(r.choices))
        elif r.integer:
            space[r.key] = (tune.lograndint if r.log else tune.randint)(int(r.low), int(r.high) + 1)  # high included
        else:
            space[r.key] = (tune.loguniform if r.log else tune.uniform)(r.low, r.high)
    return space


class TrialLines(tune.Callback):
    """A line per trial started, ended (early or not) or failed."""

    def on_trial_start(self, iteration, trials, trial, **info):
        print(f"started  trial {trial.trial_id}: {_settings(trial.config)}", flush=True)

    def on_trial_complete(self, iteration, trials, trial, **info):
        result = trial.last_result or {}
        steps, score = result.get(TIME), result.get(METRIC)
        print(f"ended    trial {trial.trial_id} at {steps or 0:,} env steps, score "
              f"{'-' if score is None else f'{score:.1f}'}", flush=True)

    def on_trial_error(self, iteration, trials, trial, **info):
        print(f"failed   trial {trial.trial_id}", flush=True)


def _settings(params: dict[str, Any]) -> str:
    return ", ".join(f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}"
                     for key, value in params.items())


def run_tune(spec: TuneFile, out: str | Path, address: str | None = None, jobs: int | None = None) -> TuneOutcome:
    """Search ``spec``'s ranges with ``spec.trials`` trials, ``jobs`` at a time; its trials and best one.
    A tune stopped by Ctrl-C goes on from Ray Tune's saved state when run again with the same file."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # a line per trial is ours to print (TrialLines)
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Ray Tune's own tables, which verbose=0 then silences
    out = Path(out).resolve()
    copy = out / TUNE_COPY
    try:
        if copy.is_file() and copy.read_text() != spec.text:
            raise TD3WalkerError(f"{ARG} {out} holds a tune of another file ({copy}): give another --out, or "
                                 f"move it away", argument="out")
        out.mkdir(parents=True, exist_ok=True)
        copy.write_text(spec.text)
    except OSError as exc:
        raise TD3WalkerError(f"{ARG} {out}: cannot write it ({exc.strerror or exc})", argument="out") from None
    ray = start_ray(address, jobs)
    try:
        trainable = tune.with_resources(
            tune.with_parameters(run_trial, tune_text=spec.text, name=spec.name, source=spec.source, out=str(out)),
            {"cpu": 1})
        experiment = out / TUNE_DIR
        if tune.Tuner.can_restore(str(experiment)):  # stopped before: its finished trials kept, the rest run again
            print(f"tune {spec.name}: going on from {experiment}", flush=True)
            tuner = tune.Tuner.restore(str(experiment), trainable, resume_unfinished=True, resume_errored=True,
                                       param_space=_space(spec.search))
        else:
            tuner = tune.Tuner(
                trainable,
                param_space=_space(spec.search),
                tune_config=tune.TuneConfig(
                    metric=METRIC, mode="max", num_samples=spec.trials,
                    max_concurrent_trials=jobs or max(1, int(ray.cluster_resources().get("CPU", 1))),
                    search_alg=OptunaSearch(seed=spec.seeds[0]),  # TPE, seeded: a file asks the same first trials
                    scheduler=ASHAScheduler(time_attr=TIME, max_t=spec.steps, grace_period=spec.grace_steps)),
                run_config=tune.RunConfig(name=TUNE_DIR, storage_path=str(out), verbose=0,
                                          callbacks=[TrialLines()]))
        results = tuner.fit()
    finally:
        ray.shutdown()
    outcome = TuneOutcome(out, [_trial(result, spec.steps) for result in results])
    outcome.interrupted = results.num_terminated + results.num_errors < spec.trials
    finished = [t for t in outcome.trials if t.score is not None and t.env_steps >= spec.steps]
    outcome.best = max(finished or [t for t in outcome.trials if t.score is not None], key=lambda t: t.score,
                       default=None)
    _write_trials(outcome, out / TRIALS_CSV, spec)
    return outcome


def _trial(result, steps: int) -> Trial:
    metrics = result.metrics or {}
    trained = int(metrics.get(TIME, 0))
    error = None if result.error is None else (str(result.error).strip().splitlines() or ["failed"])[-1]
    return Trial(metrics.get("trial_id", Path(result.path).name), dict(result.config or {}), trained, metrics.get(METRIC),
                 metrics.get("eval"), trained < steps and error is None, error)


def _best_first(trials: list[Trial]) -> list[Trial]:
    return sorted(trials, key=lambda t: -(t.score if t.score is not None else float("-inf")))


def _write_trials(outcome: TuneOutcome, path: Path, spec: TuneFile) -> None:
    keys = [r.key for r in spec.search]
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["trial", *keys, "env_steps", METRIC, "last_eval", "stopped_early", "error"])
        for t in _best_first(outcome.trials):
            writer.writerow([t.trial_id, *(t.params.get(k) for k in keys), t.env_steps, t.score, t.last,
                             t.stopped_early, t.error or ""])


def render_trials(outcome: TuneOutcome, spec: TuneFile) -> str:
    """The trials, best first: their settings, env steps trained, score, last evaluation."""
    from td3walker.reports import table

    keys = [r.key for r in spec.search]
    rows = []
    for t in _best_first(outcome.trials):
        state = t.error or ("stopped early" if t.stopped_early else "whole budget")
        rows.append([t.trial_id + (" (best)" if t is outcome.best else ""),
                     *(f"{t.params[k]:.4g}" if isinstance(t.params.get(k), float) else str(t.params.get(k)) for k in keys),
                     f"{t.env_steps:,}", "-" if t.score is None else f"{t.score:.1f}",
                     "-" if t.last is None else f"{t.last:.1f}", state])
    header = ["trial", *keys, "env steps", f"{METRIC} (mean eval)", "last eval", "ended"]
    return "\n".join(table(header, rows, markdown=False))

"""What a run reached and when: its first evaluation at or above a threshold, and how well it held.

For each threshold X a run's report gives the env steps, training episodes and wall time to
its first evaluation >= X, the share of its later evaluations >= X and the worst of them; and
its best and final evaluations. With ``windows`` (spans of env steps), the mean score and fall
rate of the evaluations in each span and the share of its training episodes that fell. With
``snapshots``, the run's snapshots (``training.snapshot_every``) are played on the episodes of
its own evaluations, a finer grid that the run itself did not pay for; their scores are kept in
``RUN_DIR/snapshot-evaluations.csv`` so that none is played twice.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import time
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path

from td3walker.config import TD3Config, env_id_of
from td3walker.errors import TD3WalkerError
from td3walker.evaluate import run_episodes, training_eval_seed
from td3walker.files import write_text
from td3walker.logs import read_csv, read_run
from td3walker.policy import load_policy_file, snapshot_files

WALKER_THRESHOLDS = (250.0, 280.0, 300.0)  # the walkers: 300 is "solved"
LANDER_THRESHOLDS = (200.0, 250.0, 280.0)  # the lander: 200 is "solved"
SNAPSHOT_RESULTS = "snapshot-evaluations.csv"
SNAPSHOT_COLUMNS = ("env_steps", "mean", "std", "min", "fall_rate", "episodes", "run_seconds", "eval_seconds")


@dataclass(frozen=True)
class Milestone:
    threshold: float
    env_steps: int | None  # of the first evaluation >= threshold (None: never)
    episodes: int | None  # training episodes ended by then
    wall_seconds: float | None  # the run's clock when that score was known
    later_share: float | None  # of the evaluations after it, the share >= threshold
    later_worst: float | None  # and the worst of them


@dataclass(frozen=True)
class RunReport:
    run_dir: Path
    env_id: str
    env_steps: int  # trained
    evaluations: int
    best: float | None
    best_at: int | None
    final: float | None
    milestones: list[Milestone]
    snapshot_milestones: list[Milestone] = field(default_factory=list)  # on the snapshots' finer grid
    windows: list[Window] = field(default_factory=list)


@dataclass(frozen=True)
class Window:
    after: int  # env steps, excluded: the window is (after, until]
    until: int | None  # included; None: to the end of the run
    evaluations: int  # that ended in the window
    mean: float | None  # the mean of their means
    fall_rate: float | None  # the mean of their fall rates (None: not logged)
    episodes: int  # training episodes that ended in the window
    training_falls: float | None  # the share of them that fell (None: not logged)


# per task family: (the score that counts as solving it, gymnasium's; the thresholds a report shows)
TASK_SCORES = {"BipedalWalker": (300.0, WALKER_THRESHOLDS), "LunarLander": (200.0, LANDER_THRESHOLDS)}


def _task_scores(env_id: str) -> tuple[float, tuple[float, ...]] | None:
    return next((scores for family, scores in TASK_SCORES.items() if env_id.startswith(family)), None)


def solved_score(env_id: str) -> float | None:
    """The score that counts as solving the task: 300 on the walkers, 200 on the lander."""
    scores = _task_scores(env_id)
    return scores[0] if scores else None


def default_thresholds(env_id: str) -> tuple[float, ...] | None:
    scores = _task_scores(env_id)
    return scores[1] if scores else None


def milestones(rows: list[dict], thresholds, episodes_rows: list[dict], clock: str = "wall_seconds") -> list[Milestone]:
    """The milestones of evaluation ``rows`` (env_steps, mean, and the clock column), in step order."""
    rows = sorted(rows, key=lambda r: r["env_steps"])
    found = []
    for x in thresholds:
        first = next((i for i, row in enumerate(rows) if row["mean"] >= x), None)
        if first is None:
            found.append(Milestone(x, None, None, None, None, None))
            continue
        row, later = rows[first], [r["mean"] for r in rows[first + 1:]]
        episodes = sum(1 for e in episodes_rows if e["env_steps"] <= row["env_steps"])
        found.append(Milestone(x, int(row["env_steps"]), episodes, row.get(clock),
                               sum(m >= x for m in later) / len(later) if later else None,
                               min(later) if later else None))
    return found


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def windows_of(evals: list[dict], episodes: list[dict], spans) -> list[Window]:
    """For each span (after, until] of env steps: its evaluations' mean score and fall rate, and
    the share of the training episodes that ended in it that fell."""
    found = []
    for after, until in spans:
        def inside(row):
            return row["env_steps"] > after and (until is None or row["env_steps"] <= until)
        ev, ep = [r for r in evals if inside(r)], [r for r in episodes if inside(r)]
        found.append(Window(after, until, len(ev), _mean([r["mean"] for r in ev]),
                            _mean([r["fall_rate"] for r in ev]) if ev and "fall_rate" in ev[0] else None,
                            len(ep), _mean([r["fell"] for r in ep]) if ep and "fell" in ep[0] else None))
    return found


def report_run(run_dir: str | Path, thresholds=None, snapshots: bool = False, windows=()) -> RunReport:
    run_dir = Path(run_dir)
    episodes, evals = read_run(run_dir)
    if not (run_dir / "config.toml").is_file():
        raise TD3WalkerError(f"{run_dir} is not a run directory (no config.toml)")
    env_id = env_id_of(run_dir / "config.toml")
    thresholds = thresholds or default_thresholds(env_id)
    if not thresholds:
        raise TD3WalkerError(f"{run_dir} trained '{env_id}', which has no default threshold: give --threshold")
    best = max(evals, key=lambda r: r["mean"]) if evals else None
    report = RunReport(run_dir, env_id, int(episodes[-1]["env_steps"]) if episodes else 0, len(evals),
                       best["mean"] if best else None, int(best["env_steps"]) if best else None,
                       evals[-1]["mean"] if evals else None, milestones(evals, thresholds, episodes),
                       windows=windows_of(evals, episodes, windows))
    if snapshots:
        rows = evaluate_snapshots(run_dir, TD3Config.from_toml(run_dir / "config.toml"))
        for row in rows:  # when its score would have been known, had the run stopped to evaluate it
            row["known_seconds"] = row["run_seconds"] + row["eval_seconds"]
        report = dataclasses.replace(report, snapshot_milestones=milestones(rows, thresholds, episodes,
                                                                            clock="known_seconds"))
    return report


def evaluate_snapshots(run_dir: Path, config: TD3Config) -> list[dict]:
    """Every snapshot of the run played on its evaluations' episodes (those played before are read back)."""
    files = snapshot_files(run_dir)
    results = run_dir / SNAPSHOT_RESULTS
    done = {int(row["env_steps"]): row for row in read_csv(results)} if results.is_file() else {}
    t = config.training
    for step, path in files.items():
        if step in done:
            continue
        policy = load_policy_file(path)
        start = time.perf_counter()
        result = run_episodes(policy.act_float32, config.env.id, t.eval_episodes, training_eval_seed(t.seed),
                              policy=policy)  # as the run's own evaluations
        done[step] = {"env_steps": step, "mean": result.mean, "std": result.std, "min": result.min,
                      "fall_rate": result.fall_rate, "episodes": result.episodes,
                      "run_seconds": policy.metadata.get("wall_seconds", float("nan")),
                      "eval_seconds": time.perf_counter() - start}
        text = io.StringIO()  # kept as it goes: an interrupted report loses nothing
        writer = csv.DictWriter(text, SNAPSHOT_COLUMNS)
        writer.writeheader()
        writer.writerows(done[s] for s in sorted(done))
        write_text(results, text.getvalue())
    return [dict(done[s]) for s in sorted(done) if s in files]


def _cells(m: Milestone) -> list[str]:
    if m.env_steps is None:
        return [f">= {m.threshold:g}", "never", "-", "-", "-", "-"]
    clock = "-" if m.wall_seconds is None else f"{m.wall_seconds:.0f} s"
    share = "-" if m.later_share is None else f"{m.later_share:.0%}"
    worst = "-" if m.later_worst is None else f"{m.later_worst:.1f}"
    return [f">= {m.threshold:g}", f"{m.env_steps:,}", str(m.episodes), clock, share, worst]


def steps_text(n: int) -> str:
    """325000 -> 325k, 1525000 -> 1.525M: the short form windows are written in (else 2,494,328)."""
    if n % 1000 or n == 0:
        return f"{n:,}"
    return f"{n / 1e6:g}M" if n >= 1_000_000 else f"{n // 1000}k"


def parse_steps(text: str) -> int:
    """'325k' -> 325000, '1.5M' -> 1500000, '2000' -> 2000; ValueError if not a whole count."""
    scale = {"k": 1_000, "M": 1_000_000}.get(text[-1:], 1)
    try:  # decimal, not float: 1.025M is 1025000, where float gives 1024999.9999999999
        number = Decimal(text[:-1] if scale > 1 else text) * scale
    except InvalidOperation:
        raise ValueError(text) from None
    if not number.is_finite() or number < 0 or number != number.to_integral_value():
        raise ValueError(text)
    return int(number)


def parse_window(text: str) -> tuple[int, int | None]:
    """'AFTER:UNTIL' -> (after, until), UNTIL empty for the end of the run; ValueError if not so."""
    after, sep, until = text.partition(":")
    if not sep:
        raise ValueError(text)
    span = (parse_steps(after), parse_steps(until) if until else None)
    if span[1] is not None and span[1] <= span[0]:
        raise ValueError(text)
    return span


def _window_cells(w: Window) -> list[str]:
    span = f"({steps_text(w.after)}, {'end' if w.until is None else steps_text(w.until)}]"
    mean = "-" if w.mean is None else f"{w.mean:.1f}"
    falls = "-" if w.fall_rate is None else f"{w.fall_rate:.1%}"
    training = "-" if w.training_falls is None else f"{w.training_falls:.1%}"
    return [span, str(w.evaluations), mean, falls, str(w.episodes), training]


WINDOW_HEADER = ["run", "env steps", "evaluations", "mean", "falls", "training episodes", "fell"]


HEADER = ["run", "first evaluation", "env steps", "episodes", "wall time", "later >= it", "worst later"]


def render(reports: list[RunReport], markdown: bool = False) -> str:
    """One table: a row per run and threshold (and per snapshot threshold), then best and final."""
    rows = []
    for r in reports:
        for m in r.milestones:
            rows.append([str(r.run_dir)] + _cells(m))
        for m in r.snapshot_milestones:
            rows.append([f"{r.run_dir} (snapshots)"] + _cells(m))
    lines = table(HEADER, rows, markdown)
    windows = [[str(r.run_dir)] + _window_cells(w) for r in reports for w in r.windows]
    if windows:
        lines += [""] + table(WINDOW_HEADER, windows, markdown)
    lines.append("")
    for r in reports:
        best = "none" if r.best is None else f"{r.best:.1f} at {r.best_at:,}"
        final = "none" if r.final is None else f"{r.final:.1f}"
        lines.append(f"{r.run_dir}: {r.env_id}, {r.env_steps:,} env steps, {r.evaluations} evaluations; "
                     f"best {best}, final {final}")
    return "\n".join(lines)


def table(header: list[str], rows: list[list[str]], markdown: bool) -> list[str]:
    if markdown:
        return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
            ["| " + " | ".join(row) + " |" for row in rows]
    widths = [max(len(str(row[i])) for row in [header] + rows) for i in range(len(header))]
    return ["  ".join(str(cell).ljust(w) for cell, w in zip(row, widths)).rstrip() for row in [header] + rows]

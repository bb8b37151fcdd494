"""``td3walker sweep report``: per variant and per run, when the runs of a sweep first reached
the threshold, and how well they held it; and their curves overlaid, a band over the seeds.

A sweep's directory holds run directories named ``VARIANT-seedS`` (as ``benchmarks/learning-runs``
does), and the sweep file as it ran (``sweep.toml``: its threshold and its variants' order).
"""

from __future__ import annotations

import math
import statistics
import tomllib
from dataclasses import dataclass
from pathlib import Path

from td3walker.config import env_id_of
from td3walker.errors import TD3WalkerError
from td3walker.logs import is_run_dir, read_run
from td3walker.reports import milestones, solved_score, table
from td3walker.sweep_file import RUN_NAME, SWEEP_COPY


@dataclass(frozen=True)
class RunRow:
    variant: str
    seed: int
    run_dir: Path
    threshold: float
    trained: int  # env steps
    env_steps: int | None  # to the first evaluation >= threshold (None: never)
    episodes: int | None
    wall_seconds: float | None
    later_share: float | None  # of the evaluations after it, the share >= threshold
    best: float | None
    final: float | None
    final_at: int | None
    evals: list[tuple[int, float]]  # (env steps, mean), the curve


@dataclass(frozen=True)
class VariantRow:
    variant: str
    runs: int
    trained: tuple[int, int]  # the fewest and most env steps its runs trained
    solved: int
    median_steps: float | None  # over all runs, an unsolved one counting as later than any (None: most unsolved)
    steps_range: tuple[int, int] | None  # over the solved runs
    median_episodes: float | None  # the same rule as median_steps
    median_seconds: float | None  # the same rule as median_steps
    median_best: float | None
    median_final: float | None
    median_later_share: float | None  # over the solved runs


def sweep_runs(folder: Path, variants: list[str] | None = None) -> list[tuple[str, int, Path]]:
    """(variant, seed, run dir) of each ``VARIANT-seedS`` run in ``folder``, in the sweep's order."""
    if not folder.is_dir():
        raise TD3WalkerError(f"{folder} is not a directory of sweep runs")
    found = []
    for path in sorted(folder.iterdir()):
        match = RUN_NAME.fullmatch(path.name)
        if match and is_run_dir(path):
            found.append((match["variant"], int(match["seed"]), path))
    order = variants or _sweep_order(folder) or list(dict.fromkeys(v for v, _, _ in found))
    unknown = [v for v in variants or [] if v not in {f[0] for f in found}]
    if unknown:
        raise TD3WalkerError(f"no runs of variant '{unknown[0]}' in {folder}")
    runs = sorted((f for f in found if f[0] in order), key=lambda f: (order.index(f[0]), f[1]))
    if not runs:
        raise TD3WalkerError(f"{folder} holds no runs named VARIANT-seedS with logs")
    return runs


def sweep_copy(folder: Path) -> dict:
    """The sweep file a sweep kept beside its runs, parsed ({} if there is none)."""
    path = folder / SWEEP_COPY
    try:
        return tomllib.loads(path.read_text()) if path.is_file() else {}
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise TD3WalkerError(f"{path}: not valid TOML ({exc})") from None


def _sweep_order(folder: Path) -> list[str]:
    return list(sweep_copy(folder).get("variants", {}))


def run_row(variant: str, seed: int, run_dir: Path, threshold: float | None) -> RunRow:
    episodes, evals = read_run(run_dir)
    if threshold is None:
        env_id = env_id_of(run_dir / "config.toml")
        threshold = solved_score(env_id)
        if threshold is None:
            raise TD3WalkerError(f"{run_dir} trained '{env_id}', which has no score that counts as solved: "
                                 f"give --threshold")
    (first,) = milestones(evals, [threshold], episodes)
    trained = int(max([r["env_steps"] for r in evals[-1:] + episodes[-1:]], default=0))  # a run ends with an evaluation
    return RunRow(variant, seed, run_dir, threshold, trained, first.env_steps, first.episodes, first.wall_seconds,
                  first.later_share, max((r["mean"] for r in evals), default=None),
                  evals[-1]["mean"] if evals else None, int(evals[-1]["env_steps"]) if evals else None,
                  [(int(r["env_steps"]), r["mean"]) for r in evals])


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def median_to_solve(values: list) -> float | None:
    """The median over all runs of a cost to solve, a run that never solved counting as more than any."""
    median = statistics.median(math.inf if v is None else v for v in values)
    return None if math.isinf(median) else median


def variant_row(variant: str, rows: list[RunRow]) -> VariantRow:
    solved = [r for r in rows if r.env_steps is not None]
    steps = [r.env_steps for r in solved]
    trained = [r.trained for r in rows]
    return VariantRow(variant, len(rows), (min(trained), max(trained)), len(solved),
                      median_to_solve([r.env_steps for r in rows]), (min(steps), max(steps)) if steps else None,
                      median_to_solve([r.episodes for r in rows]), median_to_solve([r.wall_seconds for r in rows]),
                      _median(r.best for r in rows), _median(r.final for r in rows),
                      _median(r.later_share for r in solved))


def sweep_report(folder: str | Path, threshold: float | None = None,
                 variants: list[str] | None = None) -> tuple[list[VariantRow], list[RunRow]]:
    folder = Path(folder)
    threshold = threshold if threshold is not None else sweep_copy(folder).get("threshold")
    runs = [run_row(v, s, path, threshold) for v, s, path in sweep_runs(folder, variants)]
    names = list(dict.fromkeys(r.variant for r in runs))
    return [variant_row(v, [r for r in runs if r.variant == v]) for v in names], runs


def _n(value, pattern: str = "{:,.0f}") -> str:
    return "-" if value is None else pattern.format(value)


def _span(pair: tuple[int, int]) -> str:
    return f"{pair[0]:,}" if pair[0] == pair[1] else f"{pair[0]:,}-{pair[1]:,}"


def render(variant_rows: list[VariantRow], run_rows: list[RunRow], markdown: bool = False, per_run: bool = True) -> str:
    """The variants' table, then (``per_run``) the runs'."""
    thresholds = sorted({f"{r.threshold:g}" for r in run_rows})
    x = "/".join(thresholds)
    header = ["variant", "runs", "env steps trained", f"reached {x}", "median env steps", "range", "median episodes",
              "median wall time", "median best", "median final", f"median later >= {x}"]
    rows = [[v.variant, str(v.runs), _span(v.trained), str(v.solved), _n(v.median_steps),
             "-" if v.steps_range is None else _span(v.steps_range),
             _n(v.median_episodes), _n(v.median_seconds, "{:.0f} s"), _n(v.median_best, "{:.1f}"),
             _n(v.median_final, "{:.1f}"), _n(v.median_later_share, "{:.0%}")] for v in variant_rows]
    run_header = ["run", "env steps trained", f"env steps to {x}", "episodes", "wall time", "best", "final (at env steps)",
               f"later >= {x}"]
    runs = [[r.run_dir.name, _n(r.trained), _n(r.env_steps), _n(r.episodes), _n(r.wall_seconds, "{:.0f} s"), _n(r.best, "{:.1f}"),
             "-" if r.final is None else f"{r.final:.1f} ({r.final_at:,})", _n(r.later_share, "{:.0%}")]
            for r in run_rows]
    return "\n".join(table(header, rows, markdown) + ([""] + table(run_header, runs, markdown) if per_run else []))


def plot_sweep(variant_rows: list[VariantRow], run_rows: list[RunRow], out: str | Path, title: str) -> Path:
    """Each variant's evaluations over env steps: the median over its seeds, and a band from the
    lowest to the highest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for v in variant_rows:
        by_step: dict[int, list[float]] = {}
        for r in (r for r in run_rows if r.variant == v.variant):
            for step, mean in r.evals:
                by_step.setdefault(step, []).append(mean)
        steps = sorted(by_step)
        line, = ax.plot(steps, [statistics.median(by_step[s]) for s in steps], label=f"{v.variant} ({v.runs} seeds)")
        ax.fill_between(steps, [min(by_step[s]) for s in steps], [max(by_step[s]) for s in steps],
                        color=line.get_color(), alpha=0.15, linewidth=0)
    for value in sorted({r.threshold for r in run_rows}):
        ax.axhline(value, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return (median over seeds; band: min to max)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    try:
        fig.savefig(out, dpi=100)
    except OSError as exc:
        raise TD3WalkerError(f"--plot {out}: cannot write it ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
    return out

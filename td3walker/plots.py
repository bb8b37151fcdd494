"""Learning curves like the paper's figures 2-4: return per training episode, its moving
average, and the evaluation points, for one or several runs overlaid."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from td3walker.config import env_id_of
from td3walker.errors import TD3WalkerError
from td3walker.logs import is_run_dir, read_run
from td3walker.reports import solved_score


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each point (fewer at the start)."""
    cumsum = np.cumsum(np.insert(values, 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (cumsum[1:] - cumsum[np.arange(1, len(values) + 1) - counts]) / counts


def run_dirs_to_plot(paths: list[str | Path]) -> tuple[list[Path], list[Path]]:
    """(run directories, skipped paths): with several paths (a shell glob such as ``runs/*``),
    those that are not run directories are skipped; one path alone must be a run directory."""
    paths = [Path(p) for p in paths]
    if len(paths) == 1:
        return paths, []
    runs = [p for p in paths if is_run_dir(p)]
    if not runs:
        raise TD3WalkerError(f"no run directory (one with an episodes.csv) among {', '.join(map(str, paths))}")
    return runs, [p for p in paths if p not in runs]


def solved_scores(run_dirs: list[str | Path]) -> list[float]:
    """The solved scores of the runs' tasks (those with a config.toml and a score that counts as solved)."""
    ids = {env_id_of(Path(d) / "config.toml") for d in run_dirs if (Path(d) / "config.toml").is_file()}
    return sorted({score for score in map(solved_score, ids) if score is not None})


def plot_runs(run_dirs: list[str | Path], out: str | Path, labels: list[str] | None = None,
              x_axis: str = "episode", window: int = 100, title: str | None = None) -> Path:
    """Write a PNG: each run's training return per episode (faint), its ``window``-episode
    moving average, and its evaluation means (markers). ``x_axis`` is episode or env_steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if x_axis not in ("episode", "env_steps"):
        raise TD3WalkerError(f"x axis must be 'episode' or 'env_steps', got '{x_axis}'")
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise TD3WalkerError(f"plot file must end in .png, got '{out.name}'")
    if not out.parent.is_dir():
        raise TD3WalkerError(f"cannot write the plot {out}: no folder {out.parent}")
    curves = [read_run(Path(run_dir)) for run_dir in run_dirs]
    if not any(episodes for episodes, _ in curves):
        raise TD3WalkerError(f"nothing to plot: no finished episode in {', '.join(map(str, run_dirs))}")
    labels = labels or [Path(d).name for d in run_dirs]
    many = len(run_dirs) > 6  # then the legend goes beside the axes, where it cannot hide curves
    fig, ax = plt.subplots(figsize=(12, 5.5) if many else (9, 5), dpi=110)
    colors = plt.get_cmap("tab20" if len(run_dirs) > 10 else "tab10").colors
    for i, ((episodes, evals), label) in enumerate(zip(curves, labels)):
        if not episodes:
            continue
        color = colors[i % len(colors)]
        x = np.array([row[x_axis] for row in episodes])
        returns = np.array([row["return"] for row in episodes])
        ax.plot(x, returns, color=color, alpha=0.18, linewidth=0.7)
        ax.plot(x, moving_average(returns, window), color=color, linewidth=1.8, label=label)
        if evals:
            ex = np.array([row["episodes" if x_axis == "episode" else "env_steps"] for row in evals])
            ax.plot(ex, [row["mean"] for row in evals], "o", color=color, markersize=3.5, markeredgecolor="black",
                    markeredgewidth=0.4)
    for score in solved_scores(run_dirs):  # the task's "solved" line: 300 on the walkers, 200 on the lander
        ax.axhline(score, color="grey", linestyle="--", linewidth=0.8)
    ax.set_xlabel("training episode" if x_axis == "episode" else "env steps")
    ax.set_ylabel("return (true reward)")
    ax.set_title(title or "td3walker learning curves")
    ax.grid(alpha=0.3)
    # one entry per run; the key to the three kinds of mark once
    ax.plot([], [], color="grey", alpha=0.4, linewidth=0.7, label="(faint: each training episode)")
    ax.plot([], [], color="grey", linewidth=1.8, label=f"(line: {window}-episode mean)")
    ax.plot([], [], "o", color="grey", markersize=3.5, markeredgecolor="black", markeredgewidth=0.4,
            label="(dots: evaluation means)")
    if many:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)
    else:
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    try:
        fig.savefig(out)
    except OSError as exc:
        raise TD3WalkerError(f"cannot write the plot {out}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return out

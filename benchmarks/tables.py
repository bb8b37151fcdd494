"""Rebuild every generated table in README.md and docs/ (benchmarks, index, guide, config): the results from the
committed data (the run CSVs in benchmarks/learning-runs and benchmarks/sweep-runs, the shipped policies' cards in
td3walker/policies), the config reference from td3walker/config.py.

    python benchmarks/tables.py            # rewrite the tables in place (and --plots: their curves)
    python benchmarks/tables.py --check    # exit 1, naming each table that differs from its data

A table sits between ``<!-- table: NAME -->`` and ``<!-- end of table -->``; nothing else in
the files is touched. tests/test_tables.py runs ``--check``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from pathlib import Path

from td3walker.config import DEFAULT_PRESET, DESCRIPTIONS, REMOVED_KEYS, TD3Config, env_id_of, validation_rules
from td3walker.errors import TD3WalkerError
from td3walker.logs import read_run
from td3walker.reports import default_thresholds, milestones, table
from td3walker.sweep_report import median_to_solve, plot_sweep, render, sweep_copy, sweep_report, sweep_runs

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "benchmarks" / "learning-runs"
SWEEP_RUNS = ROOT / "benchmarks" / "sweep-runs"
CARDS = ROOT / "td3walker" / "policies"
TABLE = re.compile(r"(<!-- table: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end of table -->)", re.S)

# each sweep table: (the folder of its runs, its variants, the threshold, the sweep file that trains them)
SWEEP_TABLES = {
    "ablation": (SWEEP_RUNS / "ablation", ["walker", "baseline", "fall-only", "terminal-only", "noise-only"], 300.0,
                 "`td3walker sweep benchmarks/sweeps/ablation.toml`, 2026-12-18"),
    "ablation-gymnasium": (RUNS, ["walker", "walker-baseline", "fall-only", "terminal-only", "noise-only"], 300.0,
                           "`benchmarks/learning.py`, 2026-12-13 (retired; the sweep file: "
                           "benchmarks/sweeps/ablation-gymnasium.toml)"),
    "v3-presets": (RUNS, ["walker", "walker-fast-ema", "walker-tau-0.05-decay-60k", "fast-ln-b128-utd3-fall-10"], 300.0,
                   "`benchmarks/learning.py` (retired; its variants are now the sweep files "
                   "benchmarks/sweeps/v3-candidates-300k.toml, fast-screens-50k.toml and fast-screens-60k.toml)"),
    "lunar": (RUNS, ["lunar", "lunar-fall100", "lunar-all-terminal", "lunar-constant-noise", "lunar-baseline"], 200.0,
              "benchmarks/sweeps/lunar.toml"),
    "walker-fast-seeds": (SWEEP_RUNS / "walker-fast-seeds", ["fast-ln-b128-utd3-fall-10"], 300.0,
                          "`td3walker sweep benchmarks/sweeps/walker-fast-seeds.toml --jobs 2`, 2026-12-18"),
    "hardcore": (RUNS, ["hardcore", "hardcore-plus", "hardcore-plus-b128"], 300.0,
                 "`td3walker train --preset NAME --seed S` (hardcore-plus: the preset at batch 256, as it was before 2026-12-18; "
                 "hardcore-plus-b128: at 128, as it is since)"),
}
# each seeds table, a row per run of a sweep: (its runs, the sweep command, and a folder of the same seeds
# trained again alone on the machine to their first evaluation at the highest threshold, or None); a run's
# 100 fresh episodes are its `td3walker evaluate RUN --episodes 100 --seed S --by-outcome --json` kept as
# RUN/evaluation.json
SEED_TABLES = {
    "walker-fast-seeds-runs": (SWEEP_RUNS / "walker-fast-seeds",
                               "`td3walker sweep benchmarks/sweeps/walker-fast-seeds.toml --jobs 2`, 2026-12-18",
                               SWEEP_RUNS / "walker-fast-alone"),
    "hardcore-seeds-runs": (SWEEP_RUNS / "hardcore-seeds",
                            "seeds 3-5: `td3walker sweep benchmarks/sweeps/hardcore-seeds.toml --jobs 1`, alone, 2026-12-18; "
                            "seed 6: the same settings by `td3walker train --preset hardcore-plus --seed 6 --set "
                            "training.time_limit=7200`, 2026-12-21", None),
    "hardcore-seeds-actorln-runs": (SWEEP_RUNS / "hardcore-seeds-actorln",
                                    "`td3walker sweep benchmarks/sweeps/hardcore-seeds-actorln.toml --jobs 1`, one run "
                                    "at a time, 2026-12-25 (seed 7: the CI suite at nice 19 beside its first 35 min; seed 8: over two sessions, "
                                    "the CI suite beside part of the first; seed 9: the CI suite beside its first 35 and last 30 min)",
                                    None),
    "hardcore-fall10-runs": (SWEEP_RUNS / "hardcore-fall10",
                             "`td3walker train --preset hardcore-plus --seed S --set env.fall_reward=-10` (the runs of "
                             "`benchmarks/sweeps/hardcore-fall10.toml`; the preset with no `--set` since), 2026-12-25 (seed 8: the "
                             "CI suite at nice 19 beside its first 45 min; seed 7: over two sessions, stopped with SIGINT at "
                             "1,034,920 env steps and resumed by `td3walker train --resume RUN`; 5 min beside seed 8's start, evaluations "
                             "at nice 5 and the CI suite at nice 19 beside 35 min of the first, the CI suite beside the first 35 min "
                             "of the second)",
                             None),
}
# each screen table, candidates paired seed by seed against the preset's own runs cut to the screen's budget:
# (the candidates' runs, the preset's runs of the same seeds, the budget in env steps, the threshold, the
# variants shown (their runs, whether or not today's sweep file still lists them), the command)
SCREEN_TABLES = {
    "fast-candidates": (SWEEP_RUNS / "fast-candidates", SWEEP_RUNS / "walker-fast-seeds", 60_000, 300.0,
                        ("fast-resets-20k", "fast-utd6-resets-20k", "fast-utd6", "fast-simba"),
                        "`td3walker sweep benchmarks/sweeps/fast-candidates-60k.toml --jobs 2`, 2026-12-18"),
    "fast-starts": (SWEEP_RUNS / "fast-starts", SWEEP_RUNS / "walker-fast-seeds", 60_000, 300.0,
                    ("fast-starts-5k", "fast-starts-2k"),
                    "`td3walker sweep benchmarks/sweeps/fast-starts-60k.toml --jobs 2`, 2026-12-22"),
    "fast-sooner": (SWEEP_RUNS / "fast-sooner", SWEEP_RUNS / "walker-fast-seeds", 40_000, 300.0,
                    ("sooner-quiet", "sooner-fall100"),
                    "`td3walker sweep benchmarks/sweeps/fast-sooner-40k.toml --jobs 2`, 2026-12-22"),
    "fast-ema": (SWEEP_RUNS / "fast-ema", SWEEP_RUNS / "walker-fast-seeds", 30_000, 300.0,
                 ("sooner-ema-2560", "sooner-ema-640"),
                 "`td3walker sweep benchmarks/sweeps/fast-ema-30k.toml --jobs 2`, 2026-12-22"),
    "fast-sooner-6x": (SWEEP_RUNS / "fast-sooner-6x", SWEEP_RUNS / "walker-fast-seeds", 40_000, 300.0,
                       ("sooner-6x",),
                       "`td3walker sweep benchmarks/sweeps/fast-sooner-6x-40k.toml --jobs 1`, 2026-12-22"),
    "fast-ema-100k": (SWEEP_RUNS / "fast-ema-100k", SWEEP_RUNS / "walker-fast-seeds", 100_000, 300.0,
                      ("fast-ema-2560",),
                      "`td3walker sweep benchmarks/sweeps/fast-ema-100k.toml --jobs 1`, 2026-12-23"),
    "fast-actor-ln": (SWEEP_RUNS / "fast-actor-ln", SWEEP_RUNS / "walker-fast-seeds", 60_000, 300.0,
                      ("fast-actor-ln",),
                      "`td3walker sweep benchmarks/sweeps/fast-actor-ln-60k.toml --jobs 1`, one run at a time, 2026-12-24"),
}
FRESH = "evaluation.json"
# the shipped policies, in the README's order, with the paper's score and the best published peers
# (the recipe in a word where the card's command sets more than its preset: the card has it whole)
SHIPPED = [
    ("bipedalwalker-v3", "BipedalWalker-v3", "`walker-plus` recipe", "318.6",
     "RL Zoo TD3 306.0 at 1M, TQC 329.8 at 500k"),
    ("bipedalwalkerhardcore-v3", "BipedalWalkerHardcore-v3", "`hardcore-plus` recipe", "~280 after > 10 h",
     "RL Zoo TD3 -98.1 at 10M, TQC 235.2 at 2M"),
    ("lunarlandercontinuous-v3", "LunarLanderContinuous-v3", "`lunar`, its 150k-300k average", "(future work)",
     "RL Zoo (v2) TD3 207.5 at 300k, SAC 260.4 and TQC 278.0 at 500k"),
]


# the presets' table (README and the guide): what each adds to the paper and what it reached here, with
# the measurement behind it in docs/benchmarks.md or the lab notes; the env is read from the preset
PRESETS = [
    ("walker", "the three improvements, width 120", "first evaluation >= 300 after a median of 70k env steps (5 seeds)"),
    ("walker-fast", "target rate 0.05, noise decayed over 60k steps, the actor's moving average as its policy; "
     "layer-normed critics, 3 updates per env step on batches of 128, a fall at -10",
     "seeds 20-29 (new, to 300k): all >= 300 by 60k env steps, median 40k; a median 100% of later "
     "evaluations >= 300; 100 fresh episodes: 326.4-335.6, no fall"),
    ("walker-plus", "discount 0.97, weight average of the policies from 230k",
     "the shipped v3 recipe: seed 3 gave the shipped 336.4 (2026-12-15); trained again on 2026-12-18's code "
     "(a new Box2D world at each reset, so no older run repeats): 311.8 with 6% falls; one seed is one draw"),
    ("walker-baseline", "none: plain TD3", "no seed reached 300 in 300k env steps: 3 of it, 5 of the paper's baseline "
     "(it with a time-out terminal too)"),
    ("hardcore", "the three improvements, width 190", "seed 0, 2M env steps: best evaluation 287.8"),
    ("hardcore-plus", "width 256, layer-normed critics and actor, batches of 128, weight average from 1.5M, "
     "a fall at -10",
     "as it ships (the fall at -10 since 2026-12-25), seeds 7 and 8 (their 2.65M env steps in 1 h 52 min and 1 h 44 "
     "min): 297.3 and 297.4 on 100 fresh episodes, 5% and 3% falls; with the paper's fall of -1 until then, the same "
     "seeds 288.6 and 284.0 (10% and 9% falls), and seeds 2-9 284.0-305.3 (seed 2, the shipped policy), 4-10% falls"),
    ("lunar", "the improvements, a crash for a fall; noise decayed over 100k; weight average of the policies from 150k",
     "all 5 seeds >= 200 by 120k env steps, median 100k; shipped: seed 4's 150k-300k average, 282.8 with no crash"),
    ("td3", "none: plain TD3 with Fujimoto et al.'s reference hyperparameters",
     "Pendulum-v1 above -400 in 8k env steps at width 64, learning from 1k, batches of 128, rates 1e-3 "
     "(a test); as it is, 1M env steps after 25k random ones, as the reference's MuJoCo runs"),
]


def presets_table() -> str:
    from td3walker.config import DEFAULT_PRESET, GENERIC_PRESET, TD3Config, preset_names

    missing = sorted(set(preset_names()) - {name for name, _, _ in PRESETS})
    if missing:
        raise SystemExit(f"benchmarks/tables.py: PRESETS lacks {', '.join(missing)}")
    lines = ["| preset | env | on top of the paper | what it reached here |", "|---|---|---|---|"]
    for name, adds, reached in PRESETS:
        env = "any Box task (`--env ID`)" if name == GENERIC_PRESET else TD3Config.preset(name).env.id
        lines.append(f"| `{name}`{' (default)' if name == DEFAULT_PRESET else ''} | {env} | {adds} | {reached} |")
    return "\n".join(lines) + "\n"


def card_facts(name: str) -> dict[str, str]:
    """What a policy card says: its 100-episode row, its preset and seed, and the run's length."""
    text = (CARDS / f"{name}.md").read_text()
    header, _, row = re.search(r"\n(\| mean \+- std .*\|)\n(\|---.*\|)\n(\|.*\|)\n", text).groups()
    cells = dict(zip([c.strip() for c in header.strip("|").split("|")], [c.strip() for c in row.strip("|").split("|")]))
    preset, seed = re.search(r"- preset `([\w-]+)`, seed (\d+)", text).groups()
    command = re.search(r"- command: `(.*)`\n", text).group(1)
    one = re.search(r"- one command: `(.*)`", text)  # the recipe as one command, where it was rerun so
    steps, hours = re.search(r"- whole run: (\d+) env steps, \d+ episodes \(the last one ended at\s+([\d.]+) h wall\)",
                             text).groups()
    failures = next(key for key in cells if key in ("fall rate", "crash rate"))
    steps = int(steps)
    return {"score": cells["mean +- std"], "failures": f"{cells[failures]}{' crashes' if 'crash' in failures else ''}",
            "preset": preset, "seed": seed, "steps": steps, "hours": float(hours), "command": command,
            "trained": f"{steps / 1e6:.2f}M" if steps >= 1_000_000 else f"{steps // 1000}k",  # env steps, as a table says
            "one command": one.group(1) if one else command if not re.search(r"[,;] then ", command) else None}


def results_table(links: bool = True) -> str:
    """The README's table (``links``: to the cards, from the repository's root; the command where one
    command gives the policy, else a link to the card's steps) or the site's, with each policy's whole
    command."""
    header = ["env", "policy", "100 fresh episodes", "falls", "trained", "paper", "peers", "command"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, env_id, recipe, paper, peers in SHIPPED:
        c = card_facts(name)
        shipped = f"[shipped](td3walker/policies/{name}.md)" if links else f"shipped ({name}.md)"
        if not links:
            command = f"`{c['command']}`"
        elif c["one command"]:
            command = f"`{c['one command']}`"
        else:
            command = f"[its steps](td3walker/policies/{name}.md#training)"
        lines.append(f"| {env_id} | {shipped} ({recipe or '`' + c['preset'] + '`'}, seed {c['seed']}) | "
                     f"{c['score']} | {c['failures']} | {c['trained']} env steps, {c['hours']:.2f} h | {paper} | {peers} | "
                     f"{command} |")
    return "\n".join(lines) + "\n"


def summary_table() -> str:
    """The site's home page's table: each shipped policy's score, failures, training and the paper's."""
    lines = ["| env | shipped policy | 100 fresh episodes | failures | trained | the paper |", "|---|---|---|---|---|---|"]
    for name, env_id, recipe, paper, _ in SHIPPED:
        c = card_facts(name)
        failures = c["failures"] if "crashes" in c["failures"] else f"{c['failures']} falls"
        lines.append(f"| {env_id} | {recipe or '`' + c['preset'] + '`'}, seed {c['seed']} | {c['score']} | {failures} | "
                     f"{c['trained']} env steps, {c['hours']:.2f} h | {paper} |")
    return "\n".join(lines) + "\n"


TYPE_RULES = {"bool": "true or false", "str": "a string"}  # what _coerce accepts, for keys with no range
FINITE = "a finite number"  # validate()'s rule for every float, said only where no other rule is


def _cell(text: str) -> str:
    """Text safe inside a Markdown table cell."""
    return text.replace("|", "\\|")


def _literal(value) -> str:
    """A default as it is written in a TOML file."""
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, int):
        return f"`{value:_}`" if abs(value) >= 10_000 else f"`{value}`"
    return f"`{value!r}`"


def config_reference() -> str:
    """docs/config.md's tables, from td3walker/config.py: a table per section of TD3Config, every key with
    its type, default, value in the default preset, the rules validate() applies and its DESCRIPTIONS line."""
    defaults, preset, rules = TD3Config(), TD3Config.preset(DEFAULT_PRESET), validation_rules()
    parts = []
    for section in dataclasses.fields(TD3Config):
        table, preset_table = getattr(defaults, section.name), getattr(preset, section.name)
        parts += [f"## `[{section.name}]`", "",
                  f"| key | type | default | `{DEFAULT_PRESET}` | allowed | what it does |",
                  "|---|---|---|---|---|---|"]
        for field in dataclasses.fields(table):
            key = f"{section.name}.{field.name}"
            type_name = field.type if isinstance(field.type, str) else field.type.__name__
            own = [rule for rule in rules.get(key, []) if rule != FINITE] or rules.get(key, [])
            allowed = "; ".join(own) or TYPE_RULES.get(type_name, "any")
            default, in_preset = getattr(table, field.name), getattr(preset_table, field.name)
            shown = _literal(in_preset) if in_preset != default else "same"
            parts.append(f"| `{key}` | {type_name} | {_literal(default)} | {shown} | {_cell(allowed)} "
                         f"| {_cell(DESCRIPTIONS[key])} |")
        parts.append("")
    parts += ["## Removed keys", "",
              "Switches measured no better and removed ([What we tried](tried.md)): a file that sets one to "
              "its old value still loads, any other value is refused.", "", "| key | the only value accepted |",
              "|---|---|"]
    parts += [f"| `{key}` | {_literal(value)} |" for key, value in REMOVED_KEYS.items()]
    return "\n".join(parts) + "\n"


def _rate(row: dict) -> str:
    return f" ({row['fall_rate']:.0%} falls)" if "fall_rate" in row else ""


def seeds_table(folder: Path, source: str, alone: Path | None = None) -> str:
    """A row per run: its final evaluation, its output on 100 fresh episodes, the env steps and wall
    time to its first evaluation at each of the task's thresholds, and how well it held the highest;
    with ``alone``, the wall time to the highest of the same seed's run there, trained alone."""
    rows, thresholds = [], None
    alone_runs = _runs_by_seed(alone) if alone else {}
    for _, seed, run_dir in sweep_runs(folder):
        episodes, evals = read_run(run_dir)
        thresholds = thresholds or default_thresholds(env_id_of(run_dir / "config.toml"))
        found = milestones(evals, thresholds, episodes)
        fresh_file = run_dir / FRESH
        fresh = json.loads(fresh_file.read_text()) if fresh_file.is_file() else None
        last = evals[-1]
        rows.append([str(seed), f"{int(last['env_steps']):,}", f"{last['mean']:.1f}{_rate(last)}",
                     "-" if fresh is None else f"{fresh['mean']:.1f} +- {fresh['std']:.1f}{_rate(fresh)}"]
                    + ["never" if m.env_steps is None else f"{m.env_steps:,} ({m.wall_seconds:.0f} s)" for m in found]
                    + ["-" if found[-1].later_share is None else f"{found[-1].later_share:.0%}"]
                    + ([_alone_time(alone_runs.get(seed), thresholds[-1])] if alone_runs else []))
    header = (["seed", "env steps trained", "final evaluation", "100 fresh episodes"]
              + [f"first >= {x:g} (wall time)" for x in thresholds] + [f"later >= {thresholds[-1]:g}"]
              + ([f"first >= {thresholds[-1]:g} alone (wall time)"] if alone_runs else []))
    alone_source = (f"; alone: the same seeds again to their first >= {thresholds[-1]:g}, one at a time with "
                    f"nothing beside them, in {alone.relative_to(ROOT)}") if alone_runs else ""
    return ("\n".join(table(header, rows, markdown=True))
            + f"\n\nRuns: {source}; each run's 100 fresh episodes: {FRESH} in its folder{alone_source}.\n")


def _runs_by_seed(folder: Path) -> dict[int, Path]:
    try:
        return {seed: run_dir for _, seed, run_dir in sweep_runs(folder)}
    except TD3WalkerError:  # no folder yet, or none of its runs has logs yet
        return {}


def _alone_time(run_dir: Path | None, threshold: float) -> str:
    if run_dir is None:
        return "-"
    episodes, evals = read_run(run_dir)
    found = milestones(evals, [threshold], episodes)[0]
    return "never" if found.env_steps is None else f"{found.wall_seconds:.0f} s"


def screen_table(folder: Path, baseline: Path, budget: int, threshold: float, variants: tuple[str, ...],
                 source: str) -> str:
    """A row per variant, the preset's first: each seed's first evaluation >= threshold up to ``budget`` env
    steps, their median (a seed that never got there counting as later than any), and how many of the
    evaluations after each first one held the threshold."""
    seeds = sweep_copy(folder)["seeds"]  # every seed, run or not
    found = {(variant, seed): run_dir for variant, seed, run_dir in sweep_runs(folder, list(variants))}
    runs = {"the preset": {seed: run_dir for _, seed, run_dir in sweep_runs(baseline)}}
    runs.update({f"`{variant}`": {seed: found[variant, seed] for seed in seeds if (variant, seed) in found}
                 for variant in variants})
    rows = []
    for name, by_seed in runs.items():
        cells, firsts, held, after = [], [], 0, 0
        for seed in seeds:
            if seed not in by_seed:
                cells.append("not run")
                continue
            evals = [r for r in read_run(by_seed[seed])[1] if r["env_steps"] <= budget]
            if not evals or evals[-1]["env_steps"] < budget:
                cells.append(f"to {int(evals[-1]['env_steps']) if evals else 0:,} only")
                continue
            first = next((int(r["env_steps"]) for r in evals if r["mean"] >= threshold), None)
            firsts.append(first)
            later = [r for r in evals if first is not None and r["env_steps"] > first]
            held, after = held + sum(r["mean"] >= threshold for r in later), after + len(later)
            cells.append("never" if first is None else f"{first:,}")
        solved = median_to_solve(firsts) if firsts else None
        median = "-" if not firsts else "never" if solved is None else f"{solved:,.0f}"
        of = f" ({len(firsts)} of {len(seeds)} seeds)" if 0 < len(firsts) < len(seeds) else ""
        rows.append([name] + cells + [median + of, f"{held} of {after}" if after else "-"])
    header = (["variant"] + [f"seed {s}" for s in seeds] + [f"median first >= {threshold:g}",
                                                           f"later evaluations >= {threshold:g}"])
    return ("\n".join(table(header, rows, markdown=True))
            + f"\n\nBy seed: the env steps to the first evaluation (20 episodes, every 10k) >= {threshold:g} up to "
              f"{budget:,} (never: not by then). Runs: {source}, in "
              f"{folder.relative_to(ROOT)}; the preset: its runs of the same seeds in {baseline.relative_to(ROOT)}, "
              f"cut at {budget:,} (the first {budget:,} env steps a sweep of it trains are these).\n")


def sweep_reports() -> dict[str, tuple]:
    """Each sweep table's (variant rows, run rows), read once for its table and its plot."""
    return {name: sweep_report(runs, threshold, variants) for name, (runs, variants, threshold, _) in SWEEP_TABLES.items()}


def sweep_table(name: str, report: tuple) -> str:
    folder, variants, threshold, source = SWEEP_TABLES[name]
    rows, runs = report
    command = (f"td3walker sweep report {folder.relative_to(ROOT)} --variants {' '.join(variants)} "
               f"--threshold {threshold:g}")
    return (render(rows, runs, markdown=True, per_run=False) + "\n\n"
            f"Runs: {source}. This table: `{command} --markdown`.\n")


def tables(reports: dict[str, tuple] | None = None) -> dict[str, str]:
    reports = reports or sweep_reports()
    return {"results": results_table(), "results-site": results_table(links=False), "results-short": summary_table(),
            "presets": presets_table(), "config-reference": config_reference(),
            **{name: sweep_table(name, report) for name, report in reports.items()},
            **{name: seeds_table(*entry) for name, entry in SEED_TABLES.items()},
            **{name: screen_table(*entry) for name, entry in SCREEN_TABLES.items()}}


def rebuilt(text: str, built: dict[str, str], where: str) -> str:
    def replace(match: re.Match) -> str:
        if match["name"] not in built:
            raise SystemExit(f"{where}: unknown table '{match['name']}' (known: {', '.join(built)})")
        return match.group(1) + built[match["name"]] + match.group(4)

    return TABLE.sub(replace, text)


def stale(files: list[Path], built: dict[str, str]) -> list[str]:
    """The tables of ``files`` that differ from ``built``, as FILE: NAME."""
    found = []
    for path in files:
        text = path.read_text()
        for match in TABLE.finditer(text):
            if built.get(match["name"]) != match["body"]:
                found.append(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: {match['name']}")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only say which tables differ from their data")
    parser.add_argument("--plots", action="store_true", help="also redraw each sweep table's curves (docs/*.png)")
    args = parser.parse_args()
    files = [ROOT / "README.md", *(ROOT / "docs" / f"{page}.md" for page in ("benchmarks", "index", "guide", "config"))]
    reports = sweep_reports()
    built = tables(reports)
    if args.check:
        differ = stale(files, built)
        for item in differ:
            print(f"stale table: {item} (rebuild: python benchmarks/tables.py)", file=sys.stderr)
        return 1 if differ else 0
    for path in files:
        path.write_text(rebuilt(path.read_text(), built, str(path)))
    if args.plots:
        for name, (rows, runs) in reports.items():
            plot_sweep(rows, runs, ROOT / "docs" / f"benchmarks-{name}.png", title=name)
    print(f"rebuilt {len(built)} tables in {', '.join(str(p.relative_to(ROOT)) for p in files)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The results tables in README.md, docs/benchmarks.md and docs/index.md are what the committed data gives."""

from __future__ import annotations

import importlib.util
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "tables.py"


def load_tables():
    spec = importlib.util.spec_from_file_location("tables", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_tables_are_what_their_data_gives():
    out = subprocess.run([sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_a_table_that_differs_from_its_data_is_named(tmp_path):
    tables = load_tables()
    built = tables.tables()
    readme = (ROOT / "README.md").read_text()
    assert "<!-- table: results -->\n" + built["results"] + "<!-- end of table -->" in readme
    changed = tmp_path / "README.md"
    changed.write_text(readme.replace("336.4 +- 0.3", "337.4 +- 0.3"))
    assert tables.stale([changed], built) == [f"{changed}: results"]
    assert tables.stale([ROOT / "README.md"], built) == []


def test_the_results_table_reads_the_cards():
    tables = load_tables()
    facts = tables.card_facts("lunarlandercontinuous-v3")
    card = (ROOT / "td3walker" / "policies" / "lunarlandercontinuous-v3.md").read_text()
    assert f"| {facts['score']} |" in card and facts["preset"] == "lunar" and facts["steps"] == 300_000
    assert facts["failures"].endswith("crashes")
    assert f"| {facts['score']} | {facts['failures']} |" in tables.results_table()


# each shipped policy whose card gives one command, and the committed run it came from
CARD_RUNS = {"bipedalwalkerhardcore-v3": "hardcore-branches/hardcore-plus-actorln-seed2",
             "lunarlandercontinuous-v3": "lunar-300k-alone/lunar-seed4"}


@pytest.mark.parametrize("card, run", CARD_RUNS.items())
def test_a_cards_command_trains_what_its_policy_trained_with_the_presets_as_they_are(card, run):
    """A preset that changes after its policy shipped leaves the card's command with the --set that undoes it."""
    from td3walker import TD3Config
    from td3walker.cli import build_parser, train_config

    command = load_tables().card_facts(card)["one command"]
    assert command and command.startswith("td3walker train ")
    config = train_config(build_parser().parse_args(shlex.split(command)[1:]))
    assert config == TD3Config.from_toml(ROOT / "benchmarks" / "sweep-runs" / run / "config.toml")


def test_the_hardcore_fall10_runs_are_the_hardcore_preset_as_it_ships():
    """Since its fall went to -10, `td3walker train --preset hardcore-plus --seed S` trains each of them again."""
    from td3walker import TD3Config

    runs = sorted((ROOT / "benchmarks" / "sweep-runs" / "hardcore-fall10").glob("hardcore-plus-fall10-seed*"))
    assert len(runs) >= 2
    for run in runs:
        seed = int(run.name.removeprefix("hardcore-plus-fall10-seed"))
        assert TD3Config.from_toml(run / "config.toml") == TD3Config.preset("hardcore-plus").override("training.seed", seed)


def test_the_walker_fast_seeds_trained_alone_are_their_sweep_runs_again_up_to_the_first_300():
    """The wall times alone come from the same runs: each seed trained again alone with the preset and
    no --set (its budget cut to its first evaluation >= 300) evaluated exactly as its sweep run did."""
    from td3walker import TD3Config
    from td3walker.logs import read_csv

    runs = ROOT / "benchmarks" / "sweep-runs"
    alone = sorted((runs / "walker-fast-alone").glob("walker-fast-seed*"))
    assert len(alone) == 10
    for run in alone:
        seed = int(run.name.removeprefix("walker-fast-seed"))
        swept = runs / "walker-fast-seeds" / f"fast-ln-b128-utd3-fall-10-seed{seed}"
        config = TD3Config.from_toml(run / "config.toml")
        assert config == TD3Config.preset("walker-fast").override("training.seed", seed).override(
            "training.total_steps", config.training.total_steps)
        mine, theirs = read_csv(run / "evaluations.csv"), read_csv(swept / "evaluations.csv")
        first = next(row["env_steps"] for row in theirs if row["mean"] >= 300)
        assert mine[-1]["env_steps"] == first == config.training.total_steps
        for row, other in zip(mine, theirs):
            assert {k: v for k, v in row.items() if k != "wall_seconds"} == \
                {k: v for k, v in other.items() if k != "wall_seconds"}


def test_the_screen_table_pairs_each_candidate_with_the_presets_runs_of_the_same_seeds_cut_at_the_budget():
    """Each cell is that seed's first evaluation >= 300 up to the budget, read here from the CSVs themselves;
    a candidate that reset the preset's learner (`algorithm.reset_every`, since removed) evaluated as the
    preset's run of its seed did up to its first reset, so the pairs are the same runs until the change."""
    import csv

    from td3walker import TD3Config
    from td3walker.logs import read_csv

    tables = load_tables()
    folder, baseline, budget, threshold, variants, _ = tables.SCREEN_TABLES["fast-candidates"]
    text = tables.screen_table(folder, baseline, budget, threshold, variants, "")
    sweep = tomllib.loads((folder / "sweep.toml").read_text())
    preset_updates = TD3Config.preset("walker-fast").algorithm.updates_per_step

    def first(run: Path) -> str:
        if not run.is_dir():
            return "not run"
        with open(run / "evaluations.csv") as f:
            rows = [r for r in csv.DictReader(f) if int(r["env_steps"]) <= budget]
        if int(rows[-1]["env_steps"]) < budget:  # a screen stopped part way: its runs go on when it resumes
            return f"to {int(rows[-1]['env_steps']):,} only"
        return next((f"{int(r['env_steps']):,}" for r in rows if float(r["mean"]) >= threshold), "never")

    preset = [first(baseline / f"fast-ln-b128-utd3-fall-10-seed{s}") for s in sweep["seeds"]]
    assert f"| the preset | {' | '.join(preset)} |" in text
    for variant in variants:
        cells = [first(folder / f"{variant}-seed{s}") for s in sweep["seeds"]]
        assert f"| `{variant}` | {' | '.join(cells)} |" in text
        for seed in sweep["seeds"]:
            run = folder / f"{variant}-seed{seed}"
            if not run.is_dir():
                continue
            algorithm = tomllib.loads((run / "config.toml").read_text())["algorithm"]  # as it ran: resets were removed
            every = algorithm.get("reset_every", 0)
            if algorithm["updates_per_step"] != preset_updates or not every:
                continue
            mine, theirs = (read_csv(path / "evaluations.csv")
                            for path in (run, baseline / f"fast-ln-b128-utd3-fall-10-seed{seed}"))
            assert [dict(r, wall_seconds=0) for r in mine if r["env_steps"] <= every] == \
                [dict(r, wall_seconds=0) for r in theirs if r["env_steps"] <= every]


def test_runs_trained_with_switches_since_removed_still_report_and_plot(capsys, tmp_path):
    """The screen's resets and SimBa runs set keys now refused: `report` and `plot` still find their task."""
    from td3walker.cli import main

    folder = load_tables().SCREEN_TABLES["fast-candidates"][0]
    runs = [str(folder / f"{variant}-seed20") for variant in ("fast-resets-20k", "fast-simba")]
    assert main(["report", *runs]) == 0
    assert "best 315.4 at 40,000" in capsys.readouterr().out  # SimBa's run
    assert main(["plot", *runs, "--out", str(tmp_path / "curves.png")]) == 0
    assert (tmp_path / "curves.png").stat().st_size > 0

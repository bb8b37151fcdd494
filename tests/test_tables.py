"""The results tables in README.md, docs/benchmarks.md and docs/index.md are what the committed data gives."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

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
    assert f"| {facts['score']} |" in card and facts["preset"] == "lunar" and facts["steps"] == 200_000
    assert facts["failures"].endswith("crashes")
    assert f"| {facts['score']} | {facts['failures']} |" in tables.results_table()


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

"""`td3walker sweep`: the sweep file, the runs on local Ray (a crash, a Ctrl-C, a killed worker), the report."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from td3walker.config import ConfigError
from td3walker.sweep import STOP_NAME, check_kept, trained_steps
from td3walker.sweep_file import parse_sweep
from td3walker.sweep_report import RunRow, render, sweep_report, variant_row

ROOT = Path(__file__).resolve().parent.parent
# 2 variants x 2 seeds of Pendulum; the variants differ outside the compiled learner (exploration
# noise), so every run uses one compiled program
TINY = """\
preset = "td3"
steps = 4000
seeds = [0, 1]
threshold = -1400

[set]
env.id = "Pendulum-v1"
"algorithm.learning_starts" = 400
algorithm.batch_size = 64
algorithm.hidden_width = 32
training.eval_every = 800
training.eval_episodes = 2
training.checkpoint_every = 400

[variants.plain]
[variants.noisier]
noise.sigma = 0.2
"""
RUN_NAMES = ["plain-seed0", "noisier-seed0", "plain-seed1", "noisier-seed1"]


def sweep_of(text: str = TINY):
    return parse_sweep(text, "tiny", "tiny.toml")


# -- the sweep file -------------------------------------------------------------------------

def test_quoted_and_dotted_keys_mean_the_same():
    quoted = sweep_of(TINY.replace("noise.sigma = 0.2", '"noise.sigma" = 0.2'))
    nested = sweep_of(TINY.replace("[variants.noisier]\nnoise.sigma = 0.2", "[variants.noisier.noise]\nsigma = 0.2"))
    assert quoted.variants == sweep_of().variants == nested.variants
    assert sweep_of().variants["noisier"].noise.sigma == 0.2
    assert sweep_of().variants["plain"].noise.sigma == 0.1  # the preset's, as an empty table says


def test_runs_are_every_variant_for_every_seed_with_its_budget_and_one_learner_thread():
    runs = sweep_of().runs()
    assert [r.name for r in runs] == RUN_NAMES
    for run in runs:
        assert run.config.training.seed == run.seed and run.config.training.total_steps == 4000
        assert run.config.env.id == "Pendulum-v1" and run.config.algorithm.learning_starts == 400
        assert run.config.training.learner_threads == 1 and run.config.training.preset == "td3"


def test_a_variant_may_name_its_own_preset_and_override_a_shared_setting():
    sweep = sweep_of(TINY + '[variants.walkerish]\npreset = "walker-baseline"\nalgorithm.batch_size = 32\n')
    config = sweep.variants["walkerish"]
    assert config.training.preset == "walker-baseline" and config.algorithm.hidden_width == 32
    assert config.algorithm.batch_size == 32 and config.env.id == "Pendulum-v1"


@pytest.mark.parametrize("change, named", [
    (("steps = 4000", "stepz = 4000"), "unknown key 'stepz'"),
    (("steps = 4000\n", ""), "'steps' is missing"),
    (("seeds = [0, 1]", "seeds = [0, 0]"), "lists a seed twice"),
    (("seeds = [0, 1]", "seeds = 3"), "'seeds' must be a list"),
    (("seeds = [0, 1]", "seeds = []"), "'seeds' must be a list of seeds"),
    (("steps = 4000", "steps = 0"), "'steps' must be an integer >= 1"),
    (("noise.sigma = 0.2", "noise.sigmaa = 0.2"), "[variants.noisier]: unknown key 'noise.sigmaa'"),
    (("noise.sigma = 0.2", "noise.sigma = -1.0"), "'noise.sigma' must be >= 0"),
    (("training.eval_every = 800", "training.seed = 3"), "'training.seed' is the sweep's to set"),
    (('preset = "td3"', 'preset = "td4"'), "unknown preset 'td4'"),
    (("threshold = -1400\n", ""), "'threshold' is missing, and Pendulum-v1 has no score"),
    (("[variants.noisier]", '[variants.noisy-0.2]'), 'written quoted: [variants."tau-0.01"]'),
    (('algorithm.batch_size = 64', 'algorithm.batch_size = 64\n"algorithm.batch_size" = 32'), "given twice"),
])
def test_a_bad_sweep_file_is_refused_naming_the_key(change, named):
    with pytest.raises(ConfigError) as error:
        sweep_of(TINY.replace(*change))
    assert named in str(error.value)


@pytest.mark.parametrize("path", sorted((ROOT / "benchmarks" / "sweeps").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_sweep_and_tune_file_is_valid(path):
    from td3walker.tune_file import load_tune
    from td3walker.sweep_file import load_sweep

    loaded = load_tune(path) if "[search]" in path.read_text() else load_sweep(path)
    assert loaded.name == path.stem


def test_every_committed_sweep_run_is_what_its_sweep_file_trains_with_the_presets_as_they_are():
    """A preset that changed after a sweep ran is undone in the sweep's [set], so the file still trains (and
    resumes) its committed runs: `td3walker sweep FILE --out benchmarks/sweep-runs` would refuse them otherwise."""
    from td3walker import TD3Config
    from td3walker.sweep_file import load_sweep

    checked = 0
    for path in sorted((ROOT / "benchmarks" / "sweeps").glob("*.toml")):
        if "[search]" in path.read_text():
            continue
        for run in load_sweep(path).runs():
            kept = ROOT / "benchmarks" / "sweep-runs" / path.stem / run.name / "config.toml"
            if kept.exists():
                assert TD3Config.from_toml(kept) == run.config, f"{path.name}: {run.name}"
                checked += 1
    assert checked >= 50


def test_the_cli_refuses_a_bad_sweep_file_in_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(TINY.replace("seeds = [0, 1]", "seeds = [0, -1]"))
    out = subprocess.run([sys.executable, "-m", "td3walker.cli", "sweep", str(path)], capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [f"td3walker: error: {path}: 'seeds' must be an integer >= 0, got -1"]
    missing = subprocess.run([sys.executable, "-m", "td3walker.cli", "sweep", "report", str(tmp_path / "none")],
                             capture_output=True, text=True)
    assert missing.returncode == 2 and "is not a directory of sweep runs" in missing.stderr


def test_an_address_where_no_ray_head_answers_is_said_at_once(tmp_path):
    pytest.importorskip("ray")
    (tmp_path / "tiny.toml").write_text(TINY)
    out = subprocess.run([sys.executable, "-m", "td3walker.cli", "sweep", str(tmp_path / "tiny.toml"), "--address",
                          "127.0.0.1:1", "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("td3walker: error: --address 127.0.0.1:1: no Ray head answers there")
    assert not (tmp_path / "out").exists()  # nothing written


def test_a_kept_run_with_other_settings_stops_the_sweep(tmp_path):
    run = sweep_of().runs()[0]
    assert check_kept(run, tmp_path / "absent") == "new"
    (tmp_path / run.name).mkdir()
    (tmp_path / run.name / ".lock").write_text("123\n")
    assert check_kept(run, tmp_path / run.name) == "new"  # stopped before its config was written
    (tmp_path / run.name / "notes.txt").write_text("mine")
    with pytest.raises(Exception, match="is in the sweep's way: it holds no run .config.toml. but notes.txt"):
        check_kept(run, tmp_path / run.name)
    (tmp_path / run.name / "config.toml").write_text(run.config.to_toml())
    assert check_kept(run, tmp_path / run.name) == "restart"  # never checkpointed: trained again
    (tmp_path / run.name / "config.toml").write_text(run.config.override("algorithm.tau", 0.01).to_toml())
    with pytest.raises(Exception, match="holds a run with other settings .algorithm.tau = 0.01, the sweep's 0.005"):
        check_kept(run, tmp_path / run.name)


# -- on local Ray -----------------------------------------------------------------------------

def sweep_command(sweep_file: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "td3walker.cli", "sweep", str(sweep_file), "--out", str(out), "--jobs", "2",
            "--quiet"]


def run_sweep(tmp: Path, name: str) -> tuple[Path, subprocess.CompletedProcess]:
    (tmp / "tiny.toml").write_text(TINY)
    out = tmp / name
    return out, subprocess.run(sweep_command(tmp / "tiny.toml", out), capture_output=True, text=True, timeout=900)


def fingerprint(out: Path) -> dict:
    """Each run's final policy and checkpoint arrays, and its evaluations without their clocks."""
    found = {}
    for name in RUN_NAMES:
        with (out / name / "evaluations.csv").open() as f:
            evals = [(row["env_steps"], row["mean"], row["std"]) for row in csv.DictReader(f)]
        found[name] = (load_file(out / name / "policy.safetensors"), load_file(out / name / "checkpoint.safetensors"),
                       evals)
    return found


def assert_same_runs(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        for i in (0, 1):
            assert a[name][i].keys() == b[name][i].keys(), name
            for key in a[name][i]:
                np.testing.assert_array_equal(a[name][i][key], b[name][i][key], err_msg=f"{name}: {key}")
        assert a[name][2] == b[name][2], name


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    pytest.importorskip("ray")
    tmp = tmp_path_factory.mktemp("sweep")
    out, done = run_sweep(tmp, "whole")
    assert done.returncode == 0, done.stdout + done.stderr
    return out, done.stdout


def wait_for(condition, timeout: float = 600.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)  # a tiny run can go from its first checkpoint to its end within a second


@pytest.mark.slow
def test_a_sweep_trains_every_run_and_reports_them(finished_sweep):
    out, stdout = finished_sweep
    for name in RUN_NAMES:
        assert f"started  {name} (new)" in stdout and f"finished {name}: 4,000 env steps" in stdout
        assert (out / name / "policy.safetensors").is_file()
    assert "4 runs trained, 0 failed" in stdout
    assert (out / "sweep.toml").read_text() == TINY
    variants, runs = sweep_report(out)
    assert [v.variant for v in variants] == ["plain", "noisier"] and [v.runs for v in variants] == [2, 2]
    assert sorted(r.run_dir.name for r in runs) == sorted(RUN_NAMES) and {r.threshold for r in runs} == {-1400.0}
    for r in runs:  # against the run's own log
        with (out / r.run_dir.name / "evaluations.csv").open() as f:
            means = [float(row["mean"]) for row in csv.DictReader(f)]
        assert r.best == max(means) and r.final == means[-1]
        assert r.env_steps == (None if max(means) < -1400 else next(800 * (i + 1) for i, m in enumerate(means)
                                                                   if m >= -1400))
    table = render(variants, runs, markdown=True)
    assert table.count("\n| plain-seed") == 2 and "| noisier | 2 |" in table
    again = subprocess.run(sweep_command(out / "sweep.toml", out), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "(4 already trained, 0 to train)" in again.stdout  # kept, not retrained


@pytest.mark.slow
def test_a_sweep_interrupted_and_run_again_finishes_the_same_runs(finished_sweep, tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    out = tmp_path / "interrupted"
    # started with SIGINT ignored, as a script's background job (`td3walker sweep FILE &`) starts it
    driver = subprocess.Popen(sweep_command(tmp_path / "tiny.toml", out), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    run = out / RUN_NAMES[0]
    wait_for(lambda: (run / "checkpoint.safetensors").exists(), what="a first checkpoint")
    # the worker is held still until the stop is asked for: on a fast host a run could otherwise
    # finish its 4,000 env steps before the driver's Ctrl-C reaches it
    worker = int((run / ".lock").read_text())
    os.kill(worker, signal.SIGSTOP)
    try:
        driver.send_signal(signal.SIGINT)  # Ctrl-C
        wait_for(lambda: (out / STOP_NAME).exists(), what="the driver asking its runs to stop")
    finally:
        os.kill(worker, signal.SIGCONT)
    stdout, _ = driver.communicate(timeout=600)
    assert driver.returncode == 130, stdout
    assert "stopping: 2 runs save their checkpoints" in stdout
    assert "resumed by the next sweep" in stdout
    stopped = [name for name in RUN_NAMES if 0 < (trained_steps(out / name) or 0) < 4000]
    assert stopped, "no run was stopped mid-way"
    again = subprocess.run(sweep_command(tmp_path / "tiny.toml", out), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "(resume)" in again.stdout
    assert_same_runs(fingerprint(finished_sweep[0]), fingerprint(out))


@pytest.mark.slow
def test_a_worker_killed_mid_run_is_retried_and_the_sweep_completes(finished_sweep, tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    out = tmp_path / "killed"
    driver = subprocess.Popen(sweep_command(tmp_path / "tiny.toml", out), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    run = out / RUN_NAMES[1]
    wait_for(lambda: (run / "checkpoint.safetensors").exists(), what="a first checkpoint")
    pid = int((run / ".lock").read_text())  # the worker training in it
    os.kill(pid, signal.SIGKILL)
    stdout, _ = driver.communicate(timeout=900)
    assert driver.returncode == 0, stdout
    assert "4 runs trained, 0 failed" in stdout
    assert int((run / ".lock").read_text()) != pid  # trained on by another worker
    assert_same_runs(fingerprint(finished_sweep[0]), fingerprint(out))


# -- the report on committed runs -------------------------------------------------------------

def test_the_report_reads_the_committed_runs():
    folder = ROOT / "benchmarks" / "learning-runs"
    variants, runs = sweep_report(folder, variants=["lunar", "lunar-fall100"])
    assert [v.variant for v in variants] == ["lunar", "lunar-fall100"]
    assert {r.threshold for r in runs} == {200.0}  # the lander's solved score, from the runs' task
    by_name = {r.run_dir.name: r for r in runs}
    with (folder / "lunar-seed0" / "evaluations.csv").open() as f:
        rows = list(csv.DictReader(f))
    first = next(row for row in rows if float(row["mean"]) >= 200)
    assert by_name["lunar-seed0"].env_steps == int(first["env_steps"])
    def reached(run_dir):  # read from its CSV alone
        with (run_dir / "evaluations.csv").open() as f:
            return any(float(row["mean"]) >= 200 for row in csv.DictReader(f))

    assert variants[0].solved == sum(reached(path) for path in folder.glob("lunar-seed*"))
    with pytest.raises(Exception, match="no runs of variant 'nope'"):
        sweep_report(folder, variants=["nope"])


def test_the_report_plot_draws_each_variants_median_over_its_seeds(tmp_path, monkeypatch, capsys):
    import matplotlib.axes
    import matplotlib.image

    from td3walker.cli import main

    drawn = []
    real_plot = matplotlib.axes.Axes.plot

    def spy(self, x, y, *args, **kwargs):
        drawn.append((kwargs.get("label"), list(x), list(y)))
        return real_plot(self, x, y, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    folder, out = ROOT / "benchmarks" / "learning-runs", tmp_path / "lunar.png"
    assert main(["sweep", "report", str(folder), "--variants", "lunar", "--plot", str(out)]) == 0
    curves = {}  # the evaluations of seeds 0-4, read from their CSVs
    for seed in range(5):
        with (folder / f"lunar-seed{seed}" / "evaluations.csv").open() as f:
            for row in csv.DictReader(f):
                curves.setdefault(int(row["env_steps"]), []).append(float(row["mean"]))
    steps = sorted(curves)
    assert drawn == [("lunar (5 seeds)", steps, [float(np.median(curves[s])) for s in steps])]
    assert matplotlib.image.imread(out).shape[:2] == (500, 900)  # 9 x 5 inches at 100 dpi
    assert f"{out}" in capsys.readouterr().out


def test_a_variants_medians_to_solve_count_an_unsolved_run_as_never():
    def run(steps, episodes, seconds):
        return RunRow("v", 0, Path("v-seed0"), 300.0, 100, steps, episodes, seconds, 1.0 if steps else None,
                      310.0, 300.0, 100, [])

    two_of_three = variant_row("v", [run(40, 4, 10.0), run(60, 9, 20.0), run(None, None, None)])
    assert (two_of_three.median_steps, two_of_three.median_episodes, two_of_three.median_seconds) == (60, 9, 20.0)
    assert two_of_three.steps_range == (40, 60) and two_of_three.solved == 2
    one_of_three = variant_row("v", [run(40, 4, 10.0), run(None, None, None), run(None, None, None)])
    assert (one_of_three.median_steps, one_of_three.median_episodes, one_of_three.median_seconds) == (None,) * 3
    assert one_of_three.steps_range == (40, 40) and one_of_three.median_later_share == 1.0


@pytest.mark.slow
def test_a_run_that_fails_is_named_and_the_others_finish(tmp_path):
    pytest.importorskip("ray")
    text = TINY.replace("[variants.noisier]\nnoise.sigma = 0.2", '[variants.nowhere]\nenv.id = "NoSuchTask-v0"')
    (tmp_path / "tiny.toml").write_text(text.replace("seeds = [0, 1]", "seeds = [0]"))
    out = subprocess.run(sweep_command(tmp_path / "tiny.toml", tmp_path / "out"), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "finished plain-seed0: 4,000 env steps" in out.stdout and "1 runs trained, 1 failed" in out.stdout
    (line,) = [line for line in out.stderr.splitlines() if line.startswith("td3walker:")]
    assert line.startswith("td3walker: nowhere-seed0 failed: ") and "NoSuchTask-v0" in line

"""`td3walker tune`: the tune file, the search space, the confirming sweep, and a tiny tune on local
Ray Tune stopped by Ctrl-C and run again (its confirmation on one seed: a sweep's seeds are test_sweep's)."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from td3walker.config import ConfigError
from td3walker.tune_file import TUNED, parse_tune

# Pendulum, 3 trials of 3,000 env steps: ASHA may stop one at 1,000
TINY = """\
preset = "td3"
steps = 3000
seeds = [0, 1]
threshold = -1400
trials = 3
grace_steps = 1000

[set]
env.id = "Pendulum-v1"
algorithm.learning_starts = 400
algorithm.hidden_width = 32
training.eval_every = 500
training.eval_episodes = 2

[search]
algorithm.actor_lr = { low = 1e-4, high = 3e-3, log = true }
"algorithm.batch_size" = { choices = [32, 64] }
"""


def tune_of(text: str = TINY):
    return parse_tune(text, "tiny", "tiny.toml")


def test_ranges_are_read_as_written_and_the_rest_as_a_sweep_file():
    spec = tune_of(TINY + "algorithm.hidden_depth = { low = 1, high = 3 }\n")
    ranges = {r.key: r for r in spec.search}
    assert (ranges["algorithm.actor_lr"].low, ranges["algorithm.actor_lr"].high) == (1e-4, 3e-3)
    assert ranges["algorithm.actor_lr"].log and not ranges["algorithm.actor_lr"].integer
    assert ranges["algorithm.batch_size"].choices == (32, 64)
    assert ranges["algorithm.hidden_depth"].integer  # an integer key: integers
    assert (spec.trials, spec.grace_steps, spec.steps, spec.seeds, spec.threshold) == (3, 1000, 3000, (0, 1), -1400)
    config = spec.trial_config({"algorithm.actor_lr": 5e-4, "algorithm.batch_size": 64})
    assert config.algorithm.actor_lr == 5e-4 and config.algorithm.batch_size == 64
    assert (config.env.id, config.training.seed, config.training.total_steps) == ("Pendulum-v1", 0, 3000)
    assert config.training.learner_threads == 1  # a CPU per trial, as a sweep's runs


def test_ray_tunes_space_samples_within_each_range():
    pytest.importorskip("ray.tune")
    from td3walker.tune import _space

    space = _space(tune_of(TINY + "algorithm.hidden_depth = { low = 1, high = 3 }\n").search)
    for _ in range(200):
        lr, batch, depth = (space[k].sample() for k in ("algorithm.actor_lr", "algorithm.batch_size",
                                                        "algorithm.hidden_depth"))
        assert 1e-4 <= lr <= 3e-3 and batch in (32, 64) and depth in (1, 2, 3)
    assert {space["algorithm.hidden_depth"].sample() for _ in range(200)} == {1, 2, 3}  # high included


def test_the_confirming_sweep_trains_the_preset_and_the_best_settings_on_every_seed():
    text, sweep = tune_of().confirm_sweep({"algorithm.actor_lr": 5e-4, "algorithm.batch_size": 64}, "a note")
    assert text.startswith("# a note\n") and tomllib.loads(text)["variants"][TUNED] == {
        "algorithm.actor_lr": 5e-4, "algorithm.batch_size": 64}
    assert list(sweep.variants) == ["td3", TUNED] and sweep.seeds == (0, 1) and sweep.steps == 3000
    assert sweep.variants[TUNED].algorithm.actor_lr == 5e-4 and sweep.variants["td3"].algorithm.actor_lr == 3e-4
    for config in sweep.variants.values():  # [set] in both
        assert config.env.id == "Pendulum-v1" and config.algorithm.hidden_width == 32


def test_the_trials_table_puts_the_best_first_and_says_how_each_ended():
    pytest.importorskip("ray.tune")
    from td3walker.tune import Trial, TuneOutcome, render_trials

    trials = [Trial("slow", {"algorithm.actor_lr": 2e-3, "algorithm.batch_size": 64}, 1000, -300.0, -250.0, True),
              Trial("good", {"algorithm.actor_lr": 1e-3, "algorithm.batch_size": 32}, 3000, -100.0, -90.0, False),
              Trial("broke", {"algorithm.actor_lr": 5e-4, "algorithm.batch_size": 32}, 0, None, None, False, "diverged")]
    outcome = TuneOutcome(Path("."), trials, best=trials[1])
    lines = render_trials(outcome, tune_of()).splitlines()
    assert lines[0].split()[:3] == ["trial", "algorithm.actor_lr", "algorithm.batch_size"]
    assert [line.split()[0] for line in lines[1:]] == ["good", "slow", "broke"]
    assert lines[1].split()[1] == "(best)" and lines[1].endswith("whole budget")
    assert lines[2].endswith("stopped early") and lines[3].endswith("diverged")


@pytest.mark.parametrize("change, named", [
    (("[search]", "[serch]"), "unknown key 'serch'"),
    (("algorithm.actor_lr = {", "algorithm.actor_rate = {"), "[search] algorithm.actor_rate: unknown key"),
    (("algorithm.actor_lr = {", "algorithm.tau = { low = 0.5, high = 2.0 }\nalgorithm.actor_lr = {"),
     "[search] algorithm.tau: 'algorithm.tau' must be in (0, 1], got 2.0"),
    (("log = true", "log = 1"), "'log' must be true or false"),
    (("low = 1e-4", "low = 1e-2"), "'low' 0.01 must be below 'high' 0.003"),
    (("low = 1e-4", "low = 0"), "a log range needs 'low' above 0"),
    (("high = 3e-3, log", "hi = 3e-3, log"), "[search] algorithm.actor_lr: unknown key 'hi'"),
    (("choices = [32, 64]", "choices = [64]"), "'choices' must list at least two values"),
    (("choices = [32, 64]", "choices = [32, 0]"), "[search] algorithm.batch_size: 'algorithm.batch_size' must be"),
    (("choices = [32, 64]", "low = 32.5, high = 64"), "'algorithm.batch_size' must be an integer, got 32.5"),
    (("algorithm.hidden_width = 32", "algorithm.actor_lr = 1e-3"), "also fixed in [set]"),
    (('"algorithm.batch_size" = { choices = [32, 64] }', '"training.seed" = { choices = [1, 2] }'),
     "the tune file's to set"),
    (("trials = 3", "trials = 0"), "'trials' must be an integer >= 1"),
    (("grace_steps = 1000", "grace_steps = 5000"), "'grace_steps' 5000 is above 'steps' 3000"),
    (('"algorithm.batch_size" = { choices = [32, 64] }', '"algorithm.batch_size" = 64'), "must be a range"),
])
def test_a_bad_tune_file_is_refused_naming_the_key(change, named):
    assert change[0] in TINY
    with pytest.raises(ConfigError) as error:
        tune_of(TINY.replace(*change))
    assert named in str(error.value)


def test_the_cli_refuses_a_bad_tune_file_in_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(TINY.replace("low = 1e-4", "low = -1"))
    out = subprocess.run([sys.executable, "-m", "td3walker.cli", "tune", str(path), "--out", str(tmp_path / "out")],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        f"td3walker: error: {path} [search] algorithm.actor_lr: a log range needs 'low' above 0, got -1"]
    assert not (tmp_path / "out").exists()


def test_without_ray_td3walker_imports_and_tune_and_sweep_say_what_to_install(tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    (tmp_path / "sweep.toml").write_text('preset = "td3"\nsteps = 1000\nseeds = [0]\nthreshold = -400\n'
                                         '[set]\nenv.id = "Pendulum-v1"\n[variants.a]\n')
    code = (f"import sys; sys.modules['ray'] = None\n"  # as if Ray were not installed
            f"import td3walker, td3walker.tune_file, td3walker.sweep_file\n"
            f"from td3walker.cli import main\n"
            f"print(main(['tune', 'tiny.toml', '--out', 'a']), main(['sweep', 'sweep.toml', '--out', 'b']))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["2", "2"], out.stdout + out.stderr
    assert out.stderr.splitlines() == [
        "td3walker: error: td3walker tune runs on Ray Tune and Optuna (ray is not installed): pip install -e "
        "'.[sweep]' in td3walker's folder",
        "td3walker: error: td3walker sweep runs on Ray, which is not installed: pip install -e '.[sweep]' in "
        "td3walker's folder"]
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_an_out_folder_holding_another_files_tune_is_refused_in_one_line(tmp_path):
    pytest.importorskip("ray.tune")
    (tmp_path / "tiny.toml").write_text(TINY)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "tune.toml").write_text(TINY.replace("trials = 3", "trials = 4"))  # another tune's
    out = subprocess.run([sys.executable, "-m", "td3walker.cli", "tune", str(tmp_path / "tiny.toml"), "--out",
                          str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith(f"td3walker: error: --out {tmp_path / 'out'} holds a tune of another file")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["tune.toml"]  # nothing else written


def test_a_trial_started_again_on_a_run_never_checkpointed_reports_only_what_it_trains(tmp_path, monkeypatch):
    pytest.importorskip("ray.tune")
    from td3walker import tune as td3tune

    params = {"algorithm.actor_lr": 1e-3, "algorithm.batch_size": 32}
    spec = tune_of(TINY.replace("steps = 3000", "steps = 1000"))
    run_dir = tmp_path / "trials" / "t0"  # a trial stopped at 1,500 env steps, before its first checkpoint
    run_dir.mkdir(parents=True)
    (run_dir / "config.toml").write_text(spec.trial_config(params).to_toml())
    (run_dir / "evaluations.csv").write_text("env_steps,episodes,mean,std,min,max,fall_rate,goal_rate,mean_length,"
                                             "wall_seconds\n" + "".join(f"{s},2,12345,0,0,0,0,0,200,1\n"
                                                                          for s in (500, 1000, 1500)))
    reports = []
    monkeypatch.setattr(td3tune.tune, "get_context", lambda: type("Context", (), {"get_trial_id": lambda self: "t0"})())
    monkeypatch.setattr(td3tune.tune, "report", reports.append)
    td3tune.run_trial(params, tune_text=spec.text, name=spec.name, source=spec.source, out=str(tmp_path))
    with (run_dir / "evaluations.csv").open() as f:
        logged = [(int(row["env_steps"]), float(row["mean"])) for row in csv.DictReader(f)]
    assert [steps for steps, _ in logged] == [500, 1000]  # trained again from its config
    assert [(r["env_steps"], r["eval"]) for r in reports] == logged  # none of the dropped rows (12345)


def tune_command(path: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "td3walker.cli", "tune", str(path), "--out", str(out), "--jobs", "2", "--quiet"]


@pytest.mark.slow
def test_a_tune_stopped_and_run_again_finishes_its_trials_and_confirms_the_best(tmp_path):
    pytest.importorskip("ray.tune")
    pytest.importorskip("optuna")
    (tmp_path / "tiny.toml").write_text(TINY.replace("seeds = [0, 1]", "seeds = [0]"))  # a shorter confirmation
    out = tmp_path / "out"
    driver = subprocess.Popen(tune_command(tmp_path / "tiny.toml", out), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    lines = []
    deadline = time.monotonic() + 600
    while not any(line.startswith("ended    trial") for line in lines):  # one trial done, others running
        assert time.monotonic() < deadline and driver.poll() is None, "".join(lines)
        lines.append(driver.stdout.readline())
    driver.send_signal(signal.SIGINT)  # Ctrl-C
    stdout = "".join(lines) + driver.communicate(timeout=300)[0]
    assert driver.returncode == 130, stdout
    assert "tune interrupted; run the same command to go on" in stdout
    assert not (out / "confirm").exists()

    again = subprocess.run(tune_command(tmp_path / "tiny.toml", out), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "tune tiny: going on from" in again.stdout
    with (out / "trials.csv").open() as f:
        trials = list(csv.DictReader(f))
    assert len(trials) == 3 and all(t["error"] == "" for t in trials)
    full = [t for t in trials if int(t["env_steps"]) == 3000]
    best = max(full, key=lambda t: float(t["score"]))
    assert f"{best['trial']} (best)" in again.stdout
    for trial in trials:  # the score: the mean of the trial's own evaluations up to where it ended
        with (out / "trials" / trial["trial"] / "evaluations.csv").open() as f:
            rows = [(int(row["env_steps"]), float(row["mean"])) for row in csv.DictReader(f)]
        means = [mean for steps, mean in rows if steps <= int(trial["env_steps"])]  # a stopped one may log on a bit
        assert [steps for steps, _ in rows[:len(means)]] == [500 * (i + 1) for i in range(len(means))]
        assert float(trial["score"]) == pytest.approx(sum(means) / len(means))
    confirm = tomllib.loads((out / "confirm.toml").read_text())
    assert confirm["variants"][TUNED] == {"algorithm.actor_lr": float(best["algorithm.actor_lr"]),
                                          "algorithm.batch_size": int(best["algorithm.batch_size"])}
    runs = sorted(p.name for p in (out / "confirm").iterdir() if p.is_dir())
    assert runs == ["td3-seed0", "tuned-seed0"]
    # the confirming run on the trials' seed is the best trial again, evaluation for evaluation
    def evaluations(run: Path) -> list[tuple[str, str]]:
        with (run / "evaluations.csv").open() as f:
            return [(row["env_steps"], row["mean"]) for row in csv.DictReader(f)]
    assert evaluations(out / "confirm" / "tuned-seed0") == evaluations(out / "trials" / best["trial"])
    table = again.stdout.strip().splitlines()[-3:]  # the confirming sweep's variants, last
    assert table[0].startswith("variant ") and table[1].startswith("td3 ") and table[2].startswith("tuned ")

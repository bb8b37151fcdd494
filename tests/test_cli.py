"""The command line: a walker smoke run, evaluate, presets, Ctrl-C and every bad-input case."""

import json
import re
import signal
import subprocess
import sys
import time

import pytest

import td3walker
from td3walker.cli import main
from td3walker.logs import read_csv

RUN_FILES = ("config.toml", "episodes.csv", "evaluations.csv", "checkpoint.safetensors", "policy.safetensors",
             "best.safetensors")


@pytest.fixture(scope="module")
def walker_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("cli") / "walker"
    code = main(["train", "--steps", "3000", "--set", "algorithm.learning_starts=1000", "--run-dir", str(run_dir),
                 "--quiet"])
    assert code == 0
    return run_dir


def tensorboard_scalars(folder) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the event files in ``folder``, by tag: TFRecord framing (length, its CRC, the event,
    its CRC) around the Event proto that tensorboardX ships."""
    import struct

    from tensorboardX.proto import event_pb2

    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


@pytest.mark.slow
def test_train_smoke_writes_every_file(walker_run):
    for name in RUN_FILES:
        assert (walker_run / name).is_file(), name
    scalars = tensorboard_scalars(walker_run / "tb")
    episodes = read_csv(walker_run / "episodes.csv")
    assert scalars["episode/return"] == [(int(r["env_steps"]), pytest.approx(r["return"], abs=1e-3)) for r in episodes]
    evals = read_csv(walker_run / "evaluations.csv")
    assert scalars["eval/mean"] == [(int(r["env_steps"]), pytest.approx(r["mean"], abs=1e-3)) for r in evals]
    assert episodes and episodes[-1]["env_steps"] <= 3000
    assert set(episodes[0]) >= {"episode", "env_steps", "return", "length", "fell", "reached_goal", "sigma",
                                "wall_seconds"}
    assert evals[-1]["env_steps"] == 3000  # final evaluation
    snapshots = sorted((walker_run / "eval-policies").glob("step-*.safetensors"), key=lambda p: int(p.stem[5:]))
    assert [p.name for p in snapshots] == [f"step-{int(row['env_steps'])}.safetensors" for row in evals]
    last = td3walker.load_policy(snapshots[-1])
    assert last.metadata["eval_score"] == pytest.approx(evals[-1]["mean"], rel=1e-5)
    assert "fall_reward = -1.0" in (walker_run / "config.toml").read_text()


def test_evaluate_reads_the_run(walker_run, capsys):
    assert main(["evaluate", str(walker_run), "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 2 and result["env_id"] == "BipedalWalker-v3"
    assert result["policy"] == str(walker_run / "best.safetensors")  # the run directory: its best policy
    expected = td3walker.evaluate(walker_run / "best.safetensors", episodes=2, seed=0)
    for key in ("mean", "std", "min", "max", "fall_rate", "goal_rate", "mean_length"):
        assert result[key] == pytest.approx(getattr(expected, key)), key
    assert main(["evaluate", str(walker_run / "policy.safetensors"), "--episodes", "1", "--seed", "4"]) == 0
    out = capsys.readouterr().out
    final = td3walker.evaluate(walker_run / "policy.safetensors", episodes=1, seed=4)
    assert "1 episodes (seeds 4..4)" in out and f"mean {final.mean:.1f}" in out and f"falls {final.fall_rate:.0%}" in out


def test_version_is_the_installed_packages(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out == f"td3walker {version('td3walker')}\n" == f"td3walker {td3walker.__version__}\n"


def test_presets_lists_each(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name, env, width in (("walker", "BipedalWalker-v3", "120"), ("hardcore", "BipedalWalkerHardcore-v3", "190"),
                             ("walker-baseline", "BipedalWalker-v3", "120"), ("walker-plus", "BipedalWalker-v3", "120")):
        line = next(l for l in out.splitlines() if l.split()[0] == name)
        assert env in line and width in line
    assert "plain TD3" in out and "terminal on fall only" in out
    assert "discount 0.97" in next(l for l in out.splitlines() if l.startswith("walker-plus "))
    fast = next(l for l in out.splitlines() if l.startswith("walker-fast "))
    assert "target rate 0.05" in fast and "over the 60,000 steps after learning starts" in fast
    assert "moving average of the actor over 1,280 steps" in fast
    assert "layer-normed critics, batches of 128, 3 updates per env step" in fast and "fall reward -10," in fast
    plus = next(l for l in out.splitlines() if l.startswith("hardcore-plus "))
    assert "batches of 128" in plus and " 2,650,000 " in plus  # its batch and its budget
    assert "layer-normed actor" in plus and "layer-normed actor" not in fast
    marked = [l.split()[0] for l in out.splitlines() if l.split() and l.split()[1:2] == ["*"]]
    assert marked == ["walker"] and "* the default" in out  # the preset `td3walker train` takes
    assert "LunarLanderContinuous-v3" in next(l for l in out.splitlines() if l.startswith("lunar "))


def test_the_progress_bar_shows_the_latest_evaluation(tmp_path, monkeypatch):
    """It showed the evaluation before last: an evaluation's result is now collected at the first
    chunk end after it is done. Evaluations are made to finish at once, so the test does not race them."""
    from td3walker import evaluator, loop

    real_start = evaluator.Evaluator.start

    def start_and_finish(self, policy, counters):
        real_start(self, policy, counters)
        self.pending[0].result()  # done before training goes on

    monkeypatch.setattr(evaluator.Evaluator, "start", start_and_finish)
    shown = []
    real = loop.Training.postfix
    monkeypatch.setattr(loop.Training, "postfix", lambda self: shown.append((self.counters.env_steps, real(self)))
                        or shown[-1][1])
    config = td3walker.TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"}, "algorithm": {"hidden_width": 16, "learning_starts": 300, "batch_size": 32},
        "training": {"total_steps": 3000, "eval_every": 1000, "eval_episodes": 1, "checkpoint_every": 0}})
    td3walker.train(config, tmp_path / "run", tensorboard=False)
    first, second, _ = (row["mean"] for row in read_csv(tmp_path / "run" / "evaluations.csv"))
    assert abs(first - second) > 0.2  # so that the bar's one decimal tells them apart
    # from the first chunk end after each evaluation to the next evaluation, the bar shows it
    assert all(shown_eval(text) == pytest.approx(first, abs=0.051) for steps, text in shown if 1000 < steps <= 2000)
    assert all(shown_eval(text) == pytest.approx(second, abs=0.051) for steps, text in shown if 2000 < steps < 3000)
    assert any(1000 < steps <= 2000 for steps, _ in shown) and any(2000 < steps < 3000 for steps, _ in shown)


def test_without_a_terminal_progress_is_a_line_per_evaluation(tmp_path, capsys):
    """In a log file a redrawn bar piles up on one line: there, a line per evaluation instead."""
    config = td3walker.TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"}, "algorithm": {"hidden_width": 16, "learning_starts": 300, "batch_size": 32},
        "training": {"total_steps": 2500, "eval_every": 1000, "eval_episodes": 1, "checkpoint_every": 0}})
    td3walker.train(config, tmp_path / "run", progress=True, tensorboard=False)
    err = capsys.readouterr().err
    assert "\r" not in err and "step/s" not in err
    rows = read_csv(tmp_path / "run" / "evaluations.csv")
    lines = [l for l in err.splitlines() if l.startswith("env steps ")]
    assert [l.split(":")[0] for l in lines] == [f"env steps {int(r['env_steps']):,} of 2,500" for r in rows]
    assert [shown_eval(l) for l in lines] == [pytest.approx(r["mean"], abs=0.051) for r in rows]


def shown_eval(text: str) -> float | None:
    """The evaluation a progress line shows, to its one decimal (the CSV keeps 6 digits: each rounding is
    its own, so the two can differ in that decimal)."""
    found = re.search(r"eval (-?\d+\.\d)\b", text)
    return float(found.group(1)) if found else None


@pytest.mark.parametrize("argv, message", [
    (["train", "--preset", "nope"], "unknown preset 'nope'"),
    (["train", "--set", "algorithm.nope=1"], "unknown key 'algorithm.nope'"),
    (["train", "--set", "algorithm.tau=abc"], "'algorithm.tau' must be a number"),
    (["train", "--set", "algorithm.gamma=2"], "'algorithm.gamma' must be in [0, 1]"),
    (["train", "--set", "algorithm.critic_layer_norm=1"], "'algorithm.critic_layer_norm' must be true or false"),
    (["train", "--set", "training.learner_threads=-1"], "'training.learner_threads' must be >= 0"),
    (["train", "--config", "/no/such.toml"], "config file not found"),
    (["train", "--set", "env.id=NoSuchEnv-v0", "--steps", "10", "--run-dir", "TMP/bad"],
     "unknown or unusable env id 'NoSuchEnv-v0'"),
    (["train", "--steps", "0"], "--steps: expected a positive integer"),
    (["train", "--set", "noise.schedule=exponential", "--set", "noise.sigma_final=0.5"],
     "'noise.sigma_final' must be <= noise.sigma (0.2) with the exponential schedule"),
    (["train", "--preset", "hardcore-plus", "--eval-every", "0"],
     "'training.average_from' must be 0 when training.eval_every is 0"),
    (["train", "--preset", "hardcore-plus", "--set", "training.eval_every=0", "--set", "training.average_from=1"],
     "'training.average_from' must be 0 when training.eval_every is 0"),
    (["train", "--set", "algorithm.simba_critics=true"], "'algorithm.simba_critics' was removed from td3walker"),
    (["train", "--set", "algorithm.reset_every=20000"], "'algorithm.reset_every' was removed from td3walker"),
    (["train", "--seed", "x"], "--seed: expected an integer >= 0"),
    (["train", "--set", "training.policy_ema_steps=-1"], "'training.policy_ema_steps' must be >= 0"),
    (["train", "--set", "training.snapshot_every=-1"], "'training.snapshot_every' must be >= 0"),
    (["train", "--set", "noise.beta=1"], "'noise.beta' was removed from td3walker"),
    (["train", "--run-dir", "RUN"], "--run-dir RUN already holds a run: choose another, or continue it with --resume RUN"),
    (["train", "--seed", str(2**64)], "'training.seed' must be in [0, 2**32)"),
    (["train", "--set", "algorithm.updates_per_step=inf"], "'algorithm.updates_per_step' must be a finite number"),
    (["train", "--set", "algorithm.replay_size=10000000000000", "--run-dir", "TMP/big"],
     "'algorithm.replay_size' 10,000,000,000,000 needs"),
    (["train", "--run-dir", "FILE"], "is a file, not a directory"),
    (["average", "RUN", "--out", "FILE/a.safetensors"], "no folder"),
    (["train", "--config", "TMP"], "is a directory; give a .toml file"),
    (["train", "--run-dir", "TMP", "--steps", "10"], "is not empty (it holds corrupt.safetensors, file)"),
    (["evaluate", "POLICY", "--env", "nomodule:Foo-v0"], "unknown or unusable env id 'nomodule:Foo-v0'"),
    (["evaluate", "CHECKPOINT"], "is a training checkpoint, not a policy"),
    (["demo", "--env", "CartPole-v1"], "--env CartPole-v1: no shipped policy for it"),
    (["evaluate", "/no/such/policy.safetensors"], "policy not found"),
    (["evaluate", "POLICY", "--by-outcome", "--video", "TMP/v.mp4"], "--by-outcome and --video: one at a time"),
    (["evaluate", "POLICY", "--env", "Pendulum-v1"], "'Pendulum-v1' has 3 and 1"),
    (["evaluate", "POLICY", "--env", "NoSuchEnv-v0"], "unknown or unusable env id"),
    (["evaluate", "POLICY", "--episodes", "0"], "--episodes: expected a positive integer"),
    (["evaluate", "CORRUPT"], "not a readable safetensors"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, walker_run, tmp_path, capsys, monkeypatch):
    import td3walker.loop

    # a case whose check broke would train the preset's whole budget: fail at once instead
    monkeypatch.setattr(td3walker.loop, "run_loop", lambda *args, **kwargs: pytest.fail("it started training"))
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"garbage")
    (tmp_path / "file").write_text("not a folder")
    names = {"POLICY": walker_run / "policy.safetensors", "CORRUPT": corrupt, "RUN": walker_run,
             "CHECKPOINT": walker_run / "checkpoint.safetensors",
             "FILE": tmp_path / "file"}
    argv = [a.replace("TMP", str(tmp_path)) for a in argv]
    argv = [str(names[a]) if a in names else a.replace("FILE/", f"{tmp_path / 'file'}/") for a in argv]
    code = run_cli(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert message.replace(" RUN", f" {walker_run}") in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def run_cli(argv):
    """main()'s exit code, whether it returns it or argparse exits with it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.mark.slow
def test_ctrl_c_saves_and_exits_130(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "td3walker.cli", "train", "--steps", "100000", "--eval-every", "0",
           "--set", "algorithm.learning_starts=500", "--run-dir", str(run_dir), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    episodes = run_dir / "episodes.csv"
    deadline = time.time() + 120
    while time.time() < deadline and (not episodes.exists() or len(episodes.read_text().splitlines()) < 12):
        time.sleep(0.2)  # wait until learning is under way (past 500 steps)
    if time.time() >= deadline:
        proc.kill()
        pytest.fail("the run wrote no 11 episodes in 120 s")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in out and f"{run_dir}  (policy: policy.safetensors, checkpoint" in out  # no evaluation: no best
    assert (run_dir / "policy.safetensors").is_file() and (run_dir / "checkpoint.safetensors").is_file()
    from td3walker import load_policy
    policy = load_policy(run_dir / "policy.safetensors")
    assert 500 < policy.metadata["steps_trained"] < 100000


def test_output_piped_into_a_reader_that_stops_is_no_traceback():
    proc = subprocess.run(f"'{sys.executable}' -m td3walker.cli presets | head -1", shell=True,
                          capture_output=True, text=True)
    assert proc.stdout.startswith("preset") and proc.stdout.count("\n") == 1
    assert "Traceback" not in proc.stderr


def test_td3walkers_warnings_are_one_line_and_another_librarys_as_python_prints_them(tmp_path):
    cmd = [sys.executable, "-m", "td3walker.cli", "train", "--preset", "td3", "--env", "Pendulum-v1", "--steps", "300",
           "--eval-every", "0", "--run-dir", str(tmp_path / "run"), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert ("td3walker: warning: training.total_steps 300 is not above algorithm.learning_starts 25,000: this run "
            "takes random actions only and learns nothing\n") in proc.stderr
    assert "UserWarning" not in proc.stderr and "cli.py" not in proc.stderr  # no Python source line shown

    from td3walker.cli import _format_warning
    python = _format_warning("deprecated", DeprecationWarning, "/elsewhere/gymnasium/core.py", 7, "x = 1")
    assert python == "/elsewhere/gymnasium/core.py:7: DeprecationWarning: deprecated\n  x = 1\n"

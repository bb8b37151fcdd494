"""Shipped policies, the demo's video, and learning-curve plots."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import td3walker
from td3walker.api import SHIPPED_POLICIES, shipped_policy_path
from td3walker.cli import main
from td3walker.errors import PolicyFileError, TD3WalkerError
from td3walker.plots import moving_average, plot_runs


def test_shipped_v3_policy_loads_by_env_id_and_walks():
    policy = td3walker.load_policy("BipedalWalker-v3")
    assert policy.env_id == "BipedalWalker-v3" and policy.obs_dim == 24 and policy.act_dim == 4
    result = td3walker.evaluate("BipedalWalker-v3", episodes=1, seed=7)
    assert result.mean > 300 and result.goal_rate == 1, f"shipped v3 policy scored {result.mean:.1f}"  # its card: min 335.5


def test_shipped_hardcore_policy_loads_by_env_id_and_clears_the_course():
    policy = td3walker.load_policy("BipedalWalkerHardcore-v3")
    assert policy.env_id == "BipedalWalkerHardcore-v3" and policy.layers[0]["w"].shape == (24, 256)
    result = td3walker.evaluate("BipedalWalkerHardcore-v3", episodes=1, seed=0)
    assert result.mean > 300 and result.goal_rate == 1, f"shipped hardcore policy scored {result.mean:.1f}"


def test_shipped_lunar_policy_loads_by_env_id_and_lands(capsys):
    policy = td3walker.load_policy("LunarLanderContinuous-v3")
    assert policy.env_id == "LunarLanderContinuous-v3" and (policy.obs_dim, policy.act_dim) == (8, 2)
    result = td3walker.evaluate("LunarLanderContinuous-v3", episodes=1, seed=0)
    assert result.mean > 200 and result.goal_rate == 1, f"shipped lunar policy scored {result.mean:.1f}"
    assert main(["evaluate", "LunarLanderContinuous-v3", "--episodes", "1"]) == 0
    assert "landings 100%" in capsys.readouterr().out


def test_unknown_env_id_has_no_shipped_policy():
    with pytest.raises(PolicyFileError, match="policy not found"):
        td3walker.load_policy("Pendulum-v1")
    assert set(SHIPPED_POLICIES) == {"BipedalWalker-v3", "BipedalWalkerHardcore-v3", "LunarLanderContinuous-v3"}


@pytest.mark.slow
def test_demo_writes_a_video(tmp_path, capsys):
    out = tmp_path / "demo.mp4"
    assert main(["demo", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "return" in text and str(out) in text


def test_demo_of_a_policy_plays_on_the_policys_own_env(tmp_path, monkeypatch, capsys):
    import td3walker.api

    played = {}

    def fake_evaluate(policy, env_id, episodes, seed, video):  # the episode itself is tested above
        played.update(env_id=env_id, video=video)
        return SimpleNamespace(mean=1.0, mean_length=5, goal_rate=0.0, fall_rate=1.0, outcome_names=("falls", "goals"))

    monkeypatch.setattr(td3walker.api, "evaluate", fake_evaluate)
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--policy", "BipedalWalkerHardcore-v3"]) == 0
    assert played == {"env_id": "BipedalWalkerHardcore-v3", "video": "bipedalwalkerhardcore-v3-demo.mp4"}
    assert capsys.readouterr().out.startswith("BipedalWalkerHardcore-v3, seed 0")
    assert main(["demo", "--out", "x.gif"]) == 0
    assert played == {"env_id": "BipedalWalker-v3", "video": "x.gif"}


def test_evaluate_video_gif_and_bad_video_names(tmp_path):
    policy = td3walker.load_policy(shipped_policy_path("BipedalWalker-v3"))
    # random weights: the walker falls within a few dozen steps, so the video is short
    rng = np.random.default_rng(0)
    layers = [{"w": rng.standard_normal(l["w"].shape).astype(np.float32), "b": l["b"]} for l in policy.layers]
    falling = td3walker.Policy(layers, policy.action_low, policy.action_high, {"env_id": "BipedalWalker-v3"})
    gif = tmp_path / "fall.gif"
    td3walker.evaluate(falling, episodes=1, video=gif)
    assert gif.read_bytes()[:3] == b"GIF"
    with pytest.raises(TD3WalkerError, match="must end in .mp4 or .gif"):
        td3walker.evaluate(falling, episodes=1, video=tmp_path / "x.avi")
    with pytest.raises(TD3WalkerError, match="does not exist"):
        td3walker.evaluate(falling, episodes=1, video=tmp_path / "no" / "x.mp4")


def test_an_unwritable_video_is_a_clear_error_before_the_episode_is_played(tmp_path, monkeypatch):
    import importlib

    evaluate_module = importlib.import_module("td3walker.evaluate")  # td3walker.evaluate is also a function

    def no_episode(*args, **kwargs):
        raise AssertionError("the episode was played before the video file was checked")

    monkeypatch.setattr(evaluate_module, "run_episodes", no_episode)
    policy = td3walker.load_policy(shipped_policy_path("BipedalWalker-v3"))
    (tmp_path / "taken.gif").mkdir()  # a folder where the file should go
    for path in (Path("/proc/td3walker-test.gif"), tmp_path / "taken.gif"):
        with pytest.raises(TD3WalkerError, match="cannot write the video"):
            td3walker.evaluate(policy, episodes=1, video=path)
    assert main(["evaluate", "BipedalWalker-v3", "--episodes", "1", "--video", str(tmp_path / "taken.gif")]) == 2
    (tmp_path / "gone").mkdir()
    recorder = evaluate_module.VideoRecorder(tmp_path / "gone" / "x.mp4")
    assert not (tmp_path / "gone" / "x.mp4").exists()  # the check leaves no empty file behind
    (tmp_path / "gone").rmdir()  # the folder disappears while the episode plays
    recorder.frames = [np.zeros((16, 16, 3), np.uint8)]
    with pytest.raises(TD3WalkerError, match="cannot write the video"):
        recorder.write()


def test_moving_average():
    values = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_allclose(moving_average(values, 2), [1.0, 1.5, 2.5, 3.5, 4.5])
    np.testing.assert_allclose(moving_average(values, 10), [1.0, 1.5, 2.0, 2.5, 3.0])


def write_run(folder, n=30, seed=0):
    rng = np.random.default_rng(seed)
    folder.mkdir()
    rows = ["episode,env_steps,return,training_return,length,fell,reached_goal,sigma,wall_seconds"]
    for i in range(1, n + 1):
        rows.append(f"{i},{i * 100},{rng.normal(i * 5, 10):.2f},0,100,0,0,0.1,{i}")
    (folder / "episodes.csv").write_text("\n".join(rows) + "\n")
    (folder / "evaluations.csv").write_text(
        "env_steps,episodes,mean,std,min,max,fall_rate,goal_rate,mean_length,wall_seconds\n"
        "1000,10,40,1,39,41,0,0,100,10\n2000,20,90,1,89,91,0,0,100,20\n")


def test_plot_overlays_runs(tmp_path, capsys, monkeypatch):
    import csv

    import matplotlib.image
    from matplotlib.axes import Axes

    write_run(tmp_path / "a")
    write_run(tmp_path / "b", seed=1)
    drawn, draw = [], Axes.plot
    monkeypatch.setattr(Axes, "plot", lambda self, *args, **kw: drawn.append(args) or draw(self, *args, **kw))
    out = tmp_path / "curves.png"
    assert main(["plot", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out), "--window", "5",
                 "--x", "env_steps", "--title", "two runs"]) == 0
    assert matplotlib.image.imread(out).shape[:2] == (550, 990)  # 9 x 5 inches at 110 dpi
    drawn = [args for args in drawn if len(args[0])]  # (the legend's keys are drawn empty)
    assert len(drawn) == 6  # per run: each episode, their moving average, the evaluations
    for run, (episodes, average, evaluations) in zip("ab", (drawn[:3], drawn[3:])):
        with (tmp_path / run / "episodes.csv").open() as f:
            returns = [float(row["return"]) for row in csv.DictReader(f)]
        np.testing.assert_array_equal(episodes[0], np.arange(1, 31) * 100)  # x: the env steps, not the episodes
        np.testing.assert_allclose(episodes[1], returns)
        np.testing.assert_array_equal(average[0], episodes[0])
        window_5 = [np.mean(returns[max(0, i - 4):i + 1]) for i in range(len(returns))]  # the last 5, fewer at first
        np.testing.assert_allclose(average[1], window_5)
        np.testing.assert_array_equal(evaluations[0], [1000, 2000])
        np.testing.assert_array_equal(evaluations[1], [40, 90])
    assert not np.allclose(drawn[1][1], drawn[4][1])  # the two runs' own curves


def test_plot_draws_the_solved_line_of_the_runs_task(tmp_path, monkeypatch):
    from matplotlib.axes import Axes

    lines, axhline = [], Axes.axhline
    monkeypatch.setattr(Axes, "axhline", lambda self, y, *a, **kw: lines.append(y) or axhline(self, y, *a, **kw))
    for name, preset in (("lander", "lunar"), ("walker", "walker")):
        write_run(tmp_path / name)
        (tmp_path / name / "config.toml").write_text(td3walker.TD3Config.preset(preset).to_toml())
    assert main(["plot", str(tmp_path / "lander"), "--out", str(tmp_path / "a.png")]) == 0
    assert lines == [200.0]
    assert main(["plot", str(tmp_path / "lander"), str(tmp_path / "walker"), "--out", str(tmp_path / "b.png")]) == 0
    assert lines == [200.0, 200.0, 300.0]


def test_plot_bad_input(tmp_path, capsys):
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    write_run(tmp_path / "a")
    assert main(["plot", str(tmp_path / "a"), "--out", str(tmp_path / "x.jpg")]) == 2
    assert "must end in .png" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "a"), "--out", str(tmp_path / "no" / "x.png")]) == 2
    assert "no folder" in capsys.readouterr().err
    write_run(tmp_path / "empty", n=0)
    assert main(["plot", str(tmp_path / "empty"), "--out", str(tmp_path / "x.png")]) == 2
    assert "no finished episode" in capsys.readouterr().err
    with (tmp_path / "a" / "episodes.csv").open("a") as f:
        f.write("31,3100,-100")  # a row cut short
    assert main(["plot", str(tmp_path / "a"), "--out", str(tmp_path / "x.png")]) == 2
    assert "unreadable CSV" in capsys.readouterr().err
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "episodes.csv").write_text("a,b\n1,2\n")  # not td3walker's columns
    assert main(["plot", str(tmp_path / "other"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "episodes.csv: unreadable CSV (no column 'episode', 'env_steps', 'return')" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.png").exists()


def test_plot_of_a_glob_skips_what_is_not_a_run(tmp_path, capsys):
    write_run(tmp_path / "a")
    (tmp_path / "notes").mkdir()
    (tmp_path / "README.txt").write_text("not a run")
    out = tmp_path / "x.png"
    assert main(["plot", str(tmp_path / "README.txt"), str(tmp_path / "a"), str(tmp_path / "notes"),
                 "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert f"skipping {tmp_path / 'notes'}: not a run directory" in captured.err
    assert f"skipping {tmp_path / 'README.txt'}: not a run directory" in captured.err
    assert out.stat().st_size > 5_000 and f"plot: {out}" in captured.out
    assert main(["plot", str(tmp_path / "notes"), str(tmp_path / "README.txt"), "--out", str(out)]) == 2
    assert "no run directory (one with an episodes.csv) among" in capsys.readouterr().err

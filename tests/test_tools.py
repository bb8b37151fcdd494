"""The product tools: compare, evaluate --by-outcome and report, against independent computations."""

import json
import math
import statistics

import numpy as np
import pytest

import td3walker
from td3walker.cli import main
from td3walker.logs import read_csv

from test_policy import random_policy, write_run_policies


def test_compare_plays_every_policy_on_the_same_episodes_with_the_paired_difference(tmp_path, capsys):
    policies = [random_policy(np.random.default_rng(seed)) for seed in (1, 2)]
    paths = [p.save(tmp_path / f"p{i}.safetensors", env_id="BipedalWalker-v3") for i, p in enumerate(policies)]
    compared = td3walker.compare(paths, episodes=4, seed=50)
    singles = [td3walker.evaluate(p, "BipedalWalker-v3", episodes=4, seed=50) for p in policies]
    assert [c.result.returns for c in compared] == [s.returns for s in singles]  # the same episodes
    diffs = [b - a for a, b in zip(singles[0].returns, singles[1].returns)]
    assert compared[0].difference is None
    assert compared[1].difference == pytest.approx(statistics.mean(diffs))
    assert compared[1].stderr == pytest.approx(statistics.stdev(diffs) / math.sqrt(4))
    assert main(["compare", *map(str, paths), "--episodes", "4", "--seed", "50", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["mean"] for r in rows] == pytest.approx([s.mean for s in singles])
    assert rows[1]["difference"] == pytest.approx(statistics.mean(diffs))


def test_compare_takes_a_window_of_a_runs_evaluated_policies_averaged(tmp_path, capsys):
    run = tmp_path / "run"
    members = write_run_policies(run, np.random.default_rng(3), (1000, 2000, 3000))
    from td3walker.comparison import resolve

    name, averaged = resolve(f"{run}@2000:3000")
    assert "average of 2" in name
    expected = (members[2000].layers[0]["w"].astype(np.float64) + members[3000].layers[0]["w"]) / 2
    np.testing.assert_allclose(averaged.layers[0]["w"], expected, rtol=1e-6)
    assert main(["compare", "BipedalWalker-v3", f"{run}@2000:3000", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert f"{run}@2000:3000 (average of 2)" in out
    for bad, message in ((f"{run}@2000", "RUN_DIR@FROM:TO"), (f"{tmp_path}/none@1:2", "no run directory"),
                         (f"{run}@5000:6000", "no evaluated policy from step 5000")):
        assert main(["compare", bad]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1


def test_compare_plays_the_mean_action_of_policies_joined_by_a_plus(tmp_path, capsys):
    from td3walker import Ensemble
    from td3walker.evaluate import run_episodes

    rng = np.random.default_rng(14)  # members whose episodes end in ~100 steps, not 1600
    run = tmp_path / "run"
    members = write_run_policies(run, rng, (1000, 2000, 3000))
    single = random_policy(rng).save(tmp_path / "single.safetensors", env_id="BipedalWalker-v3")
    plus = td3walker.load_policy(single).save(tmp_path / "a+b.safetensors")  # a path that exists is a path
    window = td3walker.average(run, 2000, 3000)
    compared = td3walker.compare([plus, f"{run}@2000:3000+{single}", f"{run}@1000:1000+{run}@2000:3000+{single}"],
                                 episodes=2, seed=60)
    assert compared[0].name == str(plus) and "(mean action of 2)" in compared[1].name
    for row, parts in ((compared[1], [window, td3walker.load_policy(single)]),
                       (compared[2], [members[1000], window, td3walker.load_policy(single)])):
        mean_action = lambda obs: sum(p(obs) for p in parts) / len(parts)  # noqa: E731
        played = run_episodes(mean_action, "BipedalWalker-v3", 2, 60)
        np.testing.assert_allclose(row.result.returns, played.returns, rtol=1e-4)
    assert compared[1].result.returns != compared[0].result.returns
    ensemble = Ensemble([window, td3walker.load_policy(single)])  # the same from Python
    assert td3walker.evaluate(ensemble, episodes=2, seed=60).returns == compared[1].result.returns
    assert main(["compare", str(single), f"{single}+BipedalWalker-v3", "--episodes", "1"]) == 0
    assert "(mean action of 2)" in capsys.readouterr().out
    for bad, message in ((f"{single}+", "two or more policies joined by '+'"),
                         (f"{single}+{tmp_path}/none.safetensors", "policy not found"),
                         (f"{single}+LunarLanderContinuous-v3",
                          "policy 1 takes 8 observations and gives 2 actions, policy 0 24 and 4")):
        assert main(["compare", bad]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("env_id, names", [
    ("BipedalWalkerHardcore-v3", ("goal", "time limit", "fall: stump", "fall: stairs", "fall: pit", "fall: open ground")),
    ("BipedalWalker-v3", ("goal", "time limit", "fall")),  # no obstacle on its course
    ("LunarLanderContinuous-v3", ("landing", "time limit", "crash: on its hull", "crash: off the screen"))])
def test_evaluate_by_outcome_counts_every_episode_as_evaluate_does(capsys, env_id, names):
    assert main(["evaluate", env_id, "--episodes", "4", "--seed", "12000000", "--by-outcome", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    expected = td3walker.evaluate(env_id, episodes=4, seed=12_000_000)
    assert got["mean"] == pytest.approx(expected.mean)
    rows = {row["outcome"]: row for row in got["by_outcome"]}
    assert tuple(rows) == names
    assert sum(row["episodes"] for row in rows.values()) == 4
    assert rows[names[0]]["episodes"] == sum(expected.reached_goal)
    failures = sum(row["episodes"] for name, row in rows.items() if name.startswith(("fall", "crash")))
    assert failures == sum(expected.fell)
    total = sum(row["mean_return"] * row["episodes"] for row in rows.values() if row["episodes"])
    assert total / 4 == pytest.approx(expected.mean)


def test_outcomes_tell_the_obstacles_apart():
    from gymnasium.envs.box2d.bipedal_walker import TERRAIN_STEP

    from td3walker.envs import make_env
    from td3walker.outcomes import obstacles

    env = make_env("BipedalWalkerHardcore-v3")
    env.reset(seed=12_000_000)
    found = obstacles(env.unwrapped)
    widths = {kind: {round((x_max - x_min) / TERRAIN_STEP) for k, x_min, x_max in found if k == kind}
              for kind in ("stump", "stairs", "pit")}
    assert widths == {"stump": {1, 2}, "stairs": {4}, "pit": {1}}
    assert sum(k == "pit" for k, _, _ in found) % 2 == 0  # a pit has two walls


def test_a_fall_is_put_down_to_the_nearest_obstacle_within_reach_else_open_ground():
    from types import SimpleNamespace

    from gymnasium.envs.box2d.bipedal_walker import TERRAIN_STEP

    from td3walker.envs import make_env
    from td3walker.outcomes import REACH, obstacles, where_it_fell

    env = make_env("BipedalWalkerHardcore-v3")
    env.reset(seed=12_000_000)
    course = env.unwrapped
    found = obstacles(course)

    def at(x):  # the course, with the hull moved to x
        return SimpleNamespace(terrain=course.terrain, hull=SimpleNamespace(position=(x, 0.0)))

    for kind, x_min, x_max in found:
        nearest = min(found, key=lambda o: max(o[1] - (x_min - TERRAIN_STEP), (x_min - TERRAIN_STEP) - o[2], 0.0))
        assert where_it_fell(at(x_min - TERRAIN_STEP)) == nearest[0]  # a step before it
        assert where_it_fell(at((x_min + x_max) / 2)) == kind  # over it
    along = sorted(found, key=lambda o: o[1])
    gaps = [(a[2], b[1]) for a, b in zip(along, along[1:])]
    left, right = max(gaps, key=lambda g: g[1] - g[0])
    assert right - left > 2 * REACH * TERRAIN_STEP  # a stretch of open ground on this course
    assert where_it_fell(at((left + right) / 2)) == "open ground"
    assert where_it_fell(at(left + (REACH - 0.5) * TERRAIN_STEP)) != "open ground"  # still within reach


def test_by_outcome_refuses_a_task_it_does_not_know_before_playing(tmp_path, capsys, monkeypatch):
    import td3walker.outcomes

    path = random_policy(np.random.default_rng(4), obs=3, act=1).save(tmp_path / "p.safetensors", env_id="Pendulum-v1")
    monkeypatch.setattr(td3walker.outcomes, "run_episodes", lambda *args, **kwargs: pytest.fail("an episode was played"))
    assert main(["evaluate", str(path), "--episodes", "1", "--by-outcome"]) == 2
    assert "--by-outcome reads how a BipedalWalker or a LunarLander episode ended, not 'Pendulum-v1'" in capsys.readouterr().err


def fake_run(run_dir, means, steps=None):
    """A run directory's config and logs: evaluations of ``means`` every 1000 env steps."""
    run_dir.mkdir(parents=True)
    (run_dir / "config.toml").write_text(td3walker.TD3Config.preset("walker").to_toml())
    steps = steps or [1000 * (i + 1) for i in range(len(means))]
    (run_dir / "evaluations.csv").write_text(
        "env_steps,episodes,mean,std,min,max,fall_rate,goal_rate,mean_length,wall_seconds\n"
        + "".join(f"{s},{s // 500},{m},1,0,0,0,0,0,{s / 100}\n" for s, m in zip(steps, means)))
    (run_dir / "episodes.csv").write_text(
        "episode,env_steps,return,training_return,length,fell,reached_goal,sigma,wall_seconds\n"
        + "".join(f"{e},{e * 250},0,0,250,0,0,0.1,{e}\n" for e in range(1, 4 * len(means) + 1)))


def test_report_gives_the_first_evaluation_at_each_threshold_and_how_it_held(tmp_path, capsys):
    fake_run(tmp_path / "run", [100.0, 260.0, 301.0, 240.0, 305.0, 310.0])
    report = td3walker.report(tmp_path / "run")
    firsts = {m.threshold: m for m in report.milestones}
    assert firsts[250].env_steps == 2000 and firsts[250].episodes == 8 and firsts[250].wall_seconds == 20.0
    assert firsts[280].env_steps == 3000 and firsts[300].env_steps == 3000
    assert firsts[300].later_share == pytest.approx(2 / 3) and firsts[300].later_worst == 240.0
    assert firsts[250].later_share == pytest.approx(3 / 4)
    assert (report.best, report.best_at, report.final) == (310.0, 6000, 310.0)
    assert main(["report", str(tmp_path / "run"), "--threshold", "305", "--markdown"]) == 0
    out = capsys.readouterr().out
    assert f"| {tmp_path / 'run'} | >= 305 | 5,000 | 20 | 50 s | 100% | 310.0 |" in out
    assert main(["report", str(tmp_path / "run"), "--threshold", "400"]) == 0
    out = capsys.readouterr().out
    assert ">= 400" in out and "never" in out
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_report_windows_average_the_evaluations_and_training_falls_in_each_span(tmp_path, capsys):
    fake_run(tmp_path / "run", [100.0, 200.0, 300.0, 250.0, 310.0, 320.0])
    evals = (tmp_path / "run" / "evaluations.csv").read_text().splitlines()
    falls = [0.5, 0.4, 0.1, 0.3, 0.0, 0.2]  # fall_rate is the 7th column
    (tmp_path / "run" / "evaluations.csv").write_text("\n".join(
        [evals[0]] + [",".join(line.split(",")[:6] + [str(f)] + line.split(",")[7:]) for line, f in zip(evals[1:], falls)]))
    episodes = (tmp_path / "run" / "episodes.csv").read_text().splitlines()  # one every 250 env steps
    (tmp_path / "run" / "episodes.csv").write_text("\n".join(
        [episodes[0]] + [line.replace(",250,0,", f",250,{int(i % 3 == 0)},") for i, line in enumerate(episodes[1:], 1)]))
    report = td3walker.report(tmp_path / "run", windows=[(1000, 3000), (3000, None)])
    first, rest = report.windows
    assert (first.evaluations, first.mean, first.fall_rate) == (2, 250.0, pytest.approx(0.25))  # 2000 and 3000
    assert first.episodes == 8 and first.training_falls == pytest.approx(3 / 8)  # episodes 5-12: 6, 9, 12 fell
    assert (rest.evaluations, rest.mean, rest.fall_rate) == (3, pytest.approx(880 / 3), pytest.approx(0.5 / 3))
    assert rest.episodes == 12 and rest.training_falls == pytest.approx(4 / 12)  # 13-24: 15, 18, 21, 24
    assert main(["report", str(tmp_path / "run"), "--window", "1k:3k", "--window", "0.003M:", "--markdown"]) == 0
    out = capsys.readouterr().out
    assert f"| {tmp_path / 'run'} | (1k, 3k] | 2 | 250.0 | 25.0% | 8 | 37.5% |" in out
    assert f"| {tmp_path / 'run'} | (3k, end] | 3 | 293.3 | 16.7% | 12 | 33.3% |" in out
    from td3walker.reports import parse_window

    assert parse_window("1.025M:2.65M") == (1_025_000, 2_650_000)  # floats would make 1.025M 1024999.99...
    assert parse_window("0.0015M:") == (1_500, None)
    for bad in ("3k:1k", "1k", "a:b", "1.5:", "inf:", "nan:", "-1k:2k", "1k:1k", "0.0000015M:"):
        with pytest.raises(SystemExit) as stop:
            main(["report", str(tmp_path / "run"), f"--window={bad}"])
        err = capsys.readouterr().err.strip().splitlines()
        assert stop.value.code == 2 and len(err) == 1 and f"--window: '{bad}' is not AFTER:UNTIL" in err[0]


def test_report_snapshots_plays_each_on_the_runs_own_evaluation_episodes(tmp_path):
    config = td3walker.TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"},
        "algorithm": {"hidden_width": 16, "learning_starts": 300, "batch_size": 32},
        "training": {"total_steps": 1000, "eval_every": 500, "eval_episodes": 2, "checkpoint_every": 0,
                     "snapshot_every": 250, "seed": 3},
    })
    td3walker.train(config, tmp_path / "run", tensorboard=False)
    report = td3walker.report(tmp_path / "run", thresholds=[-2000.0], snapshots=True)
    rows = {int(row["env_steps"]): row for row in read_csv(tmp_path / "run" / "snapshot-evaluations.csv")}
    assert list(rows) == [256, 500, 756, 1000]  # chunks of 64 from 0, cut at the evaluations
    own = {int(row["env_steps"]): row for row in read_csv(tmp_path / "run" / "evaluations.csv")}
    for step in (500, 1000):  # the same policy on the same episodes as the run's own evaluation (CSV: 6 digits)
        assert rows[step]["mean"] == pytest.approx(own[step]["mean"], rel=1e-5)
    assert report.snapshot_milestones[0].env_steps == 256  # Pendulum scores above -2000 from the start
    # a second report plays nothing again
    before = (tmp_path / "run" / "snapshot-evaluations.csv").read_text()
    td3walker.report(tmp_path / "run", thresholds=[-2000.0], snapshots=True)
    assert (tmp_path / "run" / "snapshot-evaluations.csv").read_text() == before


def test_a_share_of_episodes_never_rounds_an_episode_away():
    from td3walker.evaluate import percent

    assert [percent(k / 100) for k in (0, 7, 29, 57, 58, 100)] == ["0%", "7%", "29%", "57%", "58%", "100%"]
    assert [percent(k / 200) for k in (1, 199)] == ["0.5%", "99.5%"]  # one crash in 200 is not 0%
    assert percent(1 / 8) == "12.5%" and percent(0) == "0%"

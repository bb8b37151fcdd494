"""The benchmark scripts still run against the package's current API (they are not part of the
package, so nothing else imports them)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.fixture(scope="module")
def throughput():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import throughput
        yield throughput
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_throughput_times_an_update_and_counts_its_flops(throughput):
    small_seconds, small_flops = throughput.update_seconds_and_flops(8, n_chunks=1, chunk=4)
    _, wide_flops = throughput.update_seconds_and_flops(16, n_chunks=1, chunk=4)
    _, half_batch_flops = throughput.update_seconds_and_flops(8, batch_size=128, n_chunks=1, chunk=4)
    assert small_seconds > 0
    assert 0 < small_flops < wide_flops
    assert 0.4 * small_flops < half_batch_flops < 0.6 * small_flops  # an update's work scales with its batch


def test_throughput_names_a_missing_peer_library_before_measuring(throughput, monkeypatch, capsys):
    real_find_spec = throughput.importlib.util.find_spec
    monkeypatch.setattr(throughput.importlib.util, "find_spec",
                        lambda name, *a: None if name == "sbx" else real_find_spec(name, *a))
    monkeypatch.setattr(throughput, "env_step_seconds", lambda: pytest.fail("measured before checking the peers"))
    monkeypatch.setattr(sys, "argv", ["throughput.py", "--peers", "sbx"])
    with pytest.raises(SystemExit) as stop:
        throughput.main()
    assert stop.value.code == 2
    assert "--peers sbx needs sbx: pip install -e '.[bench]'" in capsys.readouterr().err


def test_curve_report_reads_the_committed_hardcore_run():
    run = BENCHMARKS / "learning-runs" / "hardcore-seed0"
    out = subprocess.run([sys.executable, str(BENCHMARKS / "curve_report.py"), str(run)],
                         capture_output=True, text=True, check=True).stdout
    # The run's evaluations.csv: first mean >= 250 at 350,000 env steps, never >= 300.
    row_250 = next(line for line in out.splitlines() if line.startswith("| 250 "))
    assert "350000" in row_250
    row_300 = next(line for line in out.splitlines() if line.startswith("| 300 "))
    assert row_300 == "| 300 | - | - | - | - |"


def test_curve_report_rows_at_equal_env_steps():
    run = BENCHMARKS / "learning-runs" / "hardcore-seed0"
    out = subprocess.run([sys.executable, str(BENCHMARKS / "curve_report.py"), str(run), "--every-steps", "500000"],
                         capture_output=True, text=True, check=True).stdout
    table = out[out.index("| episode |"):].splitlines()[2:]  # the second table: episode, env steps, ...
    rows = [line.split(" | ") for line in table if line.startswith("| ")]
    steps = [int(r[1]) for r in rows]
    assert [s // 500_000 for s in steps] == [1, 2, 3, 3]  # past 500k, 1M, 1.5M, and the last episode
    episodes = (run / "episodes.csv").read_text().splitlines()[1:]
    first_past_1m = next(line for line in episodes if int(line.split(",")[1]) >= 1_000_000)
    assert rows[1][0] == "| " + first_past_1m.split(",")[0]


def test_twin_devices_computes_the_same_updates_as_one_device():
    out = subprocess.run([sys.executable, str(BENCHMARKS / "twin_devices.py"), "--widths", "32", "--rounds", "0"],
                         capture_output=True, text=True, check=True).stdout
    after_one_group = re.search(r"difference after 2 updates: (\S+)", out)
    assert after_one_group, out
    assert float(after_one_group.group(1)) < 1e-5  # a wrong critic or target would be off by ~lr (1e-3)


def test_average_report_plays_single_and_averaged_policies(tmp_path):
    import numpy as np
    from test_policy import write_run_policies

    write_run_policies(tmp_path, np.random.default_rng(8), (1000, 2000, 3000))
    first = tmp_path / "eval-policies" / "step-1000.safetensors"
    out = subprocess.run([sys.executable, str(BENCHMARKS / "average_report.py"), str(tmp_path), "--single", "1000",
                          "--windows", "2000:3000", "--policy", str(first), "--episodes", "2"],
                         capture_output=True, text=True, check=True).stdout
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [row[0] for row in rows] == [f"| {first}", "| step 1000 alone", "| average of 2 from 2000 to 3000"]
    assert rows[0][-1] == "- |" and rows[1][-1] == "+0.0 +- 0.0 |"  # the same policy, paired with itself
    assert rows[2][-1] != "+0.0 +- 0.0 |"
    bad = subprocess.run([sys.executable, str(BENCHMARKS / "average_report.py"), str(tmp_path), "--single", "5"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "evaluated no policy at step 5" in bad.stderr


def test_ship_policy_average_writes_the_average_and_its_card(tmp_path):
    import numpy as np
    from test_policy import write_run_policies

    import td3walker

    run = tmp_path / "run"
    members = write_run_policies(run, np.random.default_rng(9), (1000, 2000, 3000))
    members[3000].save(run / "policy.safetensors", steps_trained=3000, episodes_trained=30)
    (run / "evaluations.csv").write_text(
        "env_steps,episodes,mean,std,min,max,fall_rate,goal_rate,mean_length,wall_seconds\n"
        + "".join(f"{s},{s // 100},-100,1,-101,-99,1,0,50,{s / 10}\n" for s in (1000, 2000, 3000)))
    (run / "episodes.csv").write_text(
        "episode,env_steps,return,training_return,length,fell,reached_goal,sigma,wall_seconds\n"
        + "".join(f"{e},{e * 100},-100,-1,100,1,0,0.1,{e * 10}\n" for e in range(1, 31)))
    out = tmp_path / "shipped"
    subprocess.run([sys.executable, str(BENCHMARKS / "ship_policy.py"), str(run), "--name", "test-policy",
                    "--command", "td3walker train ...", "--average", "2000:3000", "--episodes", "1",
                    "--out-dir", str(out)], capture_output=True, text=True, check=True)
    shipped = td3walker.load_policy(out / "test-policy.safetensors")
    assert shipped.metadata["averaged_steps"] == [2000, 3000]
    np.testing.assert_allclose(shipped.layers[0]["w"], (members[2000].layers[0]["w"] + members[3000].layers[0]["w"]) / 2,
                               rtol=1e-6, atol=1e-6)
    card = (out / "test-policy.md").read_text()
    assert "the weight average of the 2 policies the run evaluated from 2000 to 3000 env steps" in card
    assert (out / "test-policy.png").stat().st_size > 0


def test_falls_report_counts_every_episode_and_matches_evaluate():
    import td3walker

    out = subprocess.run([sys.executable, str(BENCHMARKS / "falls.py"), "BipedalWalkerHardcore-v3", "--episodes", "4",
                          "--seed", "12000000"], capture_output=True, text=True, check=True).stdout
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in out.splitlines() if line.startswith("| ")}
    counts = {outcome: int(cells[0]) for outcome, cells in rows.items() if outcome != "outcome"}
    assert counts.pop("all") == 4 and sum(counts.values()) == 4
    expected = td3walker.evaluate("BipedalWalkerHardcore-v3", episodes=4, seed=12_000_000)
    assert float(rows["all"][2]) == round(expected.mean, 1)
    assert float(rows["all"][3].rstrip(" |")) == round(expected.mean_length)
    assert counts["goal"] == sum(expected.reached_goal)


def test_falls_report_tells_the_obstacles_apart():
    from gymnasium.envs.box2d.bipedal_walker import TERRAIN_STEP
    from td3walker.envs import make_env

    sys.path.insert(0, str(BENCHMARKS))
    try:
        from falls import obstacles
    finally:
        sys.path.remove(str(BENCHMARKS))
    env = make_env("BipedalWalkerHardcore-v3")
    env.reset(seed=12_000_000)
    found = obstacles(env.unwrapped)
    widths = {kind: {round((x_max - x_min) / TERRAIN_STEP) for k, x_min, x_max in found if k == kind}
              for kind in ("stump", "stairs", "pit")}
    assert widths == {"stump": {1, 2}, "stairs": {4}, "pit": {1}}
    assert sum(k == "pit" for k, _, _ in found) % 2 == 0  # a pit has two walls


def test_learning_trains_a_branched_variant_in_two_parts(tmp_path, monkeypatch):
    """`learning.py run` trains a BRANCHED variant to its branch step, branches that run with
    the changed settings, and keeps only the branch's CSVs; a finished run is not trained again."""
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import learning
    finally:
        sys.path.remove(str(BENCHMARKS))
    monkeypatch.setattr(learning, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(learning, "KEPT", tmp_path / "kept")
    commands, kept_before = [], []

    def fake_train(cmd, **kwargs):  # writes what a finished `td3walker train` leaves behind
        commands.append(cmd)
        kept_before.append(sorted(p.name for p in (tmp_path / "kept").glob("*")))
        run_dir = Path(cmd[cmd.index("--run-dir") + 1] if "--run-dir" in cmd else cmd[cmd.index("--resume") + 1])
        run_dir.mkdir(parents=True, exist_ok=True)
        steps = int(cmd[cmd.index("--steps") + 1])
        (run_dir / "evaluations.csv").write_text(f"env_steps,mean\n{steps},{len(commands)}\n")
        for name in ("episodes.csv", "config.toml", "checkpoint.safetensors", "policy.safetensors"):
            (run_dir / name).write_text(str(cmd))
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(learning.subprocess, "run", fake_train)
    variant = "walker-tau-0.02-then-0.005"
    at, changes = learning.BRANCHED[variant]
    learning.train_one(variant, 3, 2 * at)
    first, branch = commands
    first_dir = tmp_path / "runs" / "first-parts" / f"{variant}-seed3"
    assert first[first.index("--run-dir") + 1] == str(first_dir)
    assert first[first.index("--steps") + 1] == str(at) and first[first.index("--seed") + 1] == "3"
    assert "algorithm.tau=0.02" in first and "algorithm.tau=0.005" not in first
    assert branch[branch.index("--resume") + 1] == str(first_dir)
    assert branch[branch.index("--run-dir") + 1] == str(tmp_path / "runs" / f"{variant}-seed3")
    assert branch[branch.index("--steps") + 1] == str(2 * at)
    assert [branch[i + 1] for i, arg in enumerate(branch) if arg == "--set"] == changes
    assert kept_before == [[], []]  # the first part's CSVs are never kept as the variant's run
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == [f"{variant}-seed3"]
    assert (tmp_path / "kept" / f"{variant}-seed3" / "evaluations.csv").read_text().endswith(f"{2 * at},2\n")
    assert learning.train_one(variant, 3, 2 * at).endswith("kept") and len(commands) == 2


def test_snapshots_plays_each_snapshot_on_the_episodes_of_the_runs_own_evaluations(tmp_path):
    import td3walker
    from td3walker.logs import read_csv

    config = td3walker.TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"},
        "algorithm": {"hidden_width": 16, "learning_starts": 300, "batch_size": 32},
        "training": {"total_steps": 1000, "eval_every": 500, "eval_episodes": 2, "checkpoint_every": 0,
                     "snapshot_every": 250, "seed": 3},
    })
    td3walker.train(config, tmp_path / "run", tensorboard=False)
    script = [sys.executable, str(BENCHMARKS / "snapshots.py"), str(tmp_path / "run"), "--jobs", "1"]
    out = subprocess.run(script + ["--to", "600"], capture_output=True, text=True, check=True).stdout
    rows = {int(row["env_steps"]): row for row in read_csv(tmp_path / "run" / "snapshot-evaluations.csv")}
    assert list(rows) == [256, 500]  # chunks of 64 from 0, cut at the evaluation at 500
    own = {int(row["env_steps"]): row for row in read_csv(tmp_path / "run" / "evaluations.csv")}
    assert rows[500]["mean"] == pytest.approx(own[500]["mean"], rel=1e-5)  # the same policy on the same episodes (CSV: 6 digits)
    assert rows[500]["episodes"] == 2 and rows[256]["run_seconds"] < rows[500]["run_seconds"]
    assert "| run | none | none | - | - | 2 (256-500) |" in out
    # a second call plays only what it has not played yet; Pendulum never reaches 300
    out = subprocess.run(script, capture_output=True, text=True, check=True).stdout
    assert list(int(row["env_steps"]) for row in read_csv(tmp_path / "run" / "snapshot-evaluations.csv")) == \
        [256, 500, 756, 1000]
    assert "median over 1 runs of the sooner of the two: - env steps (0 of 1 under 40k)" in out
    bad = subprocess.run(script[:2] + [str(tmp_path)], capture_output=True, text=True)
    assert bad.returncode == 2 and "config.toml" in bad.stderr

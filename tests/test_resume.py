"""Interrupt a run, resume it, and get exactly the uninterrupted run's state; branch a run."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import td3walker
from td3walker import TD3Config, checkpoint
from td3walker.cli import main
from td3walker.errors import CheckpointError, TD3WalkerError
from td3walker.loop import BRANCH_FIXED
from td3walker.policy import load_policy_file


def config(policy_ema_steps=0, updates_per_step=1.0):
    return TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"},
        "algorithm": {"hidden_width": 32, "learning_starts": 500, "batch_size": 64, "replay_size": 10_000,
                      "updates_per_step": updates_per_step},
        "noise": {"schedule": "exponential", "sigma": 0.3, "sigma_final": 0.05, "decay_rate": 0.9},
        "training": {"total_steps": 5000, "eval_every": 1000, "eval_episodes": 2, "checkpoint_every": 0,
                     "chunk_size": 50, "policy_ema_steps": policy_ema_steps},
    })


def read_checkpoint(run_dir):
    from safetensors.numpy import load_file
    from safetensors import safe_open
    import json

    path = run_dir / checkpoint.CHECKPOINT_NAME
    with safe_open(str(path), framework="numpy") as f:
        loop = json.loads(f.metadata()["td3walker"])["loop"]
    return load_file(str(path)), loop


def assert_same_arrays(run_a, run_b):
    """Both runs' checkpoints hold the same arrays, bit for bit; returns their loop counters."""
    a, loop_a = read_checkpoint(run_a)
    b, loop_b = read_checkpoint(run_b)
    assert sorted(a) == sorted(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    return loop_a, loop_b


def episode_rows(run_dir):
    """episodes.csv without its wall-time column."""
    return [line.rsplit(",", 1)[0] for line in (run_dir / "episodes.csv").read_text().splitlines()]


# policy_ema_steps 400: the moving average of the actor is restored and goes on as in the straight
# run; updates_per_step 1.5: a chunk of 50 env steps owes 75 updates, one of them left to wait
# for the next chunk's group, across the checkpoint
@pytest.mark.slow
@pytest.mark.parametrize("policy_ema_steps, updates_per_step", [(0, 1.0), (400, 1.0), (0, 1.5)])
def test_interrupted_and_resumed_run_equals_uninterrupted(tmp_path, policy_ema_steps, updates_per_step):
    settings = config(policy_ema_steps, updates_per_step)
    straight = td3walker.train(settings, tmp_path / "straight", tensorboard=False)
    assert not straight.interrupted

    config_file = tmp_path / "config.toml"
    config_file.write_text(settings.to_toml())
    run_dir = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "td3walker.cli", "train", "--config", str(config_file),
                             "--run-dir", str(run_dir), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    episodes = run_dir / "episodes.csv"
    deadline = time.time() + 120
    while time.time() < deadline and (not episodes.exists() or len(episodes.read_text().splitlines()) < 6):
        time.sleep(0.05)
    if time.time() >= deadline:
        proc.kill()
        pytest.fail("the run wrote no 5 episodes in 120 s")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    _, loop = read_checkpoint(run_dir)
    assert 500 < loop["env_steps"] < 5000  # stopped while learning

    assert main(["train", "--resume", str(run_dir), "--quiet"]) == 0

    loop_a, loop_b = assert_same_arrays(tmp_path / "straight", run_dir)
    for key in loop_a:
        if key != "wall_seconds":
            assert loop_a[key] == loop_b[key], key
    # the logs were appended, not overwritten: same episodes and evaluations as the straight run
    assert episode_rows(run_dir) == episode_rows(tmp_path / "straight")
    assert [l.split(",")[:3] for l in (run_dir / "evaluations.csv").read_text().splitlines()] == \
        [l.split(",")[:3] for l in (tmp_path / "straight" / "evaluations.csv").read_text().splitlines()]
    saved = [td3walker.load_policy(d / "policy.safetensors").layers for d in (tmp_path / "straight", run_dir)]
    for a, b in zip(*saved):
        np.testing.assert_array_equal(a["w"], b["w"])
    assert ("loop.ema.0.w" in read_checkpoint(run_dir)[0]) == bool(policy_ema_steps)


def test_resume_can_extend_the_budget(tmp_path):
    short = config().override("training.total_steps", 1000).override("training.eval_every", 0)
    td3walker.train(short, tmp_path / "run", tensorboard=False)
    result = td3walker.resume(tmp_path / "run", total_steps=1500, tensorboard=False)
    assert result.env_steps == 1500 and result.updates == 1000
    raw = (tmp_path / "run" / "episodes.csv").read_bytes()  # the rows kept from before end as the new ones do
    assert raw.count(b"\n") > 2 and raw.count(b"\r\n") == raw.count(b"\n")


def test_each_start_of_a_run_records_the_machine_it_trains_on(tmp_path):
    """hosts.csv: a row when the run starts and one when it resumes, from the env step it resumed at."""
    import os
    import platform

    from td3walker.hosts import describe, read_hosts, vector_units

    short = config().override("training.total_steps", 1000).override("training.eval_every", 0)
    td3walker.train(short, tmp_path / "run", tensorboard=False)
    td3walker.resume(tmp_path / "run", total_steps=1500, tensorboard=False)
    rows = read_hosts(tmp_path / "run")
    assert [row["env_steps"] for row in rows] == ["0", "1000"]
    assert all(row["cores"] == str(os.cpu_count()) and row["python"] == platform.python_version()
               and row["device"] == "cpu" and row["jax"] != "-" for row in rows)
    assert rows[0]["started"] <= rows[1]["started"]
    assert describe(rows[0]).startswith(f"{os.cpu_count()} cores (") and "no GPU" in describe(rows[0])
    assert rows[0]["vector_units"] == vector_units() and (rows[0]["vector_units"] in describe(rows[0])
                                                          or rows[0]["vector_units"] == "-")


def test_the_vector_units_are_read_from_the_cpus_flags_and_old_hosts_files_still_read(tmp_path):
    from td3walker.hosts import describe, read_hosts, vector_units

    x86 = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx avx2 fma\n"
    assert vector_units(x86) == "avx2"
    assert vector_units(x86.replace("fma", "avx512f avx512bw")) == "avx512f"
    assert vector_units("processor\t: 0\nFeatures\t: fp asimd evtstrm aes\n") == "asimd"  # aarch64
    assert vector_units("processor\t: 0\n") == "-"
    (tmp_path / "hosts.csv").write_text("started,env_steps,cores,cpu,device,python,jax,td3walker\n"
                                        "2026-12-01T10:00:00+00:00,0,2,Some CPU,cpu,3.11.7,0.4.1,0.1.0\n")
    rows = read_hosts(tmp_path)  # written before the column was kept
    assert describe(rows[0]) == "2 cores (Some CPU), no GPU, Python 3.11.7"
    assert describe({**rows[0], "vector_units": "avx2"}) == "2 cores (Some CPU, avx2), no GPU, Python 3.11.7"


def test_a_hosts_file_it_cannot_read_is_left_as_it_is_and_the_run_resumes_with_one_warning(tmp_path):
    short = config().override("training.total_steps", 1000).override("training.eval_every", 0)
    td3walker.train(short, tmp_path / "run", tensorboard=False)
    broken = b"started,env_steps\n\x00\xff garbage\n"
    (tmp_path / "run" / "hosts.csv").write_bytes(broken)
    with pytest.warns(UserWarning, match=r"hosts\.csv: not a readable hosts file .*; this machine is not added") as caught:
        assert main(["train", "--resume", str(tmp_path / "run"), "--steps", "1500", "--quiet"]) == 0
    assert len([w for w in caught if "hosts.csv" in str(w.message)]) == 1
    assert (tmp_path / "run" / "hosts.csv").read_bytes() == broken
    assert td3walker.load_policy(tmp_path / "run" / "policy.safetensors").metadata["steps_trained"] == 1500


def test_resume_bad_input(tmp_path, capsys):
    with pytest.raises(CheckpointError, match="not a run directory"):
        td3walker.resume(tmp_path)
    short = config().override("training.total_steps", 600).override("training.eval_every", 0)
    td3walker.train(short, tmp_path / "run", tensorboard=False)
    ckpt = tmp_path / "run" / checkpoint.CHECKPOINT_NAME
    good = ckpt.read_bytes()
    ckpt.write_bytes(good[: len(good) // 3])
    assert main(["train", "--resume", str(tmp_path / "run")]) == 2
    assert "corrupt or truncated checkpoint" in capsys.readouterr().err
    settings = (tmp_path / "run" / "config.toml").read_text()
    assert main(["train", "--resume", str(tmp_path / "run"), "--steps", "900"]) == 2
    assert "corrupt or truncated checkpoint" in capsys.readouterr().err
    assert (tmp_path / "run" / "config.toml").read_text() == settings  # the budget is raised only once it loads
    assert main(["train", "--resume", str(tmp_path / "run"), "--seed", "3"]) == 2
    assert "drop --seed" in capsys.readouterr().err
    ckpt.write_bytes(good)
    evaluations = (tmp_path / "run" / "evaluations.csv").read_text()
    assert main(["train", "--resume", str(tmp_path / "run")]) == 2  # finished: nothing to add to it
    assert "has already trained its 600 env steps: raise its budget with --steps" in capsys.readouterr().err
    assert (tmp_path / "run" / "evaluations.csv").read_text() == evaluations


def test_a_run_directory_being_trained_cannot_be_resumed_by_a_second_process(tmp_path, capsys):
    from td3walker.rundir import LOCK_NAME, lock_run_dir

    short = config().override("training.total_steps", 600).override("training.eval_every", 0)
    td3walker.train(short, tmp_path / "run", tensorboard=False)  # and lets go of the lock when it ends
    episodes = (tmp_path / "run" / "episodes.csv").read_text()
    with lock_run_dir(tmp_path / "run"):  # another open file, as another process would hold it
        assert main(["train", "--resume", str(tmp_path / "run"), "--steps", "900"]) == 2
        assert f"{tmp_path / 'run'} is being trained by another process (pid " in capsys.readouterr().err
    assert (tmp_path / "run" / "episodes.csv").read_text() == episodes
    assert td3walker.resume(tmp_path / "run", total_steps=900, tensorboard=False).env_steps == 900
    assert (tmp_path / "run" / LOCK_NAME).is_file()


def test_a_new_run_refuses_a_directory_that_is_not_empty(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "episodes.csv").write_text("episode,env_steps\n1,200\n")  # a run killed before its checkpoint
    assert main(["train", "--run-dir", str(tmp_path / "run"), "--steps", "100"]) == 2
    assert "is not empty (it holds episodes.csv)" in capsys.readouterr().err
    assert (tmp_path / "run" / "episodes.csv").read_text() == "episode,env_steps\n1,200\n"
    (tmp_path / "empty").mkdir()
    short = config().override("training.total_steps", 600).override("training.eval_every", 0)
    assert td3walker.train(short, tmp_path / "empty", tensorboard=False).env_steps == 600


def test_a_second_ctrl_c_while_the_run_is_written_does_not_cut_it_short(tmp_path, monkeypatch, capsys):
    import os

    save = checkpoint.save

    def interrupted_save(*args, **kwargs):  # the user presses Ctrl-C as the final checkpoint starts
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)
        return save(*args, **kwargs)

    monkeypatch.setattr(checkpoint, "save", interrupted_save)
    short = config().override("training.total_steps", 600).override("training.eval_every", 0)
    result = td3walker.train(short, tmp_path / "run", tensorboard=False)
    assert result.env_steps == 600
    assert "saving the run" in capsys.readouterr().out
    assert checkpoint.read_loop_state(tmp_path / "run" / checkpoint.CHECKPOINT_NAME)["env_steps"] == 600
    assert load_policy_file(tmp_path / "run" / "policy.safetensors").metadata["steps_trained"] == 600


def test_a_crash_inside_a_chunk_saves_the_run_as_the_chunk_began_and_it_resumes_exactly(tmp_path, monkeypatch):
    import gymnasium as gym

    from td3walker import collect as collect_module

    td3walker.train(config(), tmp_path / "straight", tensorboard=False)

    class CrashAt(gym.Wrapper):  # the physics engine fails at env step 1234 (chunks are 50 steps)
        steps = 0

        def step(self, action):
            CrashAt.steps += 1
            if CrashAt.steps == 1234:
                raise RuntimeError("boom")
            return self.env.step(action)

    make_env = collect_module.make_env
    monkeypatch.setattr(collect_module, "make_env", lambda *args, **kwargs: CrashAt(make_env(*args, **kwargs)))
    run_dir = tmp_path / "crashed"
    with pytest.raises(RuntimeError, match="boom"):
        td3walker.train(config(), run_dir, tensorboard=False)
    _, loop = read_checkpoint(run_dir)
    assert loop["env_steps"] == 1200  # where the chunk in hand began
    monkeypatch.undo()

    assert td3walker.resume(run_dir, tensorboard=False).env_steps == 5000
    loop_a, loop_b = assert_same_arrays(tmp_path / "straight", run_dir)
    assert {k: v for k, v in loop_a.items() if k != "wall_seconds"} == \
        {k: v for k, v in loop_b.items() if k != "wall_seconds"}
    assert episode_rows(run_dir) == episode_rows(tmp_path / "straight")
    # the evaluation in flight at the crash (step 1000) was waited for, and counts for the best
    assert [l.rsplit(",", 1)[0] for l in (run_dir / "evaluations.csv").read_text().splitlines()] == \
        [l.rsplit(",", 1)[0] for l in (tmp_path / "straight" / "evaluations.csv").read_text().splitlines()]
    for name in ("best.safetensors", "policy.safetensors"):
        assert load_policy_file(run_dir / name).metadata == load_policy_file(tmp_path / "straight" / name).metadata


@pytest.mark.parametrize("first, second", [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGTERM)])
def test_a_second_signal_skips_the_evaluation_being_waited_for_and_the_run_is_saved_first(
        tmp_path, monkeypatch, capsys, first, second):
    import os
    import threading

    from td3walker import evaluator as evaluator_module, signals

    handled, release = threading.Event(), threading.Event()
    handle = signals.StopFlag._handle

    def noted(self, signum, frame):
        handle(self, signum, frame)
        handled.set()

    seen = {}

    def slow_evaluation(*args, **kwargs):  # in the eval thread: the user signals twice while it runs
        os.kill(os.getpid(), first)
        assert handled.wait(60)
        deadline = time.time() + 60  # the loop stops at the end of its chunk and saves before it waits
        while not (tmp_path / "run" / checkpoint.CHECKPOINT_NAME).exists() and time.time() < deadline:
            time.sleep(0.05)
        seen["saved before the wait"] = (tmp_path / "run" / checkpoint.CHECKPOINT_NAME).exists()
        os.kill(os.getpid(), second)
        release.wait(120)
        raise RuntimeError("this evaluation was skipped: nobody reads it")

    monkeypatch.setattr(signals.StopFlag, "_handle", noted)
    monkeypatch.setattr(evaluator_module, "run_episodes", slow_evaluation)
    try:
        result = td3walker.train(config(), tmp_path / "run", tensorboard=False)
        assert not release.is_set()  # train returned while the evaluation still ran
    finally:
        release.set()
    assert seen == {"saved before the wait": True}
    assert result.interrupted and 1000 <= result.env_steps < 5000
    out = capsys.readouterr().out
    assert "waiting for the evaluation at step 1000" in out and "skipped the evaluation at step 1000" in out
    assert not (tmp_path / "run" / "eval-policies").exists()
    monkeypatch.undo()
    _, loop = read_checkpoint(tmp_path / "run")
    assert loop["env_steps"] == result.env_steps
    assert td3walker.resume(tmp_path / "run", tensorboard=False).env_steps == 5000


@pytest.mark.slow
def test_branch_with_no_change_continues_like_the_straight_run(tmp_path):
    straight = config().override("training.total_steps", 3000)
    td3walker.train(straight, tmp_path / "straight", tensorboard=False)
    td3walker.train(config().override("training.total_steps", 2000), tmp_path / "source", tensorboard=False)
    td3walker.branch(tmp_path / "source", tmp_path / "branch", {"training.total_steps": 3000}, tensorboard=False)
    loop_a, loop_b = assert_same_arrays(tmp_path / "straight", tmp_path / "branch")
    assert {k: v for k, v in loop_a.items() if k != "wall_seconds"} == \
        {k: v for k, v in loop_b.items() if k != "wall_seconds"}


def test_a_branch_can_let_the_learning_rates_fall_and_a_fall_to_zero_stops_learning(tmp_path):
    source = tmp_path / "source"
    td3walker.train(config().override("training.total_steps", 2000), source, tensorboard=False)
    stopped = {"algorithm.lr_decay_from": 1000, "algorithm.lr_decay_steps": 1, "algorithm.lr_final_fraction": 0.0,
               "training.total_steps": 3000}  # past its fall at the branch point: rates of 0
    td3walker.branch(source, tmp_path / "stopped", stopped, tensorboard=False)
    falling = dict(stopped, **{"algorithm.lr_decay_from": 2500, "algorithm.lr_decay_steps": 1000})
    td3walker.branch(source, tmp_path / "falling", falling, tensorboard=False)
    before, _ = read_checkpoint(source)
    after, loop = read_checkpoint(tmp_path / "stopped")
    falls, _ = read_checkpoint(tmp_path / "falling")
    assert loop["env_steps"] == 3000 and after["learner.updates"] > before["learner.updates"]
    for name in before:
        if name.startswith(("learner.actor[", "learner.critic[")):
            np.testing.assert_array_equal(after[name], before[name], err_msg=name)  # updated, never moved
            assert not np.array_equal(falls[name], before[name]), name  # a rate above 0 up to 3000: it learns
    assert not np.array_equal(after["learner.actor_target[0]['w']"], before["learner.actor_target[0]['w']"])


def test_a_branch_that_grows_an_unfilled_replay_buffer_is_the_run_trained_with_the_larger_one(tmp_path):
    td3walker.train(config().override("training.total_steps", 2000), tmp_path / "source", tensorboard=False)
    td3walker.branch(tmp_path / "source", tmp_path / "grown",
                     {"algorithm.replay_size": 20_000, "training.total_steps": 3000}, tensorboard=False)
    larger = config().override("algorithm.replay_size", 20_000).override("training.total_steps", 3000)
    td3walker.train(larger, tmp_path / "straight", tensorboard=False)
    loop_a, loop_b = assert_same_arrays(tmp_path / "grown", tmp_path / "straight")
    assert loop_a["env_steps"] == loop_b["env_steps"] == 3000


def test_a_branch_that_grows_a_full_replay_buffer_keeps_every_transition_oldest_first(tmp_path):
    # 650 env steps through a ring of 300: it holds steps 350-649, the oldest at its write position 50
    source = config().override("algorithm.replay_size", 300).override("algorithm.learning_starts", 100) \
        .override("training.total_steps", 650).override("training.eval_every", 0)
    td3walker.train(source, tmp_path / "source", tensorboard=False)
    ring, _ = read_checkpoint(tmp_path / "source")
    assert int(ring["replay.size"]) == 300 and int(ring["replay.position"]) == 50
    td3walker.branch(tmp_path / "source", tmp_path / "grown",
                     {"algorithm.replay_size": 1000, "training.total_steps": 800}, tensorboard=False)
    grown, _ = read_checkpoint(tmp_path / "grown")
    assert int(grown["replay.size"]) == 450 and int(grown["replay.position"]) == 450
    obs, next_obs = grown["replay.obs"], grown["replay.next_obs"]
    assert sorted(map(tuple, obs[:300])) == sorted(map(tuple, ring["replay.obs"]))  # the ring's 300, then 150 new
    # one trajectory in order: each transition starts where the one before it ended, except where
    # Pendulum's 200-step episodes begin (env steps 400 and 600: rows 50 and 250)
    breaks = [k for k in range(449) if not np.array_equal(next_obs[k], obs[k + 1])]
    assert breaks == [49, 249]


@pytest.mark.slow
def test_resume_rebuilds_an_unfinished_bipedal_walker_episode_exactly(tmp_path):
    # the Box2D world of a resumed run is new; the straight run's has played the episodes before
    walker = config().override("env.id", "BipedalWalker-v3").override("training.eval_every", 0)
    td3walker.train(walker.override("training.total_steps", 2500), tmp_path / "straight", tensorboard=False)
    td3walker.train(walker.override("training.total_steps", 1500), tmp_path / "source", tensorboard=False)
    _, loop = read_checkpoint(tmp_path / "source")
    assert loop["episodes"] >= 3 and loop["ep_length"] > 0  # played episodes before, stopped inside one
    td3walker.resume(tmp_path / "source", total_steps=2500, tensorboard=False)
    assert episode_rows(tmp_path / "source") == episode_rows(tmp_path / "straight")
    assert_same_arrays(tmp_path / "straight", tmp_path / "source")


@pytest.mark.slow
def test_branch_changes_settings_in_a_new_directory_and_leaves_the_source(tmp_path):
    source = tmp_path / "source"
    td3walker.train(config().override("training.total_steps", 2000), source, tensorboard=False)
    # a policy evaluated after the checkpoint (as a killed run leaves): not carried into the branch
    stale = source / "eval-policies" / "step-2001.safetensors"
    stale.write_bytes((source / "eval-policies" / "step-2000.safetensors").read_bytes())
    load_policy_file(stale).save(source / "best.safetensors", steps_trained=2001, eval_score=1e9)
    (source / "tb").mkdir()
    (source / "tb" / "events.out.tfevents.0").write_bytes(b"source's own")
    before = {p.relative_to(source): p.read_bytes() for p in source.rglob("*") if p.is_file()}

    args = ["train", "--resume", str(source), "--run-dir", str(tmp_path / "slow"), "--quiet",
            "--set", "algorithm.actor_lr=1e-5", "--set", "noise.sigma_final=0.01", "--steps", "3000"]
    assert main(args) == 0
    assert main(["train", "--resume", str(source), "--run-dir", str(tmp_path / "same"), "--quiet",
                 "--steps", "3000"]) == 0

    assert {p.relative_to(source): p.read_bytes() for p in source.rglob("*") if p.is_file()} == before
    slow = tmp_path / "slow"
    branched = TD3Config.from_toml(slow / "config.toml")
    assert branched.algorithm.actor_lr == 1e-5 and branched.noise.sigma_final == 0.01
    assert branched.training.total_steps == 3000
    record = json.loads((slow / "branch.json").read_text())
    assert record["env_steps"] == 2000 and record["source"] == str(source.resolve())
    assert record["changed"] == {"algorithm.actor_lr": [1e-3, 1e-5], "noise.sigma_final": [0.05, 0.01],
                                 "training.total_steps": [2000, 3000]}
    # the logs go on from the source's: its 2000 steps, then the branch's own
    source_rows = (source / "episodes.csv").read_text().splitlines()
    slow_rows = (slow / "episodes.csv").read_text().splitlines()
    assert slow_rows[:len(source_rows)] == source_rows and len(slow_rows) > len(source_rows)
    assert not (slow / "eval-policies" / "step-2001.safetensors").exists()
    assert (slow / "eval-policies" / "step-3000.safetensors").exists()
    assert load_policy_file(slow / "best.safetensors").metadata["eval_score"] < 1e9  # the best the checkpoint knew
    assert "events.out.tfevents.0" not in [p.name for p in (slow / "tb").iterdir()]
    # the slower actor took effect: its weights moved less than the unchanged branch's did
    src, _ = read_checkpoint(source)
    same, _ = read_checkpoint(tmp_path / "same")
    slow_ckpt, _ = read_checkpoint(slow)
    w = "learner.actor[0]['w']"
    assert np.abs(slow_ckpt[w] - src[w]).mean() < 0.1 * np.abs(same[w] - src[w]).mean()

    # a branch of a branch keeps the chain
    td3walker.branch(slow, tmp_path / "slower", {"training.total_steps": 3500}, tensorboard=False)
    record = json.loads((tmp_path / "slower" / "branch.json").read_text())
    assert record["env_steps"] == 3000 and record["source_branch"]["changed"]["algorithm.actor_lr"] == [1e-3, 1e-5]


def test_branch_bad_input(tmp_path, capsys):
    source = tmp_path / "source"
    td3walker.train(config().override("training.total_steps", 600).override("training.eval_every", 0), source,
                    tensorboard=False)
    changed = {"env.id": "MountainCarContinuous-v0", "algorithm.hidden_width": 64, "algorithm.hidden_depth": 3,
               "algorithm.learning_starts": 100, "algorithm.updates_per_step": 2.0,
               "training.seed": 5, "algorithm.critic_layer_norm": True,
               "algorithm.actor_layer_norm": True}
    assert sorted(changed) == sorted(BRANCH_FIXED)
    for key, value in changed.items():
        with pytest.raises(TD3WalkerError, match=f"cannot change {key} "):
            td3walker.branch(source, tmp_path / "b", {key: value, "training.total_steps": 1000})
    with pytest.raises(TD3WalkerError, match="cannot change algorithm.replay_size to less than 10000 .it can only grow"):
        td3walker.branch(source, tmp_path / "b", {"algorithm.replay_size": 9_999, "training.total_steps": 1000})
    with pytest.raises(TD3WalkerError, match="nothing to train: training.total_steps 600"):
        td3walker.branch(source, tmp_path / "b", {"algorithm.tau": 0.01})
    with pytest.raises(TD3WalkerError, match="or inside it"):
        td3walker.branch(source, source / "b", {"training.total_steps": 1000})
    with pytest.raises(TD3WalkerError, match="or inside it"):
        td3walker.branch(source, source, {"training.total_steps": 1000})
    (tmp_path / "file").write_text("")
    with pytest.raises(TD3WalkerError, match="not an empty directory"):
        td3walker.branch(source, tmp_path / "file", {"training.total_steps": 1000})
    assert not (tmp_path / "b").exists() and not (source / "b").exists()
    with pytest.raises(CheckpointError, match="not a run directory"):
        td3walker.branch(tmp_path / "nothing", tmp_path / "b")
    assert main(["train", "--resume", str(source), "--run-dir", str(tmp_path / "b"), "--seed", "3",
                 "--preset", "walker"]) == 2
    assert "drop --preset, --seed" in capsys.readouterr().err
    assert main(["train", "--resume", str(source), "--steps", "600"]) == 2
    assert "--steps 600 is not above the 600 env steps" in capsys.readouterr().err
    assert main(["train", "--resume", str(source), "--run-dir", str(tmp_path / "b"), "--set", "algorithm.tau=2"]) == 2
    assert "algorithm.tau" in capsys.readouterr().err
    assert main(["train", "--resume", str(source), "--set", "algorithm.tau=0.01"]) == 2
    assert "--run-dir NEW_DIR" in capsys.readouterr().err


def test_a_time_limit_ends_the_run_as_its_budget_would_and_a_branch_raises_it(tmp_path, capsys):
    from td3walker.sweep import check_kept
    from td3walker.sweep_file import SweepRun

    timed = config().override("training.total_steps", 10_000_000).override("training.time_limit", 2)
    result = td3walker.train(timed, tmp_path / "run", tensorboard=False)
    assert result.timed_out and not result.interrupted
    assert 0 < result.env_steps < 10_000_000 and result.wall_seconds >= 2
    _, loop = read_checkpoint(tmp_path / "run")
    assert loop["env_steps"] == result.env_steps and loop["wall_seconds"] >= 2
    last_eval = (tmp_path / "run" / "evaluations.csv").read_text().splitlines()[-1]
    assert last_eval.split(",")[0] == str(result.env_steps)  # a final evaluation, as at the end of a budget
    assert td3walker.load_policy(tmp_path / "run" / "policy.safetensors").metadata["steps_trained"] == result.env_steps
    assert check_kept(SweepRun("v", 0, timed), tmp_path / "run") == "done"  # a sweep keeps it as it is

    with pytest.raises(TD3WalkerError, match=r"has trained for its time limit \(training.time_limit = 2 s"):
        td3walker.resume(tmp_path / "run")
    assert main(["train", "--resume", str(tmp_path / "run"), "--steps", "20000000"]) == 2
    assert "--run-dir NEW_DIR --time-limit DURATION" in capsys.readouterr().err
    capsys.readouterr()
    assert main(["train", "--resume", str(tmp_path / "run"), "--run-dir", str(tmp_path / "longer"),
                 "--time-limit", "4s", "--quiet"]) == 0
    assert "finished at its time limit" in capsys.readouterr().out
    _, longer = read_checkpoint(tmp_path / "longer")
    assert longer["env_steps"] > result.env_steps and longer["wall_seconds"] >= 4


def test_a_time_limit_that_is_not_a_duration_is_refused_in_one_line(tmp_path, capsys):
    for text in ("0", "-5m", "2 hours", "inf"):
        with pytest.raises(SystemExit) as stop:
            main(["train", f"--time-limit={text}", "--run-dir", str(tmp_path / "run")])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"expected a duration of at least 1 s, such as 7200, 90m or 2h, got '{text}'" in err
    assert main(["train", "--set", "training.time_limit=-1", "--run-dir", str(tmp_path / "run")]) == 2
    assert "training.time_limit" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()

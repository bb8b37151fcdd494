"""Real faults: a full disk, a read-only disk, a stop signal during an evaluation wait, hostile
policy files, writes cut short, a corrupt newest checkpoint, dead-end run directories, and a
loose compile cache. The disk faults need a tmpfs, so root (CI runs as root)."""

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest

import td3walker
from td3walker import checkpoint
from td3walker.cli import main
from td3walker.errors import PolicyFileError

from test_policy import random_policy
from test_resume import assert_same_arrays, config

ROOT_ONLY = pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs needs root")


@contextmanager
def tmpfs(path, size="3m", read_only=False):
    path.mkdir(parents=True, exist_ok=True)
    options = f"size={size}" + (",ro" if read_only else "")
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], check=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def cli(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "td3walker.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def wait_for(condition, seconds=120):
    deadline = time.time() + seconds
    while time.time() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.slow
@ROOT_ONLY
def test_a_disk_that_fills_mid_run_stops_it_with_one_line_and_keeps_the_last_checkpoint(tmp_path):
    settings = config().override("training.checkpoint_every", 1000).override("training.total_steps", 50_000)
    (tmp_path / "config.toml").write_text(settings.to_toml())
    with tmpfs(tmp_path / "disk") as disk:
        run = disk / "run"
        proc = cli("train", "--config", str(tmp_path / "config.toml"), "--run-dir", str(run), "--quiet")
        assert wait_for(lambda: (run / checkpoint.CHECKPOINT_NAME).exists())
        subprocess.run(["dd", "if=/dev/zero", f"of={disk / 'filler'}", "bs=64k"], capture_output=True)
        out, err = proc.communicate(timeout=120)  # it hung forever in tensorboardX's queue before
        assert proc.returncode == 2, (out, err)
        assert "No space left on device" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
        saved = checkpoint.read_loop_state(checkpoint.usable(run / checkpoint.CHECKPOINT_NAME))
        assert saved["env_steps"] >= 1000 and saved["env_steps"] % 1000 == 0
        # on the still-full disk a resume fails at once instead of training to the next checkpoint
        logged = (run / "episodes.csv").read_bytes()
        again = cli("train", "--resume", str(run), "--quiet")
        out, err = again.communicate(timeout=120)
        assert again.returncode == 2 and "MiB free on its disk" in err and len(err.strip().splitlines()) == 1
        assert (run / "episodes.csv").read_bytes() == logged  # not one env step taken
        assert checkpoint.read_loop_state(checkpoint.usable(run / checkpoint.CHECKPOINT_NAME)) == saved
        (disk / "filler").unlink()
        assert td3walker.resume(run, total_steps=saved["env_steps"] + 1000, tensorboard=False).env_steps == \
            saved["env_steps"] + 1000
        assert not [p for p in run.rglob(".*") if "tmp" in p.name]  # no orphan left


@ROOT_ONLY
def test_writing_a_policy_to_a_read_only_disk_is_one_line(tmp_path, capsys):
    from test_policy import write_run_policies

    write_run_policies(tmp_path / "run", np.random.default_rng(0), (1000, 2000))
    with tmpfs(tmp_path / "ro", read_only=True) as ro:
        assert main(["average", str(tmp_path / "run"), "--out", str(ro / "a.safetensors")]) == 2
        err = capsys.readouterr().err
        assert "Read-only file system" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_stop_signal_while_a_checkpoint_waits_for_an_evaluation_writes_it_within_seconds(tmp_path):
    """A container's stop: SIGTERM, then SIGKILL 10 s later. The periodic checkpoint at 1000 env
    steps waits for the evaluation started there (2,000 Pendulum episodes: a minute or more)."""
    settings = config().override("training.checkpoint_every", 1000).override("training.eval_episodes", 2000)
    (tmp_path / "config.toml").write_text(settings.to_toml())
    run = tmp_path / "run"
    proc = cli("train", "--config", str(tmp_path / "config.toml"), "--run-dir", str(run), "--quiet")
    episodes = run / "episodes.csv"
    assert wait_for(lambda: episodes.exists() and "\n5,1000," in episodes.read_text())  # episode 5 ends at 1000
    time.sleep(1.0)  # the chunk is done; the checkpoint is waiting for the evaluation
    assert not (run / checkpoint.CHECKPOINT_NAME).exists()
    proc.send_signal(signal.SIGTERM)
    sent = time.time()
    assert wait_for(lambda: (run / checkpoint.CHECKPOINT_NAME).exists(), seconds=10)  # before the SIGKILL
    time.sleep(max(0.0, 10 - (time.time() - sent)))
    proc.kill()  # what docker stop does next
    proc.communicate(timeout=60)
    assert checkpoint.read_loop_state(run / checkpoint.CHECKPOINT_NAME)["env_steps"] == 1000
    branch = td3walker.branch(run, tmp_path / "on", {"training.eval_episodes": 2, "training.total_steps": 1500},
                              tensorboard=False)
    assert branch.env_steps == 1500  # it goes on from there


@pytest.mark.parametrize("env_id, message", [
    ("this:Nothing", "names a module to import"),
    ("a:b:c", "names a module to import"),
])
def test_an_env_id_from_a_policy_file_never_imports_code(tmp_path, capfd, env_id, message):
    path = random_policy(np.random.default_rng(1)).save(tmp_path / "p.safetensors", env_id=env_id)
    for argv in (["evaluate", str(path)], ["demo", "--policy", str(path), "--out", str(tmp_path / "d.mp4")]):
        assert main(argv) == 2
        out, err = capfd.readouterr()
        assert message in err and len(err.strip().splitlines()) == 1
        assert "Beautiful is better than ugly" not in out  # `import this` did not run


def test_a_malformed_env_id_is_one_line_everywhere(tmp_path, capsys):
    for argv in (["evaluate", "BipedalWalker-v3", "--env", "a:b:c"], ["train", "--set", "env.id=a:b:c",
                                                                      "--run-dir", str(tmp_path / "r")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "unknown or unusable env id 'a:b:c'" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("corruption, message", [
    ("nan weight", "layer 0 has a weight that is NaN or infinite"),
    ("inf bias", "layer 2 has a weight that is NaN or infinite"),
    ("low above high", "its action bounds are not finite, or low > high"),
])
def test_a_policy_with_non_finite_weights_or_bounds_is_a_corrupt_file(tmp_path, capsys, corruption, message):
    policy = random_policy(np.random.default_rng(2))
    if corruption == "nan weight":
        policy.layers[0]["w"][3, 1] = np.nan
    elif corruption == "inf bias":
        policy.layers[2]["b"][0] = np.inf
    else:
        policy = td3walker.Policy(policy.layers, policy.action_high, policy.action_low, policy.metadata)
    path = policy.save(tmp_path / "bad.safetensors", env_id="BipedalWalker-v3")
    with pytest.raises(PolicyFileError, match=message):
        td3walker.load_policy(path)
    assert main(["evaluate", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_evaluation_never_passes_a_non_finite_action_to_the_env():
    policy = random_policy(np.random.default_rng(3))
    policy.layers[0]["w"][0, 0] = np.nan  # in memory: no file check on the way
    with pytest.raises(PolicyFileError, match="non-finite action in episode 0"):
        td3walker.evaluate(policy, "BipedalWalker-v3", episodes=1)


def test_temporaries_left_by_a_killed_write_are_removed_on_resume_and_never_branched(tmp_path):
    short = config().override("training.total_steps", 1000).override("training.eval_every", 500)
    td3walker.train(short, tmp_path / "run", tensorboard=False)
    orphans = [tmp_path / "run" / ".checkpoint.safetensors.tmp-4242", tmp_path / "run" / ".tmpAb12Cd",
               tmp_path / "run" / "eval-policies" / ".step-500.safetensors.tmp-77"]
    for orphan in orphans:
        orphan.write_bytes(b"x" * 1000)
    td3walker.branch(tmp_path / "run", tmp_path / "branch", {"training.total_steps": 1500}, tensorboard=False)
    assert not [p for p in (tmp_path / "branch").rglob(".*") if "tmp" in p.name]
    td3walker.resume(tmp_path / "run", total_steps=1500, tensorboard=False)
    assert not any(orphan.exists() for orphan in orphans)
    assert not [p for p in (tmp_path / "run").rglob("*") if "tmp" in p.name]


def test_a_corrupt_newest_checkpoint_falls_back_to_the_one_before_and_the_run_ends_the_same(tmp_path, capsys):
    settings = config().override("training.checkpoint_every", 1000).override("training.total_steps", 3000)
    td3walker.train(settings, tmp_path / "straight", tensorboard=False)
    td3walker.train(settings.override("training.total_steps", 2500), tmp_path / "run", tensorboard=False)
    previous = tmp_path / "run" / checkpoint.PREVIOUS_NAME
    assert checkpoint.read_loop_state(previous)["env_steps"] == 2000  # kept beside the newest (2500)
    (tmp_path / "run" / checkpoint.CHECKPOINT_NAME).write_bytes(b"")  # a power loss before the data reached disk
    assert td3walker.resume(tmp_path / "run", total_steps=3000, tensorboard=False).env_steps == 3000
    assert "using the checkpoint before it" in capsys.readouterr().err
    assert_same_arrays(tmp_path / "straight", tmp_path / "run")


def test_a_run_stopped_before_its_first_checkpoint_says_what_to_do_and_restarts(tmp_path, capsys):
    from td3walker.rundir import lock_run_dir

    run = tmp_path / "run"
    short = config().override("training.total_steps", 600).override("training.eval_every", 0)
    td3walker.train(short, run, tensorboard=False)
    (run / checkpoint.CHECKPOINT_NAME).unlink()
    (run / checkpoint.PREVIOUS_NAME).unlink(missing_ok=True)
    (run / "policy.safetensors").unlink()  # as a run killed before its first checkpoint leaves it
    assert main(["train", "--resume", str(run)]) == 2
    assert f"--restart {run}" in capsys.readouterr().err
    with lock_run_dir(run):  # while another process trains there: "being trained", not "no checkpoint"
        assert main(["train", "--resume", str(run)]) == 2
        assert "is being trained by another process" in capsys.readouterr().err
    assert main(["train", "--restart", str(run), "--quiet"]) == 0
    assert checkpoint.read_loop_state(run / checkpoint.CHECKPOINT_NAME)["env_steps"] == 600
    assert len((run / "episodes.csv").read_text().splitlines()) == 1 + 3  # the old rows went
    assert main(["train", "--restart", str(run)]) == 2
    assert "has a checkpoint: continue it with --resume" in capsys.readouterr().err


@pytest.mark.slow
def test_the_compile_cache_needs_a_home_and_refuses_a_directory_others_can_write(tmp_path):
    from pathlib import Path

    from test_compile_cache import programs, probe

    had_root_cache = Path("/.cache/td3walker").exists()
    hits, stderr = probe(HOME="", XDG_CACHE_HOME="")
    assert hits == 0 and "the compile cache: no home directory" in stderr
    assert "TD3WALKER_COMPILE_CACHE=:" not in stderr and "TD3WALKER_COMPILE_CACHE:" not in stderr  # not set: not the cause
    assert had_root_cache or not Path("/.cache/td3walker").exists()
    loose = tmp_path / "loose"
    loose.mkdir()
    loose.chmod(0o777)
    hits, stderr = probe(TD3WALKER_COMPILE_CACHE=str(loose))
    assert f"TD3WALKER_COMPILE_CACHE={loose}: not using {loose}, since {loose} is writable by every user" in stderr
    assert hits == 0 and not programs(loose)  # computed without a cache

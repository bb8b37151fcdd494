"""The compile cache: a second run loads the learner JAX compiled for the first, and learns the same."""

import pytest
import os
import subprocess
import sys

from safetensors.numpy import load_file

TRAIN = """
import sys
import jax.monitoring
hits = []
jax.monitoring.register_event_listener(
    lambda event, **_: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)
import td3walker
config = td3walker.TD3Config.from_dict({
    "env": {"id": "Pendulum-v1"},
    "algorithm": {"hidden_width": 16, "learning_starts": 300, "batch_size": 32},
    "training": {"total_steps": 700, "eval_every": 0, "checkpoint_every": 0},
})
td3walker.train(config, sys.argv[1], tensorboard=False)
print(len(hits))
"""


def train(run_dir, **env):
    environment = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "TD3WALKER_COMPILE_CACHE")}
    environment.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **env)  # cache even quick compiles
    out = subprocess.run([sys.executable, "-c", TRAIN, str(run_dir)], capture_output=True, text=True,
                         env=environment)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1]), out.stderr


def learner_programs(cache):
    return [name for name in os.listdir(cache) if name.startswith("jit_learn") and name.endswith("-cache")]


@pytest.mark.slow
def test_a_second_run_loads_the_compiled_learner_and_trains_bit_for_bit_the_same(tmp_path):
    cache = tmp_path / "cache"
    hits, _ = train(tmp_path / "first", TD3WALKER_COMPILE_CACHE=str(cache))
    assert hits == 0 and len(learner_programs(cache)) == 1
    assert oct(cache.stat().st_mode & 0o777) == "0o700"  # JAX runs what is in it: the user's alone
    hits, _ = train(tmp_path / "second", TD3WALKER_COMPILE_CACHE=str(cache))
    assert hits >= 1 and len(learner_programs(cache)) == 1  # loaded, not compiled again
    assert (tmp_path / "first" / "policy.safetensors").read_bytes() == (tmp_path / "second" / "policy.safetensors").read_bytes()
    # the checkpoint's metadata holds the wall clock; its arrays (learner, optimiser, buffer) must match
    first, second = (load_file(tmp_path / run / "checkpoint.safetensors") for run in ("first", "second"))
    assert first.keys() == second.keys() and all((first[k] == second[k]).all() for k in first)


@pytest.mark.slow
def test_off_keeps_no_cache_and_a_directory_that_cannot_be_made_is_named_in_a_warning(tmp_path):
    home = tmp_path / "home"
    hits, _ = train(tmp_path / "off", TD3WALKER_COMPILE_CACHE="off", HOME=str(home), XDG_CACHE_HOME="")
    assert hits == 0 and not home.exists()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    hits, stderr = train(tmp_path / "bad", TD3WALKER_COMPILE_CACHE=str(blocker / "cache"))
    assert hits == 0
    assert f"TD3WALKER_COMPILE_CACHE={blocker / 'cache'}: cannot keep compiled programs in {blocker / 'cache'}" in stderr
    assert (tmp_path / "bad" / "policy.safetensors").exists()  # the run went on without a cache


@pytest.mark.slow
def test_the_default_directory_is_in_the_users_cache_and_jaxs_own_setting_wins(tmp_path):
    train(tmp_path / "default", XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert len(learner_programs(tmp_path / "xdg" / "td3walker" / "xla")) == 1
    train(tmp_path / "jax", JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax-cache"),
          TD3WALKER_COMPILE_CACHE=str(tmp_path / "ours"))
    assert len(learner_programs(tmp_path / "jax-cache")) == 1 and not (tmp_path / "ours").exists()

"""The compile cache: a second run loads the learner JAX compiled for the first, and learns the same.
Where the cache is kept (or why not) is decided before any compile, so those tests compile one
small program in place of a training run (``probe``)."""

import math
import os
import subprocess
import sys

import pytest
from safetensors.numpy import load_file

# counts the programs JAX loads from its compilation cache; each script prints the count last
COUNT_HITS = """
import jax.monitoring
hits = []
jax.monitoring.register_event_listener(
    lambda event, **_: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)
"""
TRAIN = COUNT_HITS + """
import sys
import td3walker
config = td3walker.TD3Config.from_dict({
    "env": {"id": "Pendulum-v1"},
    "algorithm": {"hidden_width": 16, "learning_starts": 300, "batch_size": 32},
    "training": {"total_steps": 700, "eval_every": 0, "checkpoint_every": 0},
})
td3walker.train(config, sys.argv[1], tensorboard=False)
print(len(hits))
"""

# what the learner does before its first compile (compile_cache.enable), then one small compile
PROBE = COUNT_HITS + """
import jax, jax.numpy as jnp
from td3walker import compile_cache
compile_cache.enable()
def doubled_tanh(x):
    return jnp.tanh(x) * 2.0
print(float(jax.jit(doubled_tanh)(jnp.ones(3)).sum()))
print(len(hits))
"""


def python(script, *args, **env):
    environment = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "TD3WALKER_COMPILE_CACHE")}
    environment.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **env)  # cache even quick compiles
    out = subprocess.run([sys.executable, "-c", script, *map(str, args)], capture_output=True, text=True,
                         env=environment)
    assert out.returncode == 0, out.stderr
    return out.stdout, out.stderr


def train(run_dir, **env):
    """A tiny Pendulum run in a fresh process: (cache hits, stderr)."""
    stdout, stderr = python(TRAIN, run_dir, **env)
    return int(stdout.split()[-1]), stderr


def probe(**env):
    """The compile-cache set-up and one compile in a fresh process: (cache hits, stderr). It went on, cache or not."""
    stdout, stderr = python(PROBE, **env)
    value, hits = stdout.split()[-2:]
    assert abs(float(value) - 6 * math.tanh(1.0)) < 1e-5  # computed, with a cache or without
    return int(hits), stderr


def programs(cache, prefix="jit_doubled_tanh"):
    """The compiled programs of one jitted function kept in ``cache`` (the probe's, by default)."""
    return [name for name in os.listdir(cache) if name.startswith(prefix) and name.endswith("-cache")]


def learner_programs(cache):
    return programs(cache, "jit_learn")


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
    hits, _ = probe(TD3WALKER_COMPILE_CACHE="off", HOME=str(home), XDG_CACHE_HOME="")
    assert hits == 0 and not home.exists()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    hits, stderr = probe(TD3WALKER_COMPILE_CACHE=str(blocker / "cache"))
    assert hits == 0
    assert f"TD3WALKER_COMPILE_CACHE={blocker / 'cache'}: cannot keep compiled programs in {blocker / 'cache'}" in stderr


@pytest.mark.slow
def test_the_default_directory_is_in_the_users_cache_and_jaxs_own_setting_wins(tmp_path):
    probe(XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert len(programs(tmp_path / "xdg" / "td3walker" / "xla")) == 1
    probe(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax-cache"), TD3WALKER_COMPILE_CACHE=str(tmp_path / "ours"))
    assert len(programs(tmp_path / "jax-cache")) == 1 and not (tmp_path / "ours").exists()

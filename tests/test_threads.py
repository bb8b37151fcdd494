"""training.learner_threads: JAX's CPU backend started with that many compute threads."""

import os
import subprocess
import sys

import pytest

from td3walker import threads

COUNT_THREADS = """
import os, sys
from td3walker import threads
cores = os.sched_getaffinity(0)
threads.start_backend(int(sys.argv[1]))
threads.start_backend(int(sys.argv[1]))  # a second run in the process: nothing to do, no warning
import jax, jax.numpy as jnp
(jnp.ones((256, 256)) @ jnp.ones((256, 256))).block_until_ready()
names = []
for task in os.listdir("/proc/self/task"):
    with open(f"/proc/self/task/{task}/comm") as f:
        names.append(f.read().strip())
print(names.count("tf_XLAEigen"), os.sched_getaffinity(0) == cores)
"""


def xla_threads(n: int) -> tuple[int, bool]:
    out = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-c", COUNT_THREADS, str(n)],
                         capture_output=True, text=True, check=True)
    count, restored = out.stdout.split()
    return int(count), restored == "True"


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs a process that may run on two cores or more")
@pytest.mark.slow
def test_one_learner_thread_in_a_fresh_process_and_every_core_left_to_the_rest():
    default, _ = xla_threads(0)
    if default == 0:
        pytest.skip("this XLA names its compute threads otherwise (no tf_XLAEigen thread)")
    assert default == len(os.sched_getaffinity(0))  # JAX's own choice: one per core
    assert xla_threads(1) == (1, True)  # one compute thread; the process may still run on every core


def test_a_backend_already_started_is_left_as_it_is_with_a_warning():
    import jax

    jax.devices()
    cores = os.sched_getaffinity(0)
    with pytest.warns(RuntimeWarning, match="training.learner_threads = 1 has no effect"):
        threads.start_backend(1)
    assert os.sched_getaffinity(0) == cores

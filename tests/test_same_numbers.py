"""The loop's redesign changed no number: short runs of two presets against fingerprints
(tests/run_fingerprint.py) that the code before it wrote, with the same commands.

Each fixture hashes every array of the checkpoint (learner, replay buffer, the loop's own
arrays), every policy file and every CSV row of a run, wall clocks aside. The fixtures were
written by ``td3walker train`` at commit 091d1e1 (before the redesign):

    td3walker train --preset walker-fast --seed 0 --set training.total_steps=2500 \\
        --set algorithm.learning_starts=1000 --set algorithm.replay_size=4000 \\
        --set training.eval_every=1000 --set training.eval_episodes=1 \\
        --set training.checkpoint_every=1000 --set training.average_from=1000 \\
        --set training.snapshot_every=500 --run-dir RUN
    python tests/run_fingerprint.py RUN --out tests/fixtures/walker-fast-short.json

and likewise for ``hardcore-plus-short.json`` with the settings of ``HARDCORE_PLUS`` below.
"""

import json
from pathlib import Path

import pytest

import td3walker
from td3walker import TD3Config
from td3walker.hosts import cpu_name, vector_units

from run_fingerprint import differences, fingerprint

FIXTURES = Path(__file__).parent / "fixtures"
# XLA's float rounding depends on the CPU's vector units, so bit-identity holds on the CPU the
# fixtures were written on (this project's machines come in more than one kind)
FIXTURE_CPU = "AMD EPYC (no avx512f)"


def cpu() -> str:
    return f"{cpu_name()} ({'avx512f' if vector_units() == 'avx512f' else 'no avx512f'})"
# what the redesign dropped from the files, not from the numbers: the removed switches'
# metadata, and the last evaluation's score in a snapshot's metadata (it depended on when
# the evaluation in flight was collected; a snapshot is unevaluated)
NOT_NUMBERS = ("obs_history", "episodes_stored", "recent_returns", "successes_seen", "eval_score")

# walker-fast as it was then (since 2026-12-18: layer-normed critics, 3 updates per env step on batches of 128, fall -10)
WALKER_FAST = {"algorithm.critic_layer_norm": False, "algorithm.batch_size": 256, "algorithm.updates_per_step": 1.0,
               "env.fall_reward": -1.0, "training.total_steps": 2500, "algorithm.learning_starts": 1000,
               "algorithm.replay_size": 4000, "training.eval_every": 1000, "training.eval_episodes": 1,
               "training.checkpoint_every": 1000, "training.average_from": 1000, "training.snapshot_every": 500}
# layer-normed critics at 1.5 updates per env step on batches of 64, without what the preset has had since the
# fixture (2026-12-25: the actor's layer norm, a fall at -10)
HARDCORE_PLUS = {"algorithm.actor_layer_norm": False, "env.fall_reward": -1.0, "training.total_steps": 1600,
                 "algorithm.learning_starts": 800, "algorithm.batch_size": 64,
                 "algorithm.updates_per_step": 1.5, "algorithm.hidden_width": 32, "algorithm.replay_size": 2000,
                 "training.eval_every": 800, "training.eval_episodes": 1, "training.average_from": 800}


@pytest.mark.parametrize("preset, settings, fixture", [
    ("walker-fast", WALKER_FAST, "walker-fast-short.json"),
    ("hardcore-plus", HARDCORE_PLUS, "hardcore-plus-short.json"),
])
@pytest.mark.slow
def test_a_short_run_computes_what_the_code_before_the_redesign_computed(tmp_path, preset, settings, fixture):
    if cpu() != FIXTURE_CPU:
        pytest.skip(f"the fixtures were written on {FIXTURE_CPU}, this is {cpu()}: its rounding may differ")
    config = TD3Config.preset(preset)
    for key, value in settings.items():
        config = config.override(key, value)
    td3walker.train(config, tmp_path / "run")
    expected = json.loads((FIXTURES / fixture).read_text())
    got = fingerprint(tmp_path / "run")
    got.pop("checkpoint-previous.safetensors", None)  # kept since the redesign: the checkpoint before the last
    assert len(got) == len(expected) and "checkpoint.safetensors" in got
    assert differences(expected, got, ignore=NOT_NUMBERS) == []
    # the comparison can fail: one changed row is found
    got["episodes.csv"][0]["return"] += "1"
    assert differences(expected, got, ignore=NOT_NUMBERS) == ["/episodes.csv[0]/return: " +
                                                              f"{expected['episodes.csv'][0]['return']} != "
                                                              f"{got['episodes.csv'][0]['return']}"]

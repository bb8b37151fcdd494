"""The loop: exact update counts, learning on Pendulum, and a walker smoke run."""

from pathlib import Path

import numpy as np
import pytest

import td3walker
from td3walker import TD3Config, checkpoint
from td3walker.logs import read_csv
from td3walker.learner import updates_due


def pendulum_config(**training):
    return TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"},
        "algorithm": {"hidden_width": 64, "learning_starts": 1000, "batch_size": 128},
        "noise": {"sigma": 0.1},
        "training": {"total_steps": 8000, "eval_every": 4000, "eval_episodes": 5, "checkpoint_every": 0, **training},
    })


@pytest.mark.parametrize("updates_per_step, chunk_size, delay", [(1.0, 64, 2), (0.5, 50, 3), (2.0, 7, 2)])
def test_chunked_loop_does_exactly_the_configured_updates(tmp_path, updates_per_step, chunk_size, delay):
    config = TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"},
        "algorithm": {"hidden_width": 16, "learning_starts": 300, "batch_size": 32,
                      "updates_per_step": updates_per_step, "policy_delay": delay},
        "training": {"total_steps": 1001, "eval_every": 0, "chunk_size": chunk_size, "checkpoint_every": 0},
    })
    result = td3walker.train(config, tmp_path / "run", tensorboard=False)
    due = int((1001 - 300) * updates_per_step)
    assert updates_due(config, 1001) == due
    assert result.env_steps == 1001
    # in whole groups of `delay` critic updates and one actor update: fewer than `delay` wait
    assert result.updates == due - due % delay
    assert result.actor_updates == due // delay
    assert result.episodes == 5  # Pendulum: 200-step episodes


def test_learns_pendulum(tmp_path):
    result = td3walker.train(pendulum_config(), tmp_path / "run", tensorboard=False)
    final = td3walker.evaluate(result.policy_path, "Pendulum-v1", episodes=5, seed=100)
    assert final.mean > -400, f"Pendulum mean return {final.mean:.0f} after 8000 steps"
    evals = read_csv(tmp_path / "run" / "evaluations.csv")
    assert [row["env_steps"] for row in evals] == [4000, 8000]
    assert not (tmp_path / "run" / "average.safetensors").exists()  # training.average_from is 0


def test_best_is_the_evaluated_policy_that_scored_most_not_the_last(tmp_path, monkeypatch):
    import dataclasses

    import td3walker.evaluator

    scores = iter([-5.0, -1.0, -9.0, -3.0])  # the evaluations at 500, 1000, 1500 and 2000 env steps
    real = td3walker.evaluator.run_episodes

    def scripted(*args, **kwargs):
        return dataclasses.replace(real(*args, **kwargs), returns=(next(scores),))

    monkeypatch.setattr(td3walker.evaluator, "run_episodes", scripted)
    config = pendulum_config(total_steps=2000, eval_every=500, eval_episodes=1)
    td3walker.train(config.override("algorithm.learning_starts", 200), tmp_path / "run", tensorboard=False)
    assert [row["mean"] for row in read_csv(tmp_path / "run" / "evaluations.csv")] == [-5.0, -1.0, -9.0, -3.0]
    best = td3walker.load_policy(tmp_path / "run" / "best.safetensors")
    policies = {step: td3walker.load_policy(tmp_path / "run" / "eval-policies" / f"step-{step}.safetensors")
                for step in (1000, 2000)}
    same = {step: all(np.array_equal(x["w"], y["w"]) for x, y in zip(best.layers, p.layers))
            for step, p in policies.items()}
    assert same == {1000: True, 2000: False} and best.metadata["eval_score"] == -1.0


def test_average_from_keeps_the_weight_average_of_the_later_evaluated_policies(tmp_path):
    config = pendulum_config(total_steps=2000, eval_every=500, eval_episodes=1, average_from=1000)
    td3walker.train(config.override("algorithm.learning_starts", 200), tmp_path / "run", tensorboard=False)
    averaged = td3walker.load_policy(tmp_path / "run" / "average.safetensors")
    assert averaged.metadata["averaged_steps"] == [1000, 1500, 2000]
    members = [td3walker.load_policy(tmp_path / "run" / "eval-policies" / f"step-{s}.safetensors") for s in (1000, 1500, 2000)]
    for i, layer in enumerate(averaged.layers):
        expected = np.mean([m.layers[i]["w"].astype(np.float64) for m in members], axis=0)
        np.testing.assert_allclose(layer["w"], expected, rtol=1e-6, atol=1e-7)
    assert not np.allclose(members[0].layers[0]["w"], members[2].layers[0]["w"])  # the members did differ


def test_policy_ema_steps_evaluates_and_saves_the_moving_average_of_the_exploring_actors(tmp_path, monkeypatch):
    """The saved and evaluated policy is the exp(-n/H)-weighted average of the actor snapshots the
    loop explored with (one per chunk of n env steps), recomputed here in float64; the online
    actor, which explores, is unchanged by it."""
    from td3walker import learner as learner_lib, td3

    snapshots = []
    real = td3.actor_numpy
    monkeypatch.setattr(learner_lib.td3, "actor_numpy", lambda state: snapshots.append(real(state)) or snapshots[-1])
    horizon, chunk = 300, 50
    config = pendulum_config(total_steps=1500, eval_every=500, eval_episodes=1, chunk_size=chunk,
                             policy_ema_steps=horizon).override("algorithm.learning_starts", 200)
    td3walker.train(config, tmp_path / "ema", tensorboard=False)
    # one snapshot before the first chunk and one after each chunk: 1 + 1500/50 (none is taken to save)
    assert len(snapshots) == 1 + 1500 // chunk
    keep = np.exp(-chunk / horizon)
    expected = [{k: layer[k].astype(np.float64) for k in ("w", "b")} for layer in snapshots[0]]
    evaluated = {}
    for i, snapshot in enumerate(snapshots[1:], start=1):
        expected = [{k: keep * e[k] + (1 - keep) * s[k] for k in ("w", "b")} for e, s in zip(expected, snapshot)]
        if (i * chunk) % 500 == 0:
            evaluated[i * chunk] = expected
    saved = td3walker.load_policy(tmp_path / "ema" / "policy.safetensors")
    for layer, want in zip(saved.layers, expected):
        np.testing.assert_allclose(layer["w"], want["w"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(layer["b"], want["b"], rtol=1e-5, atol=1e-6)
    for step, want in evaluated.items():  # the evaluated policies are the average at their step
        kept = td3walker.load_policy(tmp_path / "ema" / "eval-policies" / f"step-{step}.safetensors")
        np.testing.assert_allclose(kept.layers[0]["w"], want[0]["w"], rtol=1e-5, atol=1e-6)
    from safetensors.numpy import load_file
    online = load_file(str(tmp_path / "ema" / "checkpoint.safetensors"))["learner.actor[0]['w']"]
    assert not np.allclose(saved.layers[0]["w"], online, atol=1e-3)  # not the online actor

    # the moving average changes what is saved, not how the run trains: without it, the same
    # episodes, and the policy saved is that online actor
    plain = td3walker.train(config.override("training.policy_ema_steps", 0), tmp_path / "plain", tensorboard=False)
    without_clock = lambda run: [{k: v for k, v in row.items() if k != "wall_seconds"}  # noqa: E731
                                 for row in read_csv(tmp_path / run / "episodes.csv")]
    assert without_clock("plain") == without_clock("ema")
    np.testing.assert_array_equal(td3walker.load_policy(plain.policy_path).layers[0]["w"], online)


def test_same_seed_same_run_another_seed_another(tmp_path):
    from safetensors.numpy import load_file

    config = pendulum_config(total_steps=1500, eval_every=0)
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        td3walker.train(config.override("training.seed", seed), tmp_path / name, tensorboard=False)
    a, b, c = (load_file(str(tmp_path / name / "checkpoint.safetensors")) for name in "abc")
    assert a.keys() == b.keys() and all(np.array_equal(a[key], b[key]) for key in a)  # every array, bit for bit
    episodes = {name: read_csv(tmp_path / name / "episodes.csv") for name in "abc"}
    assert episodes["a"] == [{**row, "wall_seconds": row2["wall_seconds"]} for row, row2 in
                             zip(episodes["b"], episodes["a"])]
    # another seed: other first states, other random actions, other networks
    assert episodes["c"][0]["return"] != episodes["a"][0]["return"]
    assert not np.array_equal(a["replay.obs"][:200], c["replay.obs"][:200])
    assert not np.array_equal(a["replay.action"][:1000], c["replay.action"][:1000])
    obs = np.random.default_rng(0).standard_normal((10, 3)).astype(np.float32)
    policy_a, policy_c = (td3walker.load_policy(tmp_path / name / "policy.safetensors") for name in "ac")
    assert not np.array_equal(policy_a(obs), policy_c(obs))


def test_a_run_without_a_directory_goes_under_runs_named_by_its_preset_or_task_seed_and_time(tmp_path, monkeypatch):
    import re

    from td3walker.rundir import default_run_dir

    assert re.fullmatch(r"walker-seed5-\d{8}-\d{6}", default_run_dir(TD3Config.preset("walker").override(
        "training.seed", 5)).name)
    monkeypatch.chdir(tmp_path)
    result = td3walker.train(pendulum_config(total_steps=1200, eval_every=0, seed=3), tensorboard=False)
    assert result.run_dir.parent == Path("runs") and (tmp_path / result.run_dir / "policy.safetensors").is_file()
    assert re.fullmatch(r"Pendulum-v1-seed3-\d{8}-\d{6}", result.run_dir.name), result.run_dir.name


def test_refuses_to_overwrite_a_run(tmp_path):
    config = pendulum_config(total_steps=300, eval_every=0)
    td3walker.train(config.override("algorithm.learning_starts", 200), tmp_path / "run", tensorboard=False)
    with pytest.raises(td3walker.errors.TD3WalkerError, match="already holds a run"):
        td3walker.train(config, tmp_path / "run", tensorboard=False)


def test_a_run_that_cannot_start_leaves_no_run_directory(tmp_path):
    bad = pendulum_config(total_steps=300, eval_every=0).override("env.id", "NoSuchEnv-v0")
    with pytest.raises(td3walker.errors.EnvError, match="NoSuchEnv-v0"):
        td3walker.train(bad, tmp_path / "new" / "run", tensorboard=False)
    assert not (tmp_path / "new" / "run").exists()
    (tmp_path / "empty").mkdir()  # a folder the user made stays, as empty as it was
    with pytest.raises(td3walker.errors.EnvError, match="NoSuchEnv-v0"):
        td3walker.train(bad, tmp_path / "empty", tensorboard=False)
    assert (tmp_path / "empty").is_dir() and not any((tmp_path / "empty").iterdir())


def test_a_diverged_learner_stops_with_a_clear_error_and_keeps_the_last_checkpoint(tmp_path, capsys):
    import re

    config = pendulum_config(total_steps=3000, eval_every=0, checkpoint_every=100)
    for key in ("algorithm.actor_lr", "algorithm.critic_lr"):
        config = config.override(key, 1e30)
    with pytest.raises(td3walker.errors.TrainingDiverged, match=r"training diverged: .* not finite at env step \d+") \
            as error:
        td3walker.train(config.override("algorithm.learning_starts", 200), tmp_path / "run", tensorboard=False)
    diverged_at = int(re.search(r"at env step (\d+)", str(error.value)).group(1))
    # the NaN learner is not saved over the last checkpoint, nor shipped as the run's policy
    saved_at = checkpoint.read_loop_state(tmp_path / "run" / "checkpoint.safetensors")["env_steps"]
    assert 0 < saved_at <= diverged_at
    from safetensors.numpy import load_file
    saved = load_file(str(tmp_path / "run" / "checkpoint.safetensors"))
    assert all(np.isfinite(array).all() for array in saved.values() if np.issubdtype(array.dtype, np.floating))
    assert not (tmp_path / "run" / "policy.safetensors").exists()
    assert "keeps its last checkpoint" in capsys.readouterr().out


def stored_replay(run_dir):
    from safetensors.numpy import load_file

    tensors = load_file(str(run_dir / "checkpoint.safetensors"))
    return tensors["replay.obs"], tensors["replay.reward"]


@pytest.mark.parametrize("schedule", ["linear", "exponential"])
def test_exploration_is_uniform_until_learning_starts_then_follows_the_logged_schedule(tmp_path, schedule):
    config = pendulum_config(total_steps=3000, eval_every=0)  # 200-step episodes, learning from step 1000
    for key, value in (("noise.schedule", schedule), ("noise.sigma", 0.5), ("noise.sigma_final", 0.1),
                       ("noise.decay_steps", 1000), ("noise.decay_rate", 0.8)):
        config = config.override(key, value)
    td3walker.train(config, tmp_path / "run", tensorboard=False)
    episodes = read_csv(tmp_path / "run" / "episodes.csv")
    assert [row["env_steps"] for row in episodes] == [200.0 * i for i in range(1, 16)]
    # the sigma each episode ended with: counted from the first learning step (linear: per step,
    # exponential: per episode since learning started), down to sigma_final
    if schedule == "linear":
        expected = [0.5 - 0.4 * min(max(200 * i - 1000, 0) / 1000, 1) for i in range(1, 16)]
    else:
        expected = [max(0.5 * 0.8 ** max(i - 6, 0), 0.1) for i in range(1, 16)]  # episode 6 is the first to learn
    np.testing.assert_allclose([row["sigma"] for row in episodes], expected, rtol=1e-5)
    from safetensors.numpy import load_file
    actions = load_file(str(tmp_path / "run" / "checkpoint.safetensors"))["replay.action"][:1000, 0]
    assert actions.min() > -2.0 and actions.max() < 2.0 and actions.min() < -1.98 and actions.max() > 1.98
    assert abs(actions.mean()) < 0.15 and abs(actions.std() - 4 / np.sqrt(12)) < 0.07  # uniform on [-2, 2]


def test_snapshot_every_saves_what_an_evaluation_would_take_and_leaves_the_training_as_it_was(tmp_path):
    from safetensors.numpy import load_file

    from td3walker.policy import snapshot_files

    config = pendulum_config(total_steps=2000, eval_every=1000, eval_episodes=1, policy_ema_steps=200)
    config = config.override("algorithm.learning_starts", 300)
    td3walker.train(config, tmp_path / "plain", tensorboard=False)
    td3walker.train(config.override("training.snapshot_every", 250), tmp_path / "snap", tensorboard=False)
    plain, snap = (load_file(tmp_path / run / "checkpoint.safetensors") for run in ("plain", "snap"))
    assert plain.keys() == snap.keys() and all((plain[k] == snap[k]).all() for k in plain)
    assert [row["mean"] for row in read_csv(tmp_path / "snap" / "evaluations.csv")] == \
        [row["mean"] for row in read_csv(tmp_path / "plain" / "evaluations.csv")]
    # chunks of 64 env steps, cut at each evaluation; a snapshot at the first chunk end at or past each 250
    ends, step = [], 0
    while step < 2000:
        step += min(64, 2000 - step, 1000 - step % 1000)
        ends.append(step)
    expected = sorted({min(end for end in ends if end >= m) for m in range(250, 2001, 250)})
    snapshots = snapshot_files(tmp_path / "snap")
    assert list(snapshots) == expected and 1000 in expected and 2000 in expected
    for step in (1000, 2000):  # where an evaluation was: the policy it evaluated (the actor's moving average)
        evaluated = td3walker.load_policy(tmp_path / "snap" / "eval-policies" / f"step-{step}.safetensors")
        snapshot = td3walker.load_policy(snapshots[step])
        assert snapshot.metadata["steps_trained"] == step
        for a, b in zip(evaluated.layers, snapshot.layers):
            np.testing.assert_array_equal(a["w"], b["w"])
    # a snapshot written after the checkpoint (as a killed run leaves) is dropped when the run resumes
    stale = tmp_path / "snap" / "snapshots" / "step-2001.safetensors"
    stale.write_bytes(snapshots[2000].read_bytes())
    td3walker.resume(tmp_path / "snap", total_steps=2500, tensorboard=False)
    assert list(snapshot_files(tmp_path / "snap"))[-3:] == [2000, 2256, 2500]  # 2001 gone; chunks on from 2000


def test_a_run_with_the_actor_layer_norm_explores_evaluates_and_saves_the_normed_actor(tmp_path, monkeypatch):
    """With algorithm.actor_layer_norm, every Policy the loop acts with carries the norm; the saved
    policy acts as the checkpoint's actor through JAX's normed MLP, and replays its evaluation."""
    import jax.numpy as jnp
    from safetensors.numpy import load_file

    from td3walker import loop, networks
    from td3walker.evaluate import run_episodes, training_eval_seed

    explored = []
    real = loop.Training.exploring_policy
    monkeypatch.setattr(loop.Training, "exploring_policy", lambda self: explored.append(real(self)) or explored[-1])
    config = pendulum_config(total_steps=1500, eval_every=750, eval_episodes=1).override(
        "algorithm.learning_starts", 200).override("algorithm.actor_layer_norm", True)
    result = td3walker.train(config, tmp_path / "run", tensorboard=False)
    assert explored and all(p.layer_norm for p in explored)
    saved = td3walker.load_policy(result.policy_path)
    assert saved.layer_norm
    arrays = load_file(str(tmp_path / "run" / "checkpoint.safetensors"))
    actor = [{k: jnp.asarray(arrays[f"learner.actor[{i}]['{k}']"]) for k in ("w", "b")} for i in range(3)]
    obs = np.random.default_rng(0).standard_normal((16, 3)).astype(np.float32)
    scale, offset = (saved.action_high - saved.action_low) / 2, (saved.action_high + saved.action_low) / 2
    np.testing.assert_allclose(saved(obs), np.asarray(networks.actor_apply(actor, obs, scale, offset, True)), atol=1e-5)
    replayed = run_episodes(saved.act_float32, "Pendulum-v1", 1, training_eval_seed(config.training.seed))
    assert read_csv(tmp_path / "run" / "evaluations.csv")[-1]["mean"] == pytest.approx(replayed.mean, abs=0.01)  # the CSV keeps 6 digits

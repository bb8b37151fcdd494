import json

import numpy as np
import pytest

from td3walker import Policy, evaluate, load_policy
from td3walker.errors import PolicyFileError, TD3WalkerError


def random_policy(rng, obs=24, act=4, hidden=(8, 8)):
    sizes = [obs, *hidden, act]
    layers = [{"w": rng.standard_normal((a, b)).astype(np.float32), "b": rng.standard_normal(b).astype(np.float32)}
              for a, b in zip(sizes[:-1], sizes[1:])]
    return Policy(layers, -np.ones(act), np.ones(act), {"env_id": "BipedalWalker-v3"})


def test_single_and_batched_actions_in_bounds():
    rng = np.random.default_rng(0)
    policy = random_policy(rng)
    obs = rng.standard_normal((50, 24)) * 10
    batch = policy(obs)
    assert batch.shape == (50, 4) and batch.dtype == np.float32
    assert np.all(np.abs(batch) <= 1.0)
    np.testing.assert_array_equal(policy(obs[3]), batch[3])
    with pytest.raises(ValueError, match=r"\(24,\)"):
        policy(np.zeros(23))


def test_asymmetric_bounds():
    rng = np.random.default_rng(1)
    layers = random_policy(rng, obs=3, act=2).layers
    policy = Policy(layers, np.array([0.0, -5.0]), np.array([2.0, 1.0]))
    actions = policy(rng.standard_normal((200, 3)) * 100)
    assert actions[:, 0].min() >= 0.0 and actions[:, 0].max() <= 2.0
    assert actions[:, 1].min() >= -5.0 and actions[:, 1].max() <= 1.0
    # the value: tanh of the MLP mapped onto the bounds, as the JAX actor that training uses computes it
    import jax.numpy as jnp
    from td3walker import networks
    obs = rng.standard_normal((50, 3)).astype(np.float32)
    x = obs
    for layer in layers[:-1]:
        x = np.maximum(x @ layer["w"] + layer["b"], 0.0)
    expected = np.tanh(x @ layers[-1]["w"] + layers[-1]["b"]) * np.array([1.0, 3.0]) + np.array([1.0, -2.0])
    np.testing.assert_allclose(policy(obs), expected, rtol=1e-5, atol=1e-6)
    jax_actor = networks.actor_apply([{k: jnp.asarray(v) for k, v in l.items()} for l in layers], obs,
                                     jnp.array([1.0, 3.0]), jnp.array([1.0, -2.0]))
    np.testing.assert_allclose(policy(obs), np.asarray(jax_actor), rtol=1e-5, atol=1e-5)


def test_save_load_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(2)
    policy = random_policy(rng)
    path = policy.save(tmp_path / "p.safetensors", steps_trained=123, eval_score=301.5)
    loaded = load_policy(path)
    obs = rng.standard_normal((64, 24)).astype(np.float32)
    np.testing.assert_array_equal(loaded(obs), policy(obs))
    assert len(loaded.layers) == len(policy.layers)
    for got, saved in zip(loaded.layers, policy.layers):
        for key in ("w", "b"):
            np.testing.assert_array_equal(got[key], saved[key])
            assert got[key].dtype == np.float32
    for got, saved in ((loaded.action_low, policy.action_low), (loaded.action_high, policy.action_high)):
        np.testing.assert_array_equal(got, saved)
    assert loaded.metadata["steps_trained"] == 123 and loaded.metadata["eval_score"] == 301.5
    assert loaded.env_id == "BipedalWalker-v3"


def test_bad_policy_files(tmp_path):
    with pytest.raises(PolicyFileError, match="not found"):
        load_policy(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00\x01 not a safetensors file")
    with pytest.raises(PolicyFileError, match="not a readable safetensors"):
        load_policy(junk)
    good = random_policy(np.random.default_rng(3)).save(tmp_path / "good.safetensors")
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[:-100])
    with pytest.raises(PolicyFileError, match="truncated.safetensors: not a readable safetensors"):
        load_policy(truncated)
    from safetensors.numpy import load_file, save_file
    save_file({"x": np.zeros(3, np.float32)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(PolicyFileError, match="without td3walker metadata"):
        load_policy(tmp_path / "other.safetensors")
    save_file({"actor.0.w": np.zeros((2, 2), np.float32)}, str(tmp_path / "meta.safetensors"),
              metadata={"td3walker": json.dumps({"format": "td3walker-policy-1", "hidden_sizes": []})})
    with pytest.raises(PolicyFileError, match="corrupt policy"):
        load_policy(tmp_path / "meta.safetensors")
    from safetensors import safe_open
    with safe_open(str(good), framework="numpy") as f:
        meta = json.loads(f.metadata()["td3walker"])
    for broken in ({k: v for k, v in meta.items() if k != "obs_dim"}, [1]):
        save_file(load_file(str(good)), str(tmp_path / "odd.safetensors"), metadata={"td3walker": json.dumps(broken)})
        with pytest.raises(PolicyFileError, match="corrupt policy"):
            load_policy(tmp_path / "odd.safetensors")
    with pytest.raises(PolicyFileError, match="holds no"):
        load_policy(tmp_path)  # a directory without a policy


def test_policy_must_fit_the_env(tmp_path):
    policy = random_policy(np.random.default_rng(4))
    with pytest.raises(PolicyFileError, match="'Pendulum-v1' has 3 and 1"):
        evaluate(policy, "Pendulum-v1", episodes=1)
    with pytest.raises(TD3WalkerError, match="episodes must be >= 1"):
        evaluate(policy, episodes=0)


def test_evaluate_reports_true_reward_statistics():
    policy = random_policy(np.random.default_rng(5))
    result = evaluate(policy, "BipedalWalker-v3", episodes=3, seed=11)
    assert result.episodes == 3 and result.seed == 11
    assert result.mean == pytest.approx(np.mean(result.returns)) and result.std == pytest.approx(np.std(result.returns))
    assert result.min == min(result.returns) and result.max == max(result.returns)
    assert result.fall_rate == pytest.approx(np.mean(result.fell)) and result.fall_rate == 1.0  # random weights fall
    assert result.goal_rate == 0.0
    for ret, fell in zip(result.returns, result.fell):
        if fell:
            assert ret < -90  # the true -100 of a fall is in the return, never the training -1
    again = evaluate(policy, "BipedalWalker-v3", episodes=3, seed=11)
    assert again.returns == result.returns  # deterministic given the seeds


@pytest.mark.parametrize("which", ["random", "shipped"])
def test_evaluate_plays_what_a_plain_gymnasium_rollout_plays(which):
    import gymnasium as gym

    policy = random_policy(np.random.default_rng(5)) if which == "random" else load_policy("BipedalWalker-v3")
    result = evaluate(policy, "BipedalWalker-v3", episodes=2, seed=11)
    env = gym.make("BipedalWalker-v3")
    returns, lengths, fell = [], [], []
    for i in range(2):  # episode i reset with seed 11 + i, the env's own reward summed
        obs, _ = env.reset(seed=11 + i)
        total, length, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total, length, done = total + float(reward), length + 1, terminated or truncated
        returns.append(total)
        lengths.append(length)
        fell.append(env.unwrapped.game_over or env.unwrapped.hull.position[0] < 0)
    assert result.returns == pytest.approx(returns, abs=1e-9) and list(result.lengths) == lengths
    assert list(result.fell) == fell and result.fall_rate == (1.0 if which == "random" else 0.0)


def write_run_policies(run_dir, rng, steps, hidden=(8, 8)):
    """A run directory's eval-policies/ as training writes it: step-N.safetensors for each N."""
    policies = {}
    for step in steps:
        policy = random_policy(rng, hidden=hidden)
        policy.save(run_dir / "eval-policies" / f"step-{step}.safetensors", steps_trained=step,
                    episodes_trained=step // 100, eval_score=float(step), eval_episodes=10)
        policies[step] = policy
    return policies


def test_average_policies_is_the_elementwise_mean_of_the_weights():
    from td3walker.policy import average_policies

    rng = np.random.default_rng(4)
    members = [random_policy(rng) for _ in range(3)]
    for i, member in enumerate(members):
        member.metadata.update(steps_trained=1000 * (i + 1), eval_score=1.0)
    averaged = average_policies(members)
    for i, layer in enumerate(averaged.layers):
        for name in ("w", "b"):
            expected = (members[0].layers[i][name].astype(np.float64) + members[1].layers[i][name]
                        + members[2].layers[i][name]) / 3
            np.testing.assert_allclose(layer[name], expected, rtol=1e-6, atol=1e-6)
    obs = rng.standard_normal((32, 24))
    hidden = np.maximum(np.maximum(obs @ averaged.layers[0]["w"] + averaged.layers[0]["b"], 0)
                        @ averaged.layers[1]["w"] + averaged.layers[1]["b"], 0)
    np.testing.assert_allclose(averaged(obs), np.tanh(hidden @ averaged.layers[2]["w"] + averaged.layers[2]["b"]),
                               rtol=1e-5, atol=1e-5)
    assert averaged.metadata["averaged_policies"] == 3 and averaged.metadata["averaged_steps"] == [1000, 2000, 3000]
    assert averaged.metadata["steps_trained"] == 3000 and "eval_score" not in averaged.metadata


def test_average_policies_refuses_policies_that_do_not_match():
    from td3walker.policy import average_policies

    rng = np.random.default_rng(5)
    base = random_policy(rng)
    with pytest.raises(PolicyFileError, match="no policies"):
        average_policies([])
    with pytest.raises(PolicyFileError, match="other layer sizes"):
        average_policies([base, random_policy(rng, hidden=(8, 9))])
    other_env = random_policy(rng)
    other_env.metadata["env_id"] = "BipedalWalkerHardcore-v3"
    with pytest.raises(PolicyFileError, match="is for 'BipedalWalkerHardcore-v3'"):
        average_policies([base, other_env])
    wide = Policy(random_policy(rng).layers, -2 * np.ones(4), 2 * np.ones(4), {"env_id": "BipedalWalker-v3"})
    with pytest.raises(PolicyFileError, match="action bounds"):
        average_policies([base, wide])


def test_an_ensemble_acts_with_the_mean_of_its_members_actions():
    from td3walker.policy import Ensemble

    rng = np.random.default_rng(8)
    members = [random_policy(rng) for _ in range(3)]
    obs = rng.standard_normal((40, 24)) * 3

    def action(policy, x):  # each member's actor, written out in float64
        for layer in policy.layers[:-1]:
            x = np.maximum(x @ layer["w"].astype(np.float64) + layer["b"], 0)
        return np.tanh(x @ policy.layers[-1]["w"].astype(np.float64) + policy.layers[-1]["b"])

    expected = sum(action(m, obs.astype(np.float32).astype(np.float64)) for m in members) / 3
    ensemble = Ensemble(members)
    got = ensemble(obs)
    assert got.dtype == np.float32 and got.shape == (40, 4) and np.all(np.abs(got) <= 1)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    assert not np.allclose(got, members[0](obs), atol=1e-3)  # not its first member's
    np.testing.assert_array_equal(ensemble(obs[5]), got[5])
    assert (ensemble.obs_dim, ensemble.act_dim, ensemble.env_id) == (24, 4, "BipedalWalker-v3")


def test_an_ensemble_refuses_one_policy_and_policies_that_do_not_match():
    from td3walker.policy import Ensemble

    rng = np.random.default_rng(9)
    base = random_policy(rng)
    with pytest.raises(PolicyFileError, match="at least two policies, got 1"):
        Ensemble([base])
    with pytest.raises(PolicyFileError, match="policy 1 takes 24 observations and gives 3 actions"):
        Ensemble([base, random_policy(rng, act=3)])
    other_env = random_policy(rng)
    other_env.metadata["env_id"] = "BipedalWalkerHardcore-v3"
    with pytest.raises(PolicyFileError, match="policy 1 is for 'BipedalWalkerHardcore-v3'"):
        Ensemble([base, other_env])
    Ensemble([base, random_policy(rng, hidden=(16,))])  # members may differ in width and depth


def test_average_of_a_window_of_a_runs_evaluated_policies(tmp_path):
    from td3walker import average

    members = write_run_policies(tmp_path, np.random.default_rng(6), (1000, 2000, 3000, 10000))
    averaged = average(tmp_path, from_step=2000, to_step=3000)
    assert averaged.metadata["averaged_steps"] == [2000, 3000]
    np.testing.assert_allclose(averaged.layers[1]["w"], (members[2000].layers[1]["w"] + members[3000].layers[1]["w"]) / 2,
                               rtol=1e-6, atol=1e-6)
    assert average(tmp_path, from_step=2500).metadata["averaged_steps"] == [3000, 10000]  # numeric, not name order
    assert average(tmp_path).metadata["averaged_policies"] == 4
    with pytest.raises(PolicyFileError, match="no evaluated policy from step 20000 to the last .it has steps 1000 to 10000"):
        average(tmp_path, from_step=20000)
    with pytest.raises(PolicyFileError, match="has no eval-policies/ folder"):
        average(tmp_path / "eval-policies")


def test_average_command_writes_a_policy_that_loads(tmp_path, capsys):
    from td3walker.cli import main

    write_run_policies(tmp_path, np.random.default_rng(7), (1000, 2000, 3000))
    assert main(["average", str(tmp_path), "--from-step", "2000"]) == 0
    assert "averaged 2 policies" in capsys.readouterr().out
    written = load_policy(tmp_path / "average-2000-3000.safetensors")
    assert written.metadata["averaged_steps"] == [2000, 3000] and written.env_id == "BipedalWalker-v3"
    assert not (tmp_path / "average.safetensors").exists()  # the name training keeps for its own average
    out = tmp_path / "elsewhere.safetensors"
    assert main(["average", str(tmp_path), "--to-step", "1000", "--out", str(out)]) == 0
    assert load_policy(out).metadata["averaged_steps"] == [1000]
    for argv, message in ((["--from-step", "5", "--to-step", "2"], "--to-step 2 is before --from-step 5"),
                          (["--out", str(tmp_path / "a.txt")], "--out must be a .safetensors file"),
                          (["--from-step", "4000"], "no evaluated policy from step 4000"),
                          (["--out", str(tmp_path / "missing" / "a.safetensors")], "no folder")):
        assert main(["average", str(tmp_path), *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1


def test_a_policy_of_the_removed_observation_history_is_refused_and_one_of_the_default_loads(tmp_path):
    """env.obs_history was removed: a file that says 1 (the shipped policies do) loads, any other
    value is one clear error naming it."""
    policy = random_policy(np.random.default_rng(8), obs=24)
    assert load_policy(policy.save(tmp_path / "one.safetensors", obs_history=1)).obs_dim == 24
    with pytest.raises(PolicyFileError, match="trained with env.obs_history = 3, which td3walker no longer has"):
        load_policy(random_policy(np.random.default_rng(6), obs=72).save(tmp_path / "three.safetensors", obs_history=3))
    from td3walker.cli import main

    assert main(["evaluate", str(tmp_path / "three.safetensors")]) == 2


def test_actions_are_computed_in_float64_so_the_order_of_a_sum_does_not_change_them():
    """Another CPU's float32 matmul sums in another order (its vector units): here, the same network
    with its hidden units permuted. In float32 (training's path) actions change in their last digits,
    which a walker's physics turns into another episode; policy(obs) rounds once, from float64, and
    gives the same actions. Both are checked against a float64 computation."""
    policy = load_policy("BipedalWalkerHardcore-v3")
    order = np.random.default_rng(0).permutation(policy.layers[0]["w"].shape[1])
    layers = [dict(layer) for layer in policy.layers]
    layers[0] = {"w": layers[0]["w"][:, order], "b": layers[0]["b"][order]}
    layers[1] = dict(layers[1], w=layers[1]["w"][order])
    permuted = Policy(layers, policy.action_low, policy.action_high, policy.metadata)
    assert policy.layer_norm  # the shipped hardcore actor has the norm: it is checked too
    obs = np.random.default_rng(1).standard_normal((2000, policy.obs_dim)).astype(np.float32)
    assert not np.array_equal(permuted.act_float32(obs), policy.act_float32(obs))
    np.testing.assert_array_equal(permuted(obs), policy(obs))
    x = np.float64(obs)
    for layer in policy.layers[:-1]:
        h = x @ np.float64(layer["w"]) + layer["b"]
        h = (h - h.mean(axis=1, keepdims=True)) / np.sqrt(h.var(axis=1, keepdims=True) + 1e-5)
        x = np.maximum(h, 0)
    scale, offset = (policy.action_high - policy.action_low) / 2, (policy.action_high + policy.action_low) / 2
    exact = np.tanh(x @ np.float64(policy.layers[-1]["w"]) + policy.layers[-1]["b"]) * scale + offset
    np.testing.assert_array_equal(policy(obs), exact.astype(np.float32))
    np.testing.assert_allclose(policy.act_float32(obs), exact, atol=1e-4)
    assert policy(obs[0]).dtype == policy.act_float32(obs[0]).dtype == np.float32


def test_an_actor_with_the_layer_norm_acts_as_the_learners_and_keeps_its_norm_through_its_file_average_and_onnx(tmp_path):
    """algorithm.actor_layer_norm: the numpy actor against JAX's and against the norm written out
    in float64; the flag survives the policy file and the average, and ONNX computes the norm."""
    import jax.numpy as jnp
    import onnxruntime

    from td3walker import networks
    from td3walker.export import onnx_model
    from td3walker.policy import average_policies, load_policy_file

    rng = np.random.default_rng(11)
    normed, plain = random_policy(rng), random_policy(rng)
    normed.metadata["actor_layer_norm"] = True
    obs = rng.standard_normal((64, 24)).astype(np.float32)
    x = obs.astype(np.float64)
    for layer in normed.layers[:-1]:
        h = x @ layer["w"] + layer["b"]
        x = np.maximum((h - h.mean(axis=1, keepdims=True)) / np.sqrt(h.var(axis=1, keepdims=True) + 1e-5), 0)
    written_out = np.tanh(x @ normed.layers[-1]["w"] + normed.layers[-1]["b"])
    np.testing.assert_allclose(normed(obs), written_out, atol=1e-6)
    np.testing.assert_allclose(normed.act_float32(obs), written_out, atol=1e-5)
    learners = networks.actor_apply([{k: jnp.asarray(v) for k, v in l.items()} for l in normed.layers],
                                    jnp.asarray(obs), jnp.ones(4), jnp.zeros(4), True)
    np.testing.assert_allclose(normed(obs), np.asarray(learners), atol=1e-5)
    without = Policy(normed.layers, normed.action_low, normed.action_high)
    assert np.abs(without(obs) - written_out).max() > 0.1  # the norm does change the actions

    loaded = load_policy_file(normed.save(tmp_path / "normed.safetensors"))
    assert loaded.layer_norm and np.array_equal(loaded(obs), normed(obs))
    assert not load_policy_file(plain.save(tmp_path / "plain.safetensors")).layer_norm
    assert "actor_layer_norm" not in json.loads(_raw_metadata(tmp_path / "plain.safetensors"))  # files stay as they were

    other = random_policy(rng)
    other.metadata["actor_layer_norm"] = True
    averaged = average_policies([normed, other])
    assert averaged.layer_norm
    np.testing.assert_array_equal(averaged(obs), Policy(averaged.layers, averaged.action_low, averaged.action_high,
                                                        {"actor_layer_norm": True})(obs))
    with pytest.raises(PolicyFileError, match="layer norm"):
        average_policies([normed, plain])

    session = onnxruntime.InferenceSession(onnx_model(normed).SerializeToString(), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(None, {"obs": obs})[0], normed(obs), atol=1e-5)

    bad = tmp_path / "bad.safetensors"
    normed.save(bad, actor_layer_norm="yes")
    with pytest.raises(PolicyFileError, match="actor_layer_norm is 'yes'"):
        load_policy_file(bad)


def _raw_metadata(path):
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        return f.metadata()["td3walker"]

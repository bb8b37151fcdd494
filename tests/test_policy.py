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


def test_save_load_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(2)
    policy = random_policy(rng)
    path = policy.save(tmp_path / "p.safetensors", steps_trained=123, eval_score=301.5)
    loaded = load_policy(path)
    obs = rng.standard_normal((64, 24)).astype(np.float32)
    np.testing.assert_array_equal(loaded(obs), policy(obs))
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
    with pytest.raises(PolicyFileError):
        load_policy(truncated)
    from safetensors.numpy import save_file
    save_file({"x": np.zeros(3, np.float32)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(PolicyFileError, match="without td3walker metadata"):
        load_policy(tmp_path / "other.safetensors")
    save_file({"actor.0.w": np.zeros((2, 2), np.float32)}, str(tmp_path / "meta.safetensors"),
              metadata={"td3walker": json.dumps({"format": "td3walker-policy-1", "hidden_sizes": []})})
    with pytest.raises(PolicyFileError, match="corrupt policy"):
        load_policy(tmp_path / "meta.safetensors")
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
    assert result.min <= result.mean <= result.max
    assert 0.0 <= result.fall_rate <= 1.0
    for ret, fell in zip(result.returns, result.fell):
        if fell:
            assert ret < -90  # the true -100 of a fall is in the return, never the training -1
    again = evaluate(policy, "BipedalWalker-v3", episodes=3, seed=11)
    assert again.returns == result.returns  # deterministic given the seeds

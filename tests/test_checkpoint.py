import json
import os

import jax
import numpy as np
import pytest

from td3walker import checkpoint, td3
from td3walker import replay as replay_lib
from td3walker.config import AlgorithmConfig
from td3walker.errors import CheckpointError, StorageError


def pendulum_spec(**algorithm):
    return td3.TD3Spec.from_config(AlgorithmConfig(**algorithm), 3, 1, (-2.0,), (2.0,))


def trained_state(rng, capacity=300, n=200):
    spec = pendulum_spec(hidden_width=8, batch_size=16)
    state = td3.init(spec, jax.random.PRNGKey(0))
    chunk = replay_lib.Batch(rng.standard_normal((n, 3)).astype(np.float32), rng.uniform(-2, 2, (n, 1)).astype(np.float32),
                             rng.standard_normal(n).astype(np.float32), rng.standard_normal((n, 3)).astype(np.float32),
                             np.zeros(n, np.float32))
    replay = replay_lib.add(replay_lib.empty(capacity, 3, 1), chunk, n)
    state, _ = td3.run_updates(spec, state, replay, 3, 8)
    return spec, state, replay


def test_round_trip_restores_every_array(tmp_path):
    rng = np.random.default_rng(0)
    spec, state, replay = trained_state(rng)
    loop = {"env_steps": 200, "numpy_rng": rng.bit_generator.state}
    arrays = {"actions": rng.standard_normal((7, 1)).astype(np.float32)}
    path = checkpoint.save(tmp_path / "c.safetensors", state, replay, loop, arrays)
    template = td3.init(spec, jax.random.PRNGKey(99))
    restored, restored_replay, restored_loop, restored_arrays = checkpoint.load(path, template, 300)
    np.testing.assert_array_equal(restored_arrays["actions"], arrays["actions"])
    assert len(jax.tree.leaves(state)) == len(jax.tree.leaves(restored)) == len(jax.tree.leaves(template))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert np.asarray(a).dtype == np.asarray(b).dtype
    for a, b in zip(replay, restored_replay):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert restored_loop == loop
    assert int(restored.updates) == 6 and int(restored.actor_updates) == 3


def test_bad_checkpoints_are_clear_errors(tmp_path):
    rng = np.random.default_rng(1)
    spec, state, replay = trained_state(rng)
    path = checkpoint.save(tmp_path / "c.safetensors", state, replay, {})
    template = td3.init(spec, jax.random.PRNGKey(0))
    with pytest.raises(CheckpointError, match="not found"):
        checkpoint.load(tmp_path / "none.safetensors", template, 300)
    truncated = tmp_path / "t.safetensors"
    truncated.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        checkpoint.load(truncated, template, 300)
    with pytest.raises(CheckpointError, match="replay capacity 300 is above the config's 299"):
        checkpoint.load(path, template, 299)
    from safetensors.numpy import save_file
    for meta, message in (({"format": "td3walker-checkpoint-1", "replay_capacity": 300}, "missing loop"),
                          ([1], "not a td3walker checkpoint")):
        odd = tmp_path / "odd.safetensors"
        save_file({"x": np.zeros(1, np.float32)}, str(odd), metadata={"td3walker": json.dumps(meta)})
        with pytest.raises(CheckpointError, match=message):
            checkpoint.load(odd, template, 300)
        with pytest.raises(CheckpointError, match=message):
            checkpoint.read_loop_state(odd)
    with pytest.raises(CheckpointError, match="missing loop.env_steps"):
        checkpoint.read_loop_state(path)  # saved above with an empty loop state
    wider = td3.init(pendulum_spec(hidden_width=16), jax.random.PRNGKey(0))
    with pytest.raises(CheckpointError, match="wrong shape"):
        checkpoint.load(path, wider, 300)
    from safetensors import safe_open
    from safetensors.numpy import load_file
    with safe_open(str(path), framework="numpy") as f:
        metadata = f.metadata()
    tensors = load_file(str(path))
    tensors["replay.size"] = np.zeros(2, np.int32)  # a count that is not one number
    save_file(tensors, str(tmp_path / "sizes.safetensors"), metadata=metadata)
    for capacity in (300, 400):  # as it is, and grown by a branch
        with pytest.raises(CheckpointError, match="replay 'size' is missing or has the wrong shape"):
            checkpoint.load(tmp_path / "sizes.safetensors", template, capacity)


def test_write_is_atomic(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    spec, state, replay = trained_state(rng)
    path = checkpoint.save(tmp_path / "c.safetensors", state, replay, {"env_steps": 1})
    good = path.read_bytes()

    real_fsync, calls = os.fsync, []

    def crash(fd):  # the disk fills as the new checkpoint's data is made durable
        calls.append(fd)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("td3walker.files.os.fsync", crash)
    with pytest.raises(StorageError, match=f"cannot write {path}: No space left on device"):
        checkpoint.save(path, state, replay, {"env_steps": 2})
    monkeypatch.setattr("td3walker.files.os.fsync", real_fsync)
    assert calls and path.read_bytes() == good  # the checkpoint before is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.safetensors"]  # and nothing half-written is left
    # a write that succeeds keeps the one before beside it
    checkpoint.save(path, state, replay, {"env_steps": 3})
    assert (tmp_path / checkpoint.PREVIOUS_NAME).read_bytes() == good
    assert checkpoint.read_loop_state(path)["env_steps"] == 3

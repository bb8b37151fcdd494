"""FORK (algorithm.fork_model_width > 0): the dynamics model, the forward-looking actor loss
against numpy, the loss gate, the fading weight, and a run that resumes exactly."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import td3walker
from td3walker import TD3Config, networks, td3
from td3walker import replay as replay_lib
from td3walker.errors import ConfigError
from td3walker.loop import fork_weight

from test_td3_equations import ACT, BATCH, OBS, critic_i, make_spec, np_actor, np_mlp, np_q, to_np

MODEL_WIDTH = 12


@pytest.fixture
def rng():
    return np.random.default_rng(99)


@pytest.fixture
def fork_state():
    return td3.init(make_spec(fork_width=MODEL_WIDTH), jax.random.PRNGKey(7))


def np_model(model, obs, act):
    return np_mlp(to_np(model), np.concatenate([obs, act], axis=1))[0]


def test_fork_adds_a_model_and_leaves_the_td3_networks_as_they_were(fork_state):
    plain = td3.init(make_spec(), jax.random.PRNGKey(7))
    assert plain.fork is None
    for name in ("actor", "critic", "actor_target", "critic_target", "key"):
        for a, b in zip(jax.tree.leaves(getattr(plain, name)), jax.tree.leaves(getattr(fork_state, name))):
            np.testing.assert_array_equal(a, b)
    shapes = [layer["w"].shape for layer in fork_state.fork.model]
    assert shapes == [(OBS + ACT, MODEL_WIDTH), (MODEL_WIDTH, MODEL_WIDTH), (MODEL_WIDTH, OBS)]
    assert not np.isfinite(fork_state.fork.model_loss)  # the gate is closed until the model has learned


def test_model_loss_is_the_masked_squared_error(fork_state, rng):
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (BATCH, ACT)).astype(np.float32)
    next_obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    terminal = (rng.random(BATCH) < 0.3).astype(np.float32)
    got = td3.model_loss(fork_state.fork.model, obs, act, next_obs, terminal)
    err = (np_model(fork_state.fork.model, obs, act) - next_obs) * (1 - terminal)[:, None]
    np.testing.assert_allclose(got, np.mean(err ** 2), rtol=1e-5)


def test_fork_actor_loss_against_numpy(fork_state, rng):
    spec = make_spec(fork_width=MODEL_WIDTH)
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    weight = 0.7
    got = td3.fork_actor_loss(spec, fork_state.actor, fork_state.critic, fork_state.fork.model, obs, weight)
    actor, q1 = to_np(fork_state.actor), critic_i(fork_state.critic, 0)
    s0, a0 = obs, np_actor(actor, obs)
    s1 = np_model(fork_state.fork.model, s0, a0)
    a1 = np_actor(actor, s1)
    s2 = np_model(fork_state.fork.model, s1, a1)
    a2 = np_actor(actor, s2)
    expected = -(np_q(q1, s0, a0).mean() + weight * (np_q(q1, s1, a1).mean() + 0.5 * np_q(q1, s2, a2).mean()))
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
    # weight 0 is eq. (4) itself
    np.testing.assert_allclose(td3.fork_actor_loss(spec, fork_state.actor, fork_state.critic, fork_state.fork.model,
                                                   obs, 0.0),
                               td3.actor_loss(spec, fork_state.actor, fork_state.critic, obs), rtol=1e-6)


def test_fork_gradient_holds_the_predicted_states_fixed(fork_state, rng):
    """The gradient is eq. (4)'s gradient at s, plus weight (and weight / 2) times eq. (4)'s
    gradient at the predicted states s1 and s2 taken as data."""
    spec = make_spec(fork_width=MODEL_WIDTH)
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    weight = 0.4
    model = fork_state.fork.model
    grad = jax.grad(td3.fork_actor_loss, argnums=1)(spec, fork_state.actor, fork_state.critic, model, obs, weight)
    scale, offset = jnp.asarray(spec.scale), jnp.asarray(spec.offset)
    step = lambda s: networks.mlp(model, jnp.concatenate([s, networks.actor_apply(fork_state.actor, s, scale, offset)], -1))  # noqa: E731
    s1 = step(obs)
    s2 = step(s1)
    plain = lambda s: jax.grad(td3.actor_loss, argnums=1)(spec, fork_state.actor, fork_state.critic, s)  # noqa: E731
    expected = jax.tree.map(lambda g0, g1, g2: g0 + weight * g1 + 0.5 * weight * g2, plain(obs), plain(s1), plain(s2))
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(expected)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def fork_batch(rng):
    return replay_lib.Batch(rng.standard_normal((BATCH, OBS)).astype(np.float32),
                            rng.uniform(-1, 1, (BATCH, ACT)).astype(np.float32),
                            rng.standard_normal(BATCH).astype(np.float32),
                            rng.standard_normal((BATCH, OBS)).astype(np.float32), np.zeros(BATCH, np.float32))


@pytest.mark.parametrize("model_loss, counts", [(0.5, False), (0.021, False), (0.019, True), (0.01, True)])
def test_model_terms_count_only_once_the_model_loss_is_below_the_gate(fork_state, rng, model_loss, counts):
    spec = make_spec(fork_width=MODEL_WIDTH)
    batch = fork_batch(rng)
    state = fork_state._replace(fork=fork_state.fork._replace(model_loss=jnp.float32(model_loss)))
    with_fork, _ = td3.actor_and_target_update(spec, state, batch, 1.0)
    weight_zero, _ = td3.actor_and_target_update(spec, state, batch, 0.0)
    same = all(np.allclose(a, b, rtol=0, atol=0) for a, b in
               zip(jax.tree.leaves(with_fork.actor), jax.tree.leaves(weight_zero.actor)))
    assert same != counts


def test_critic_update_also_steps_the_model(fork_state, rng):
    spec = make_spec(fork_width=MODEL_WIDTH)
    batch = fork_batch(rng)
    batch = batch._replace(next_obs=0.5 * batch.obs + 0.1)  # a dynamics the model can learn
    eps = np.zeros((BATCH, ACT), np.float32)
    loss = lambda model: td3.model_loss(model, batch.obs, batch.action, batch.next_obs, batch.terminal)  # noqa: E731
    before = loss(fork_state.fork.model)
    state = fork_state
    for _ in range(100):
        previous = state.fork.model
        state, _, _ = td3.critic_update(spec, state, batch, eps)
    np.testing.assert_allclose(state.fork.model_loss, loss(previous), rtol=1e-6)  # the loss of the step taken
    assert loss(state.fork.model) < 0.5 * before


def test_fork_weight_fades_with_the_recent_returns():
    assert fork_weight([], 300.0) == 1.0
    assert fork_weight([-100.0, -50.0], 300.0) == 1.0
    assert fork_weight([150.0, 150.0], 300.0) == pytest.approx(0.5)
    assert fork_weight([280.0, 320.0], 300.0) == 0.0


def test_fork_config_is_checked():
    with pytest.raises(ConfigError, match="algorithm.fork_model_width"):
        TD3Config.from_dict({"algorithm": {"fork_model_width": -1}})
    with pytest.raises(ConfigError, match="algorithm.fork_fade_return"):
        TD3Config.from_dict({"algorithm": {"fork_fade_return": 0}})


def tensorboard_tags(run_dir):
    """Scalar tags in a run's TensorBoard events (TFRecord framing, tensorboardX's Event proto)."""
    import struct

    from tensorboardX.proto import event_pb2

    tags = set()
    for path in (run_dir / "tb").iterdir():
        data = path.read_bytes()
        at = 0
        while at + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            tags.update(value.tag for value in event.summary.value)
            at += 12 + length + 4
    return tags


def test_a_fork_run_checkpoints_and_logs_its_model(tmp_path):
    config = TD3Config.from_dict({
        "env": {"id": "Pendulum-v1"},
        "algorithm": {"hidden_width": 32, "learning_starts": 300, "batch_size": 64, "fork_model_width": 32},
        "training": {"total_steps": 1200, "eval_every": 0, "checkpoint_every": 0},
    })
    result = td3walker.train(config, tmp_path / "run", tensorboard=True)
    assert result.updates == 900 and result.actor_updates == 450
    assert {"losses/fork_model", "fork/weight", "losses/critic"} <= tensorboard_tags(tmp_path / "run")
    from safetensors.numpy import load_file

    stored = load_file(str(tmp_path / "run" / "checkpoint.safetensors"))
    model = [name for name in stored if name.startswith("learner.fork.model[")]
    assert len(model) == 6  # three layers, w and b
    assert np.isfinite(stored["learner.fork.model_loss"]) and stored["learner.fork.model_loss"] < 10

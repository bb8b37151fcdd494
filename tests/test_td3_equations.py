"""Equations (1)-(6) against an independent numpy computation on random inputs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from td3walker import networks, td3
from td3walker import replay as replay_lib
from td3walker.config import AlgorithmConfig

OBS, ACT, WIDTH, BATCH = 5, 3, 16, 32
LOW = np.array([-1.0, -2.0, 0.0], np.float32)
HIGH = np.array([1.0, 2.0, 3.0], np.float32)


def make_spec(**kw):
    algorithm = AlgorithmConfig(**dict(dict(hidden_width=WIDTH, hidden_depth=2, batch_size=BATCH), **kw))
    return td3.TD3Spec.from_config(algorithm, OBS, ACT, LOW, HIGH)


def test_spec_takes_every_hyperparameter_from_the_config_by_name():
    algorithm = AlgorithmConfig(gamma=0.9, tau=0.02, actor_lr=3e-4, critic_lr=2e-3, batch_size=64, target_noise=0.3,
                                target_noise_clip=0.4, policy_delay=3, hidden_width=17, hidden_depth=3,
                                critic_layer_norm=True, actor_layer_norm=True, learning_starts=500, updates_per_step=2.0,
                                lr_decay_from=1000, lr_decay_steps=600, lr_final_fraction=0.25)
    spec = td3.TD3Spec.from_config(algorithm, OBS, ACT, LOW, HIGH)
    names = [f.name for f in dataclasses.fields(td3.TD3Spec)
             if f.name not in ("obs_dim", "act_dim", "action_low", "action_high")]
    for name in names:  # each set here to other than its default, so each is seen to come through
        assert getattr(spec, name) == getattr(algorithm, name) != getattr(AlgorithmConfig(), name), name
    assert (spec.obs_dim, spec.act_dim, spec.action_low, spec.action_high) == (OBS, ACT, tuple(LOW), tuple(HIGH))


def to_np(tree):
    return jax.tree.map(np.asarray, tree)


def np_layer_norm(z):
    return (z - z.mean(axis=-1, keepdims=True)) / np.sqrt(z.var(axis=-1, keepdims=True) + 1e-5)


def np_mlp(layers, x, normalise=False):
    """Forward pass in float64 numpy; returns output and the hidden pre-activations
    (``normalise``: each hidden layer's, after a layer norm)."""
    pre = []
    for layer in layers[:-1]:
        z = x @ np.float64(layer["w"]) + np.float64(layer["b"])
        if normalise:
            z = np_layer_norm(z)
        pre.append(z)
        x = np.maximum(z, 0)
    return x @ np.float64(layers[-1]["w"]) + np.float64(layers[-1]["b"]), pre


def np_actor(layers, obs, normalise=False):
    out, _ = np_mlp(layers, obs, normalise)
    return np.tanh(out) * (HIGH - LOW) / 2 + (HIGH + LOW) / 2


def critic_i(critic, i):
    return [{"w": np.asarray(l["w"][i]), "b": np.asarray(l["b"][i])} for l in critic]


def np_q(layers, obs, act, normalise=False):
    return np_mlp(layers, np.concatenate([obs, act], axis=1), normalise)[0][:, 0]


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def state():
    return td3.init(make_spec(), jax.random.PRNGKey(7))


def test_targets_equal_online_networks_at_init(state):
    for online, target in ((state.actor, state.actor_target), (state.critic, state.critic_target)):
        for a, b in zip(jax.tree.leaves(online), jax.tree.leaves(target)):
            np.testing.assert_array_equal(a, b)
    # the twin critics are two different networks
    assert not np.allclose(state.critic[0]["w"][0], state.critic[0]["w"][1])


def test_eq1_target_action_smoothing(state, rng):
    spec = make_spec(target_noise_clip=0.5)
    next_obs = rng.standard_normal((BATCH, OBS)).astype(np.float32) * 3
    eps = rng.standard_normal((BATCH, ACT)).astype(np.float32)  # often beyond the clip
    got = np.asarray(td3.target_actions(spec, state.actor_target, next_obs, eps))
    scale = (HIGH - LOW) / 2
    expected = np.clip(np_actor(to_np(state.actor_target), next_obs) + np.clip(eps, -0.5, 0.5) * scale, LOW, HIGH)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert np.all(got >= LOW) and np.all(got <= HIGH)


def test_eq1_noise_is_independent_per_dimension_and_has_sigma():
    draws = np.asarray(td3.smoothing_noise(make_spec(target_noise=0.2), jax.random.PRNGKey(3), (65536, ACT)))
    # per dimension, standard errors 0.0008 (mean), 0.0006 (std) and 0.004 (correlation): 4-5 of them
    np.testing.assert_array_less(np.abs(draws.mean(axis=0)), 0.004)
    np.testing.assert_array_less(np.abs(draws.std(axis=0) - 0.2), 0.003)
    corr = np.corrcoef(draws.T)
    assert np.all(np.abs(corr[np.triu_indices(ACT, 1)]) < 0.02)


def test_eq2_clipped_double_q_target(state, rng):
    spec = make_spec(gamma=0.97)
    reward = rng.standard_normal(BATCH).astype(np.float32)
    terminal = (rng.random(BATCH) < 0.3).astype(np.float32)
    next_obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    next_action = rng.uniform(LOW, HIGH, (BATCH, ACT)).astype(np.float32)
    # make the target critics differ from each other and from the online ones
    critic_target = jax.tree.map(lambda x: x + 0.1 * jnp.asarray(rng.standard_normal(x.shape), jnp.float32),
                                 state.critic_target)
    got = np.asarray(td3.td_targets(spec, critic_target, reward, terminal, next_obs, next_action))
    q1 = np_q(critic_i(critic_target, 0), next_obs, next_action)
    q2 = np_q(critic_i(critic_target, 1), next_obs, next_action)
    expected = reward + 0.97 * (1 - terminal) * np.minimum(q1, q2)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[terminal == 1], reward[terminal == 1], rtol=1e-6)


def test_eq3_critic_loss_and_gradient(state, rng):
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    act = rng.uniform(LOW, HIGH, (BATCH, ACT)).astype(np.float32)
    y = rng.standard_normal(BATCH).astype(np.float32) * 5
    (loss, _), grads = jax.value_and_grad(td3.critic_loss, has_aux=True)(state.critic, obs, act, y)
    expected_loss = 0.0
    for i in range(2):
        layers = critic_i(state.critic, i)
        x = np.concatenate([obs, act], axis=1)
        q, pre = np_mlp(layers, x)
        err = q[:, 0] - y
        expected_loss += np.mean(err ** 2)
        # gradient of critic i's own MSE w.r.t. its output layer: 2/N * h^T err and 2/N * sum err
        h = np.maximum(pre[-1], 0)
        np.testing.assert_allclose(grads[-1]["w"][i][:, 0], 2 / BATCH * h.T @ err, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(grads[-1]["b"][i][0], 2 / BATCH * err.sum(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(loss, expected_loss, rtol=1e-5)


def np_dq_da(layers, obs, act):
    """dQ/da for a ReLU MLP critic, by hand."""
    x = np.concatenate([obs, act], axis=1)
    _, pre = np_mlp(layers, x)
    g = np.broadcast_to(np.float64(layers[-1]["w"][:, 0]), (len(x), layers[-1]["w"].shape[0]))
    for layer, z in zip(reversed(layers[:-1]), reversed(pre)):
        g = (g * (z > 0)) @ np.float64(layer["w"]).T
    return g[:, OBS:]


def test_eq4_actor_ascends_q1(state, rng):
    spec = make_spec()
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    loss, grads = jax.value_and_grad(td3.actor_loss, argnums=1)(spec, state.actor, state.critic, obs)
    actor = to_np(state.actor)
    act = np_actor(actor, obs)
    q1_layers = critic_i(state.critic, 0)
    np.testing.assert_allclose(loss, -np_q(q1_layers, obs, act).mean(), rtol=1e-5, atol=1e-6)
    # chain rule to the actor's output bias: -1/N sum dQ1/da * scale * (1 - tanh^2)
    pre_tanh, _ = np_mlp(actor, obs)
    dq = np_dq_da(q1_layers, obs, act)
    expected_bias_grad = -(dq * (HIGH - LOW) / 2 * (1 - np.tanh(pre_tanh) ** 2)).mean(axis=0)
    np.testing.assert_allclose(grads[-1]["b"], expected_bias_grad, rtol=1e-4, atol=1e-6)
    # Q2 plays no part in the actor's loss
    zero_q2 = jax.tree.map(lambda x: x.at[1].set(0.0), state.critic)
    np.testing.assert_allclose(td3.actor_loss(spec, state.actor, zero_q2, obs), loss, rtol=1e-6)


def test_eq5_eq6_polyak(rng):
    online = [{"w": rng.standard_normal((3, 4)).astype(np.float32), "b": rng.standard_normal(4).astype(np.float32)}]
    target = [{"w": rng.standard_normal((3, 4)).astype(np.float32), "b": rng.standard_normal(4).astype(np.float32)}]
    got = td3.polyak(online, target, 0.3)
    for key in ("w", "b"):
        np.testing.assert_allclose(got[0][key], 0.3 * online[0][key] + 0.7 * target[0][key], rtol=1e-6)


def filled_replay(rng, n=500):
    replay = replay_lib.empty(1000, OBS, ACT)
    chunk = replay_lib.Batch(rng.standard_normal((n, OBS)).astype(np.float32),
                             rng.uniform(LOW, HIGH, (n, ACT)).astype(np.float32),
                             rng.standard_normal(n).astype(np.float32),
                             rng.standard_normal((n, OBS)).astype(np.float32),
                             (rng.random(n) < 0.1).astype(np.float32))
    return replay_lib.add(replay, chunk, n)


def test_a_group_is_policy_delay_critic_updates_then_the_actor_and_targets_by_exactly_tau(state, rng):
    """The delayed policy update: the critics move on every update, the actor and the targets
    (eqs. 4-6) once per group, after the critics' last update and on its batch."""
    spec = make_spec(policy_delay=3, tau=0.05)
    replay = filled_replay(rng)
    batches = [replay_lib.sample(replay, jax.random.PRNGKey(i), BATCH) for i in range(3)]
    eps = [td3.smoothing_noise(spec, jax.random.PRNGKey(10 + i), (BATCH, ACT)) for i in range(3)]
    got, (critic_sum, _, _) = jax.jit(lambda s: td3.update_group(spec, s, batches, eps))(state)
    want, want_sum = state, 0.0
    for batch, noise in zip(batches, eps):
        before = want
        want, loss, _ = td3.critic_update(spec, want, batch, noise)
        want_sum += float(loss)
        assert not np.allclose(want.critic[0]["w"], before.critic[0]["w"])  # each critic update moves them
        for a, b in zip(jax.tree.leaves((want.actor, want.actor_target, want.critic_target)),
                        jax.tree.leaves((before.actor, before.actor_target, before.critic_target))):
            np.testing.assert_array_equal(a, b)  # the actor and targets wait
    critics_done = want
    want, _ = td3.actor_and_target_update(spec, want, batches[-1])
    assert (int(got.updates), int(got.actor_updates)) == (3, 1)
    np.testing.assert_allclose(critic_sum, want_sum, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(got[:6]), jax.tree.leaves(want[:6])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for new, old_t, new_t in ((got.actor, state.actor_target, got.actor_target),
                              (critics_done.critic, state.critic_target, got.critic_target)):
        for n_, o_, t_ in zip(jax.tree.leaves(new), jax.tree.leaves(old_t), jax.tree.leaves(new_t)):
            np.testing.assert_allclose(t_, 0.05 * np.asarray(n_) + 0.95 * np.asarray(o_), rtol=1e-5, atol=1e-7)


def test_critic_step_reduces_td_error_on_a_fixed_batch(state, rng):
    spec = make_spec()
    replay = filled_replay(rng)
    batch = replay_lib.sample(replay, jax.random.PRNGKey(1), BATCH)
    key = jax.random.PRNGKey(2)
    eps = td3.smoothing_noise(spec, key, batch.action.shape)
    y = td3.td_targets(spec, state.critic_target, batch.reward, batch.terminal, batch.next_obs,
                       td3.target_actions(spec, state.actor_target, batch.next_obs, eps))
    loss_before, _ = td3.critic_loss(state.critic, batch.obs, batch.action, y)
    # the same batch and smoothing noise each step; no actor update keeps the targets fixed
    step = jax.jit(lambda s: td3.critic_update(make_spec(critic_lr=1e-2), s, batch, eps)[0])
    s = state
    for _ in range(50):
        s = step(s)
    loss_after, _ = td3.critic_loss(s.critic, batch.obs, batch.action, y)
    assert float(loss_after) < 0.5 * float(loss_before)


def test_the_first_steps_are_adams_at_each_networks_own_learning_rate(rng):
    """Adam's first step moves every parameter with a gradient by its learning rate (m/sqrt(v) = sign(g)):
    the critics by critic_lr, the actor by actor_lr, each with its own optimiser."""
    spec = make_spec(actor_lr=3e-4, critic_lr=2e-3, policy_delay=1)
    fresh = td3.init(spec, jax.random.PRNGKey(7))
    batch = replay_lib.sample(filled_replay(rng), jax.random.PRNGKey(1), BATCH)
    eps = td3.smoothing_noise(spec, jax.random.PRNGKey(2), batch.action.shape)
    after_critic = jax.jit(lambda s: td3.critic_update(spec, s, batch, eps)[0])(fresh)
    after_actor = jax.jit(lambda s: td3.actor_and_target_update(spec, s, batch)[0])(after_critic)
    for before, after, lr in ((fresh.critic, after_critic.critic, 2e-3), (after_critic.actor, after_actor.actor, 3e-4)):
        steps = np.concatenate([np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).ravel()
                                for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(before))])
        moved = steps[steps > 0]
        assert moved.size > 0.9 * steps.size  # nearly every parameter has a gradient
        np.testing.assert_allclose(moved, lr, rtol=0.02)  # |g| >> Adam's eps: the step is lr to 2%
    for a, b in zip(jax.tree.leaves(after_critic.actor), jax.tree.leaves(fresh.actor)):
        np.testing.assert_array_equal(a, b)  # a critic update leaves the actor
    # and each step descends its loss: eq. (3)'s to the same target, eq. (4)'s on the same batch
    next_action = td3.target_actions(spec, fresh.actor_target, batch.next_obs, eps)
    y = td3.td_targets(spec, fresh.critic_target, batch.reward, batch.terminal, batch.next_obs, next_action)
    assert td3.critic_loss(after_critic.critic, batch.obs, batch.action, y)[0] < \
        td3.critic_loss(fresh.critic, batch.obs, batch.action, y)[0]
    assert td3.actor_loss(spec, after_actor.actor, after_critic.critic, batch.obs) < \
        td3.actor_loss(spec, after_critic.actor, after_critic.critic, batch.obs)


def test_the_learning_rates_fall_linearly_from_lr_decay_from_and_then_stay():
    spec = make_spec(learning_starts=1000, updates_per_step=2.0, lr_decay_from=5000, lr_decay_steps=4000,
                     lr_final_fraction=0.25)
    updates = np.array([0, 7000, 8000, 8002, 12000, 16000, 20000, 10**6])
    env_steps = 1000 + updates / 2.0  # the env step each update count belongs to
    expected = np.interp(env_steps, [5000, 9000], [1.0, 0.25])  # 1 before 5000, 0.25 after 9000
    got = [float(td3.lr_fraction(spec, jnp.int32(u))) for u in updates]
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    assert got[:3] == [1.0, 1.0, 1.0] and got[-1] == 0.25


def test_a_scheduled_step_is_adams_at_the_learning_rate_in_force(rng):
    """Adam's first step moves each parameter by its learning rate: with a schedule, by the rate in
    force at the state's update count; before the fall begins, the same step as without a schedule."""
    batch = replay_lib.sample(filled_replay(rng), jax.random.PRNGKey(1), BATCH)
    plain = make_spec(actor_lr=3e-4, critic_lr=2e-3, policy_delay=1, learning_starts=100)
    spec = dataclasses.replace(plain, lr_decay_from=1100, lr_decay_steps=2000, lr_final_fraction=0.1)
    eps = td3.smoothing_noise(spec, jax.random.PRNGKey(2), batch.action.shape)

    def one_group(spec, updates):
        fresh = td3.init(spec, jax.random.PRNGKey(7))._replace(updates=jnp.int32(updates))
        after_critic = td3.critic_update(spec, fresh, batch, eps)[0]
        return fresh, after_critic, td3.actor_and_target_update(spec, after_critic, batch)[0]

    for updates, fraction in ((2000, 0.55), (2999, 0.1)):  # env steps 2100 (halfway) and 3099 (past the fall)
        fresh, after_critic, after_actor = one_group(spec, updates)
        for before, after, lr in ((fresh.critic, after_critic.critic, 2e-3),
                                  (after_critic.actor, after_actor.actor, 3e-4)):
            steps = np.concatenate([np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).ravel()
                                    for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(before))])
            np.testing.assert_allclose(steps[steps > 0], lr * fraction, rtol=0.02)
    for a, b in zip(jax.tree.leaves(one_group(spec, 999)), jax.tree.leaves(one_group(plain, 999))):
        np.testing.assert_array_equal(a, b)  # env step 1099: the fall has not begun


def test_a_schedule_before_its_fall_differs_from_none_only_by_rounding(rng):
    """Compiled in run_updates' loop, a schedule's multiply by 1 changes how XLA fuses Adam's step:
    the numbers part from the plain recipe's at rounding level (so a from-scratch run with a schedule
    drifts off like another seed; a branch at the fall is the paired comparison), and no further."""
    replay = filled_replay(rng)
    plain = make_spec(hidden_width=64, policy_delay=2, learning_starts=100)
    scheduled = dataclasses.replace(plain, lr_decay_from=10**7, lr_decay_steps=10**6, lr_final_fraction=0.1)

    def ten_groups(spec):
        start = td3.init(spec, jax.random.PRNGKey(3))
        return start, jax.jit(lambda s, r: td3.run_updates(spec, s, r, 10, 20))(start, replay)[0]

    start, after_plain = ten_groups(plain)
    _, after_scheduled = ten_groups(scheduled)
    moved = max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
                for a, b in zip(jax.tree.leaves(after_plain.critic), jax.tree.leaves(start.critic)))
    assert moved > 1e-3  # 20 critic steps at 1e-3 moved the weights
    for a, b in zip(jax.tree.leaves(after_plain), jax.tree.leaves(after_scheduled)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)


def test_run_updates_counts_exactly(state, rng):
    spec = make_spec(policy_delay=2)
    replay = filled_replay(rng)
    s, metrics = jax.jit(lambda s, r, n: td3.run_updates(spec, s, r, n, 40))(state, replay, 18)
    assert int(s.updates) == 36 and int(s.actor_updates) == 18
    assert np.isfinite(float(metrics.critic_loss))
    s, _ = jax.jit(lambda s, r, n: td3.run_updates(spec, s, r, n, 40))(state, replay, 25)  # capped by max_updates
    assert int(s.updates) == 40 and int(s.actor_updates) == 20


@pytest.mark.parametrize("delay, groups", [(2, 3), (3, 2), (1, 4), (5, 1), (2, 0)])
def test_run_updates_is_groups_on_fresh_batches_and_noise(state, rng, delay, groups):
    """A chunk of updates equals update_group() applied in turn to the chunk's declared random
    draws: a fresh uniform batch and fresh smoothing noise for every critic update."""
    spec = make_spec(policy_delay=delay)
    replay = filled_replay(rng)
    max_count = (groups + 1) * delay
    got, metrics = jax.jit(lambda s, r: td3.run_updates(spec, s, r, groups, max_count))(state, replay)
    _, sample_key, noise_key = jax.random.split(state.key, 3)
    indices = replay_lib.sample_indices(replay, sample_key, (max_count, BATCH))
    eps = td3.smoothing_noise(spec, noise_key, (max_count, BATCH, ACT))
    assert len({tuple(np.asarray(row)) for row in indices}) == max_count
    assert int(np.asarray(indices).max()) < int(replay.size)
    want, critic_losses, actor_losses, q_means = state, [], [], []
    for g in range(groups):
        rows = range(g * delay, (g + 1) * delay)
        want, (c_sum, a_loss, q_sum) = td3.update_group(
            spec, want, [replay_lib.gather(replay, indices[i]) for i in rows], [eps[i] for i in rows])
        critic_losses.append(float(c_sum) / delay)
        actor_losses.append(float(a_loss))
        q_means.append(float(q_sum) / delay)
    if groups:  # what the logs show: means
        np.testing.assert_allclose(metrics.critic_loss, np.mean(critic_losses), rtol=1e-4)
        np.testing.assert_allclose(metrics.q_mean, np.mean(q_means), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(metrics.actor_loss, np.mean(actor_losses), rtol=1e-4, atol=1e-6)
    for a, b in zip(jax.tree.leaves(got[:6]), jax.tree.leaves(want[:6])):  # networks, targets, optimisers
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert (int(got.updates), int(got.actor_updates)) == (groups * delay, groups)
    assert not np.allclose(eps[0], eps[1])
    # the key moves on, so the next chunk draws new batches and noise
    assert not np.array_equal(np.asarray(got.key), np.asarray(state.key))
    _, next_sample_key, _ = jax.random.split(got.key, 3)
    next_indices = replay_lib.sample_indices(replay, next_sample_key, (max_count, BATCH))
    assert not np.array_equal(next_indices, indices)


def test_twin_critic_is_two_independent_mlps(state, rng):
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    act = rng.uniform(LOW, HIGH, (BATCH, ACT)).astype(np.float32)
    q = np.asarray(networks.twin_critic_apply(state.critic, obs, act))
    for i in range(2):
        np.testing.assert_allclose(q[i], np_q(critic_i(state.critic, i), obs, act), rtol=1e-5, atol=1e-5)


def test_layer_normed_critics_in_the_target_the_loss_and_the_actor_loss(state, rng):
    """algorithm.critic_layer_norm: every hidden layer of both critics (online and target) is
    normalised before its ReLU, in eq. (2)'s target, eq. (3)'s loss and eq. (4)'s Q1."""
    spec = make_spec(critic_layer_norm=True)
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32) * 3
    act = rng.uniform(LOW, HIGH, (BATCH, ACT)).astype(np.float32)
    reward = rng.standard_normal(BATCH).astype(np.float32)
    terminal = (rng.random(BATCH) < 0.3).astype(np.float32)
    q = [np_q(critic_i(state.critic, i), obs, act, normalise=True) for i in range(2)]
    plain = np_q(critic_i(state.critic, 0), obs, act)
    assert not np.allclose(q[0], plain, atol=1e-3)  # the norm changes Q at all

    got = np.asarray(td3.td_targets(spec, state.critic, reward, terminal, obs, act))
    np.testing.assert_allclose(got, reward + spec.gamma * (1 - terminal) * np.minimum(*q), rtol=1e-5, atol=1e-5)

    y = rng.standard_normal(BATCH).astype(np.float32)
    loss, q1_mean = td3.critic_loss(state.critic, obs, act, y, spec.critic_layer_norm)
    np.testing.assert_allclose(loss, sum(np.mean((qi - y) ** 2) for qi in q), rtol=1e-5)
    np.testing.assert_allclose(q1_mean, q[0].mean(), rtol=1e-5, atol=1e-6)

    mu = np_actor(to_np(state.actor), obs)
    expected = -np_q(critic_i(state.critic, 0), obs, mu.astype(np.float32), normalise=True).mean()
    np.testing.assert_allclose(td3.actor_loss(spec, state.actor, state.critic, obs), expected, rtol=1e-5, atol=1e-6)

    # critic_update uses them: test_critic_update_is_eqs_1_to_3_on_the_target_networks[True]


def test_a_layer_normed_actor_in_eq1s_target_action_and_eq4s_loss(state, rng):
    """algorithm.actor_layer_norm: every hidden layer of the actor (online and target) is normalised
    before its ReLU, in eq. (1)'s target action and eq. (4)'s loss; the critics stay plain."""
    spec = make_spec(actor_layer_norm=True)
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32) * 3
    normed = np_actor(to_np(state.actor_target), obs, normalise=True)
    assert not np.allclose(normed, np_actor(to_np(state.actor_target), obs), atol=1e-3)  # the norm changes mu

    eps = rng.standard_normal((BATCH, ACT)).astype(np.float32)
    got = np.asarray(td3.target_actions(spec, state.actor_target, obs, eps))
    expected = np.clip(normed + np.clip(eps, -spec.target_noise_clip, spec.target_noise_clip) * (HIGH - LOW) / 2,
                       LOW, HIGH)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)

    mu = np_actor(to_np(state.actor), obs, normalise=True)
    expected = -np_q(critic_i(state.critic, 0), obs, mu.astype(np.float32)).mean()
    np.testing.assert_allclose(td3.actor_loss(spec, state.actor, state.critic, obs), expected, rtol=1e-5, atol=1e-6)


def test_layer_norm_and_its_written_out_gradient_against_numpy(rng):
    """networks.layer_norm's value against numpy's, and its custom gradient against float64
    central differences of numpy's layer norm, on random rows of two scales."""
    x = (rng.standard_normal((6, 9)) * rng.choice([0.1, 5.0], (6, 1)) + 2.0).astype(np.float32)
    weights = rng.standard_normal((6, 9))
    np.testing.assert_allclose(networks.layer_norm(jnp.asarray(x)), np_layer_norm(np.float64(x)), atol=1e-5)

    got = np.asarray(jax.grad(lambda z: (networks.layer_norm(z) * jnp.asarray(weights, jnp.float32)).sum())(x))
    h, expected = 1e-6, np.zeros_like(weights)
    for index in np.ndindex(x.shape):
        step = np.zeros_like(weights)
        step[index] = h
        expected[index] = ((np_layer_norm(np.float64(x) + step) - np_layer_norm(np.float64(x) - step)) * weights).sum() / (2 * h)
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-4)


def apart(tree, rng, size=0.1):
    """``tree`` with random noise added: target networks that differ from the online ones."""
    return jax.tree.map(lambda x: x + size * jnp.asarray(rng.standard_normal(x.shape), jnp.float32), tree)


@pytest.mark.parametrize("normalise", [False, True])
def test_critic_update_is_eqs_1_to_3_on_the_target_networks(state, rng, normalise):
    """critic_update's loss is eq. (3) against eq. (2)'s target, built from the target actor's
    smoothed action (eq. 1) and the target critics, all computed here in numpy."""
    spec = make_spec(critic_layer_norm=normalise, gamma=0.97, target_noise_clip=0.5)
    state = state._replace(actor_target=apart(state.actor_target, rng, 0.3), critic_target=apart(state.critic_target, rng))
    obs, next_obs = (rng.standard_normal((BATCH, OBS)).astype(np.float32) for _ in range(2))
    act = rng.uniform(LOW, HIGH, (BATCH, ACT)).astype(np.float32)
    reward = rng.standard_normal(BATCH).astype(np.float32)
    terminal = (rng.random(BATCH) < 0.3).astype(np.float32)
    eps = rng.standard_normal((BATCH, ACT)).astype(np.float32) * 0.4
    next_action = np.clip(np_actor(to_np(state.actor_target), next_obs) + np.clip(eps, -0.5, 0.5) * (HIGH - LOW) / 2,
                          LOW, HIGH)
    q_next = [np_q(critic_i(state.critic_target, i), next_obs, next_action, normalise) for i in range(2)]
    y = reward + 0.97 * (1 - terminal) * np.minimum(*q_next)
    q = [np_q(critic_i(state.critic, i), obs, act, normalise) for i in range(2)]
    _, loss, q1_mean = td3.critic_update(spec, state, replay_lib.Batch(obs, act, reward, next_obs, terminal), eps)
    np.testing.assert_allclose(loss, sum(np.mean((qi - y) ** 2) for qi in q), rtol=1e-4)
    np.testing.assert_allclose(q1_mean, q[0].mean(), rtol=1e-5, atol=1e-6)


def test_initialisations_are_the_references():
    """The MLPs as PyTorch's Linear (uniform in +-1/sqrt(fan_in)), as the reference TD3."""
    for layer in networks.init_mlp(jax.random.PRNGKey(0), [OBS, 64, ACT]):
        bound = 1 / np.sqrt(layer["w"].shape[0])
        for leaf in (layer["w"], layer["b"]):
            assert np.abs(leaf).max() <= bound and np.abs(leaf).max() > 0.9 * bound

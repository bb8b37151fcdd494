"""TD3 as pure functions over a learner-state pytree: equations (1)-(6) of the paper.

Nothing here knows about gymnasium. ``make_learn`` returns one jitted function that
appends a chunk of transitions to the replay buffer and runs a given number of
updates on it (replay sampled inside the loop), so the host dispatches one call per
chunk of env steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from td3walker import networks, replay as replay_lib
from td3walker.networks import Params


@dataclass(frozen=True)
class TD3Spec:
    """What the update needs: sizes, action bounds and hyperparameters (all static)."""

    obs_dim: int
    act_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    width: int = 256
    depth: int = 2
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    batch_size: int = 256
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    policy_delay: int = 2
    fork_width: int = 0  # > 0: FORK's dynamics model, two hidden layers of this width (see fork_actor_loss)
    critic_layer_norm: bool = False  # a layer norm before each ReLU of the critics (not in the paper)
    n_step: int = 1  # > 1: n-step targets (replay_lib.gather_n_step; not in the paper)

    @property
    def scale(self) -> np.ndarray:
        return (np.asarray(self.action_high, np.float32) - np.asarray(self.action_low, np.float32)) / 2

    @property
    def offset(self) -> np.ndarray:
        return (np.asarray(self.action_high, np.float32) + np.asarray(self.action_low, np.float32)) / 2


class ForkState(NamedTuple):
    """FORK's learned one-step dynamics model s' ~ F(s, a), its Adam state and its latest loss."""

    model: Params
    model_opt: optax.OptState
    model_loss: jax.Array


class LearnerState(NamedTuple):
    actor: Params
    critic: Params  # twin critic: leaves carry a leading axis of 2
    actor_target: Params
    critic_target: Params
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    key: jax.Array
    updates: jax.Array  # critic updates done
    actor_updates: jax.Array  # actor (and target) updates done
    fork: ForkState | None = None  # only with spec.fork_width > 0


class Metrics(NamedTuple):
    critic_loss: jax.Array  # mean over the chunk's updates
    actor_loss: jax.Array  # mean over the chunk's actor updates (0 if none)
    q_mean: jax.Array  # mean Q1(s, a) over the chunk's batches
    model_loss: jax.Array  # FORK: mean dynamics-model loss over the chunk's updates (0 without FORK)


def optimisers(spec: TD3Spec) -> tuple[optax.GradientTransformation, optax.GradientTransformation]:
    return optax.adam(spec.actor_lr), optax.adam(spec.critic_lr)


def model_optimiser(spec: TD3Spec) -> optax.GradientTransformation:
    return optax.adam(spec.critic_lr)  # TD3-FORK: the model learns at the critic's rate


@partial(jax.jit, static_argnums=0)  # one compile instead of dozens of small eager ones
def init(spec: TD3Spec, key: jax.Array) -> LearnerState:
    key, akey, ckey = jax.random.split(key, 3)
    actor = networks.init_actor(akey, spec.obs_dim, spec.act_dim, spec.width, spec.depth)
    critic = networks.init_twin_critic(ckey, spec.obs_dim, spec.act_dim, spec.width, spec.depth)
    actor_tx, critic_tx = optimisers(spec)
    copy = lambda tree: jax.tree.map(jnp.array, tree)  # noqa: E731  targets start equal, own buffers
    fork = None
    if spec.fork_width:  # its own key, so the actor and critics start as without FORK
        model = networks.init_mlp(jax.random.fold_in(ckey, 1), networks.model_sizes(
            spec.obs_dim, spec.act_dim, spec.fork_width))
        fork = ForkState(model, model_optimiser(spec).init(model), jnp.float32(jnp.inf))
    return LearnerState(actor, critic, copy(actor), copy(critic), actor_tx.init(actor),
                        critic_tx.init(critic), key, jnp.int32(0), jnp.int32(0), fork)


# -- the equations --------------------------------------------------------------------

def smoothing_noise(spec: TD3Spec, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """eps ~ N(0, sigma) of eq. (1), drawn independently for every action dimension."""
    return spec.target_noise * jax.random.normal(key, shape)


def target_actions(spec: TD3Spec, actor_target: Params, next_obs: jax.Array, eps: jax.Array) -> jax.Array:
    """Eq. (1): a' = clip(mu_targ(s') + clip(eps, -c, c), a_low, a_high), eps ~ N(0, sigma)
    already drawn (in units of the action half-range, one draw per action dimension)."""
    scale, offset = jnp.asarray(spec.scale), jnp.asarray(spec.offset)
    mu = networks.actor_apply(actor_target, next_obs, scale, offset)
    noise = jnp.clip(eps, -spec.target_noise_clip, spec.target_noise_clip) * scale
    return jnp.clip(mu + noise, jnp.asarray(spec.action_low), jnp.asarray(spec.action_high))


def td_targets(spec: TD3Spec, critic_target: Params, reward, terminal, next_obs, next_action,
               discount=None) -> jax.Array:
    """Eq. (2): y = r + gamma * (1 - terminal) * min_i Q_targ_i(s', a'). With n-step targets,
    ``discount`` is gamma ** m per row (m: the rewards summed into r) in place of gamma."""
    q_next = networks.twin_critic_apply(critic_target, next_obs, next_action, spec.critic_layer_norm).min(axis=0)
    return reward + (spec.gamma if discount is None else discount) * (1.0 - terminal) * q_next


def critic_loss(critic: Params, obs, action, y, normalise: bool = False) -> tuple[jax.Array, jax.Array]:
    """Eq. (3): each critic's mean squared error to y, summed over the two critics
    (their parameters are disjoint, so each gets its own MSE gradient)."""
    q = networks.twin_critic_apply(critic, obs, action, normalise)
    return ((q - y[None]) ** 2).mean(axis=1).sum(), q[0].mean()


def actor_loss(spec: TD3Spec, actor: Params, critic: Params, obs) -> jax.Array:
    """Eq. (4): the actor ascends Q1(s, mu(s)); we descend its negative mean."""
    action = networks.actor_apply(actor, obs, jnp.asarray(spec.scale), jnp.asarray(spec.offset))
    return -networks.single_critic_apply(critic, 0, obs, action, spec.critic_layer_norm).mean()


# -- FORK (Wei & Ying 2021), as in TD3-FORK's BipedalWalkerHardcore solver; off by default --

FORK_MODEL_GATE = 0.02  # the model's terms count only once its loss is below this (TD3-FORK's solver)


def model_loss(model: Params, obs, action, next_obs, terminal) -> jax.Array:
    """Mean squared error of the model's next state F(s, a) to s', over the transitions that
    do not end the episode by a fall (terminal ones are masked out, as in TD3-FORK)."""
    live = (1.0 - terminal)[:, None]
    predicted = networks.mlp(model, jnp.concatenate([obs, action], axis=-1))
    return (((predicted - next_obs) * live) ** 2).mean()


def fork_actor_loss(spec: TD3Spec, actor: Params, critic: Params, model: Params, obs, weight) -> jax.Array:
    """Eq. (4) plus FORK's forward-looking terms: the actor also ascends Q1 at the states the
    model predicts one and two steps ahead under the actor, s1 = F(s, mu(s)) and
    s2 = F(s1, mu(s1)), with weights ``weight`` and ``weight / 2``. The predicted states are
    held fixed, so the gradient reaches the actor through its actions at them only."""
    scale, offset = jnp.asarray(spec.scale), jnp.asarray(spec.offset)
    terms = []
    for step in range(3):
        action = networks.actor_apply(actor, obs, scale, offset)
        terms.append(networks.single_critic_apply(critic, 0, obs, action, spec.critic_layer_norm).mean())
        if step < 2:
            obs = jax.lax.stop_gradient(networks.mlp(model, jnp.concatenate([obs, action], axis=-1)))
    return -(terms[0] + weight * (terms[1] + 0.5 * terms[2]))


def model_update(spec: TD3Spec, fork: ForkState, batch: replay_lib.Batch) -> ForkState:
    loss, grads = jax.value_and_grad(model_loss)(fork.model, batch.obs, batch.action, batch.next_obs, batch.terminal)
    updates, model_opt = model_optimiser(spec).update(grads, fork.model_opt, fork.model)
    return ForkState(optax.apply_updates(fork.model, updates), model_opt, loss)


def polyak(online: Params, target: Params, tau: float) -> Params:
    """Eqs. (5)-(6): theta' <- tau * theta + (1 - tau) * theta'."""
    return jax.tree.map(lambda o, t: tau * o + (1.0 - tau) * t, online, target)


# -- one update and a chunk of them -----------------------------------------------------

def critic_update(spec: TD3Spec, state: LearnerState, batch: replay_lib.Batch, eps: jax.Array, discount=None):
    """Eqs. (1)-(3): one gradient step of both critics towards the clipped double-Q target;
    ``eps`` is the smoothing noise of eq. (1), drawn by ``smoothing_noise``; ``discount``: see
    ``td_targets`` (None: gamma)."""
    _, critic_tx = optimisers(spec)
    next_action = target_actions(spec, state.actor_target, batch.next_obs, eps)
    y = td_targets(spec, state.critic_target, batch.reward, batch.terminal, batch.next_obs, next_action, discount)
    (loss, q_mean), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic, batch.obs, batch.action, jax.lax.stop_gradient(y), spec.critic_layer_norm)
    updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic)
    critic = optax.apply_updates(state.critic, updates)
    fork = None if state.fork is None else model_update(spec, state.fork, batch)  # FORK: the model learns too
    return state._replace(critic=critic, critic_opt=critic_opt, updates=state.updates + 1, fork=fork), loss, q_mean


def actor_and_target_update(spec: TD3Spec, state: LearnerState, batch: replay_lib.Batch, fork_weight=0.0):
    """Eq. (4) for the actor (with FORK: ``fork_actor_loss`` at ``fork_weight``, once the
    model is good enough), then eqs. (5)-(6) for all three targets."""
    actor_tx, _ = optimisers(spec)
    if state.fork is None:
        loss, grads = jax.value_and_grad(actor_loss, argnums=1)(spec, state.actor, state.critic, batch.obs)
    else:
        weight = jnp.where(state.fork.model_loss < FORK_MODEL_GATE, fork_weight, 0.0)
        loss, grads = jax.value_and_grad(fork_actor_loss, argnums=1)(
            spec, state.actor, state.critic, state.fork.model, batch.obs, weight)
    updates, actor_opt = actor_tx.update(grads, state.actor_opt, state.actor)
    actor = optax.apply_updates(state.actor, updates)
    return state._replace(
        actor=actor, actor_opt=actor_opt,
        actor_target=polyak(actor, state.actor_target, spec.tau),
        critic_target=polyak(state.critic, state.critic_target, spec.tau),
        actor_updates=state.actor_updates + 1,
    ), loss


def update(spec: TD3Spec, state: LearnerState, batch: replay_lib.Batch, eps: jax.Array, fork_weight=0.0,
           discount=None):
    """One critic update (``eps``: its smoothing noise; ``discount``: see ``td_targets``); every
    ``policy_delay``-th one is followed by the actor and target updates. Returns (state,
    (critic_loss, actor_loss, q1_mean, did_actor))."""
    state, c_loss, q_mean = critic_update(spec, state, batch, eps, discount)
    do_actor = state.updates % spec.policy_delay == 0
    state, a_loss = jax.lax.cond(do_actor, lambda s: actor_and_target_update(spec, s, batch, fork_weight),
                                 lambda s: (s, jnp.float32(0.0)), state)
    return state, (c_loss, a_loss, q_mean, do_actor)


def _model_loss(state: LearnerState) -> jax.Array:
    return jnp.float32(0.0) if state.fork is None else state.fork.model_loss


def gather_batch(spec: TD3Spec, replay: replay_lib.Replay, index: jax.Array):
    """The batch at ``index`` and the discount of its targets (None: gamma, one-step)."""
    if spec.n_step == 1:
        return replay_lib.gather(replay, index), None
    return replay_lib.gather_n_step(replay, index, spec.n_step, spec.gamma)


UNROLL_MAX_DELAY = 4  # larger delays take the per-update loop (an unrolled group would be long to compile)


def run_updates(spec: TD3Spec, state: LearnerState, replay: replay_lib.Replay, count: jax.Array, max_count: int,
                fork_weight=0.0):
    """``count`` updates (a traced number, so no recompile when it changes; at most the static
    ``max_count``), each on a fresh uniform batch. The random numbers of all ``max_count``
    updates (batch indices, smoothing noise) are drawn up front in two batched calls: the
    same distributions as a draw per update, at a fraction of the cost.

    The updates are the same sequence as ``update`` applied ``count`` times. For speed, the
    loop body is a whole group of ``policy_delay`` critic updates followed by the actor's,
    unrolled and with no branch; the updates before the counter reaches a multiple of the
    delay, and those left after the last whole group, take ``update`` one at a time.
    ``fork_weight``: FORK's weight for every actor update of the chunk (without FORK, unused)."""
    key, sample_key, noise_key = jax.random.split(state.key, 3)
    indices = replay_lib.sample_indices(replay, sample_key, (max_count, spec.batch_size))
    eps = smoothing_noise(spec, noise_key, (max_count, spec.batch_size, spec.act_dim))
    delay = spec.policy_delay
    count = jnp.minimum(count, max_count)

    def one(i, carry):
        state, sums = carry
        batch, discount = gather_batch(spec, replay, indices[i])
        state, (c_loss, a_loss, q, did_actor) = update(spec, state, batch, eps[i], fork_weight, discount)
        return state, (sums[0] + c_loss, sums[1] + a_loss, sums[2] + q, sums[3] + did_actor,
                       sums[4] + _model_loss(state))

    def group(first, carry):
        state, (c_sum, a_sum, q_sum, n_actor, m_sum) = carry
        for j in range(delay):
            batch, discount = gather_batch(spec, replay, indices[first + j])
            state, c_loss, q = critic_update(spec, state, batch, eps[first + j], discount)
            c_sum, q_sum, m_sum = c_sum + c_loss, q_sum + q, m_sum + _model_loss(state)
        state, a_loss = actor_and_target_update(spec, state, batch, fork_weight)  # on the last critic update's batch
        return state, (c_sum, a_sum + a_loss, q_sum, n_actor + 1.0, m_sum)

    zero = jnp.float32(0.0)
    carry = (state._replace(key=key), (zero, zero, zero, zero, zero))
    if delay > UNROLL_MAX_DELAY:
        carry = jax.lax.fori_loop(0, count, one, carry)
    else:
        head = jnp.minimum((-state.updates) % delay, count)  # until the counter is a multiple of delay
        groups = (count - head) // delay
        carry = jax.lax.fori_loop(0, head, one, carry)
        carry = jax.lax.fori_loop(0, groups, lambda g, c: group(head + g * delay, c), carry)
        carry = jax.lax.fori_loop(head + groups * delay, count, one, carry)
    state, (c_sum, a_sum, q_sum, n_actor, m_sum) = carry
    n = jnp.maximum(count, 1).astype(jnp.float32)
    return state, Metrics(c_sum / n, a_sum / jnp.maximum(n_actor, 1.0), q_sum / n, m_sum / n)


def make_learn(spec: TD3Spec, max_updates: int):
    """The jitted step the loop dispatches once a chunk: add ``n_new`` transitions of
    ``chunk`` to the buffer, then run ``n_updates`` (<= ``max_updates``) updates (FORK's
    actor updates at ``fork_weight``). State and buffer are donated."""

    def learn(state, replay, chunk, n_new, n_updates, fork_weight=0.0):
        replay = replay_lib.add(replay, chunk, n_new)
        state, metrics = run_updates(spec, state, replay, n_updates, max_updates, fork_weight)
        return state, replay, metrics

    return jax.jit(learn, donate_argnums=(0, 1))


def actor_numpy(state: LearnerState) -> list[dict[str, np.ndarray]]:
    """The online actor as numpy arrays of its own (waits for pending updates to finish; a
    copy, because the learner's buffers are donated to the next update)."""
    return [{"w": np.array(layer["w"]), "b": np.array(layer["b"])} for layer in state.actor]

"""TD3 as pure functions over a learner-state pytree: equations (1)-(6) of the paper, in order.

Nothing here knows about gymnasium. ``make_learn`` returns the one jitted call the loop
dispatches per chunk of env steps: it appends the chunk to the replay buffer and runs a
number of update groups on it, each ``policy_delay`` critic updates followed by one actor
and target update (the paper's delayed policy update), replay sampled inside the call.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from td3walker import networks, replay as replay_lib
from td3walker.config import AlgorithmConfig
from td3walker.networks import Params


@dataclass(frozen=True)
class TD3Spec:
    """What the update needs (all static): sizes, action bounds, and the hyperparameters of
    ``AlgorithmConfig`` with the same names (see ``from_config``; config.py holds the defaults)."""

    obs_dim: int
    act_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    hidden_width: int
    hidden_depth: int
    gamma: float
    tau: float
    actor_lr: float
    critic_lr: float
    batch_size: int
    target_noise: float
    target_noise_clip: float
    policy_delay: int
    critic_layer_norm: bool
    actor_layer_norm: bool
    learning_starts: int
    updates_per_step: float
    lr_decay_from: int
    lr_decay_steps: int
    lr_final_fraction: float

    @classmethod
    def from_config(cls, algorithm: AlgorithmConfig, obs_dim: int, act_dim: int, low, high) -> TD3Spec:
        """The spec of an env's sizes and bounds, every other field taken from ``algorithm`` by name."""
        sizes = {"obs_dim": obs_dim, "act_dim": act_dim, "action_low": tuple(map(float, low)),
                 "action_high": tuple(map(float, high))}
        named = {f.name: getattr(algorithm, f.name) for f in dataclasses.fields(cls) if f.name not in sizes}
        return cls(**sizes, **named)

    @property
    def scale(self) -> np.ndarray:
        return (np.asarray(self.action_high, np.float32) - np.asarray(self.action_low, np.float32)) / 2

    @property
    def offset(self) -> np.ndarray:
        return (np.asarray(self.action_high, np.float32) + np.asarray(self.action_low, np.float32)) / 2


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


class Metrics(NamedTuple):
    critic_loss: jax.Array  # mean over the chunk's critic updates
    actor_loss: jax.Array  # mean over the chunk's actor updates (0 if none)
    q_mean: jax.Array  # mean Q1(s, a) over the chunk's batches


def optimisers(spec: TD3Spec) -> tuple[optax.GradientTransformation, optax.GradientTransformation]:
    return optax.adam(spec.actor_lr), optax.adam(spec.critic_lr)


def lr_fraction(spec: TD3Spec, critic_updates: jax.Array) -> jax.Array:
    """The fraction of both learning rates in force after ``critic_updates`` critic updates: 1 up to
    env step lr_decay_from, then linearly down to lr_final_fraction over lr_decay_steps env steps
    (the env step of an update: learning_starts + critic_updates / updates_per_step)."""
    env_steps = spec.learning_starts + critic_updates.astype(jnp.float32) / spec.updates_per_step
    done = jnp.clip((env_steps - spec.lr_decay_from) / spec.lr_decay_steps, 0.0, 1.0)
    return 1.0 - done * (1.0 - spec.lr_final_fraction)


def scheduled(spec: TD3Spec, updates: Params, critic_updates: jax.Array) -> Params:
    """Adam's step at the learning rate in force (unchanged without a schedule: lr_decay_from 0)."""
    if not spec.lr_decay_from:
        return updates
    fraction = lr_fraction(spec, critic_updates)
    return jax.tree.map(lambda u: u * fraction, updates)


@partial(jax.jit, static_argnums=0)  # one compile instead of dozens of small eager ones
def init(spec: TD3Spec, key: jax.Array) -> LearnerState:
    key, akey, ckey = jax.random.split(key, 3)
    actor = networks.init_actor(akey, spec.obs_dim, spec.act_dim, spec.hidden_width, spec.hidden_depth)
    critic = networks.init_twin_critic(ckey, spec.obs_dim, spec.act_dim, spec.hidden_width, spec.hidden_depth)
    actor_tx, critic_tx = optimisers(spec)
    copy = lambda tree: jax.tree.map(jnp.array, tree)  # noqa: E731  targets start equal, own buffers
    return LearnerState(actor, critic, copy(actor), copy(critic), actor_tx.init(actor),
                        critic_tx.init(critic), key, jnp.int32(0), jnp.int32(0))


# -- the equations --------------------------------------------------------------------

def smoothing_noise(spec: TD3Spec, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """eps ~ N(0, sigma) of eq. (1), drawn independently for every action dimension."""
    return spec.target_noise * jax.random.normal(key, shape)


def target_actions(spec: TD3Spec, actor_target: Params, next_obs: jax.Array, eps: jax.Array) -> jax.Array:
    """Eq. (1): a' = clip(mu_targ(s') + clip(eps, -c, c), a_low, a_high), eps already drawn
    (in units of the action half-range, one draw per action dimension)."""
    scale, offset = jnp.asarray(spec.scale), jnp.asarray(spec.offset)
    mu = networks.actor_apply(actor_target, next_obs, scale, offset, spec.actor_layer_norm)
    noise = jnp.clip(eps, -spec.target_noise_clip, spec.target_noise_clip) * scale
    return jnp.clip(mu + noise, jnp.asarray(spec.action_low), jnp.asarray(spec.action_high))


def td_targets(spec: TD3Spec, critic_target: Params, reward, terminal, next_obs, next_action) -> jax.Array:
    """Eq. (2): y = r + gamma * (1 - terminal) * min_i Q_targ_i(s', a')."""
    q_next = networks.twin_critic_apply(critic_target, next_obs, next_action, spec.critic_layer_norm).min(axis=0)
    return reward + spec.gamma * (1.0 - terminal) * q_next


def critic_loss(critic: Params, obs, action, y, normalise: bool = False) -> tuple[jax.Array, jax.Array]:
    """Eq. (3): each critic's mean squared error to y, summed over the two critics (their
    parameters are disjoint, so each gets its own MSE gradient). Also returns mean Q1(s, a)."""
    q = networks.twin_critic_apply(critic, obs, action, normalise)
    return ((q - y[None]) ** 2).mean(axis=1).sum(), q[0].mean()


def actor_loss(spec: TD3Spec, actor: Params, critic: Params, obs) -> jax.Array:
    """Eq. (4): the actor ascends Q1(s, mu(s)); we descend its negative mean."""
    action = networks.actor_apply(actor, obs, jnp.asarray(spec.scale), jnp.asarray(spec.offset), spec.actor_layer_norm)
    return -networks.single_critic_apply(critic, 0, obs, action, spec.critic_layer_norm).mean()


def polyak(online: Params, target: Params, tau: float) -> Params:
    """Eqs. (5)-(6): theta' <- tau * theta + (1 - tau) * theta'."""
    return jax.tree.map(lambda o, t: tau * o + (1.0 - tau) * t, online, target)


# -- the update -------------------------------------------------------------------------

def critic_update(spec: TD3Spec, state: LearnerState, batch: replay_lib.Batch, eps: jax.Array):
    """Eqs. (1)-(3): one gradient step of both critics towards the clipped double-Q target;
    ``eps``: the smoothing noise of eq. (1), drawn by ``smoothing_noise``."""
    _, critic_tx = optimisers(spec)
    next_action = target_actions(spec, state.actor_target, batch.next_obs, eps)
    y = td_targets(spec, state.critic_target, batch.reward, batch.terminal, batch.next_obs, next_action)
    (loss, q_mean), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic, batch.obs, batch.action, jax.lax.stop_gradient(y), spec.critic_layer_norm)
    updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic)
    critic = optax.apply_updates(state.critic, scheduled(spec, updates, state.updates))
    return state._replace(critic=critic, critic_opt=critic_opt, updates=state.updates + 1), loss, q_mean


def actor_and_target_update(spec: TD3Spec, state: LearnerState, batch: replay_lib.Batch):
    """Eq. (4) for the actor, then eqs. (5)-(6) for both targets."""
    actor_tx, _ = optimisers(spec)
    loss, grads = jax.value_and_grad(actor_loss, argnums=1)(spec, state.actor, state.critic, batch.obs)
    updates, actor_opt = actor_tx.update(grads, state.actor_opt, state.actor)
    actor = optax.apply_updates(state.actor, scheduled(spec, updates, state.updates))
    return state._replace(
        actor=actor, actor_opt=actor_opt,
        actor_target=polyak(actor, state.actor_target, spec.tau),
        critic_target=polyak(state.critic, state.critic_target, spec.tau),
        actor_updates=state.actor_updates + 1,
    ), loss


def update_group(spec: TD3Spec, state: LearnerState, batches: list[replay_lib.Batch], eps: list[jax.Array]):
    """The delayed policy update: ``policy_delay`` critic updates, each on its own batch and
    smoothing noise, then one actor and target update on the last batch. Unrolled, with no
    branch (faster than a ``cond`` per update; docs/benchmarks). Returns (state, (sum of the
    critic losses, actor loss, sum of the Q1 means))."""
    critic_sum = q_sum = jnp.float32(0.0)
    for batch, noise in zip(batches, eps):
        state, loss, q_mean = critic_update(spec, state, batch, noise)
        critic_sum, q_sum = critic_sum + loss, q_sum + q_mean
    state, actor_loss_value = actor_and_target_update(spec, state, batches[-1])
    return state, (critic_sum, actor_loss_value, q_sum)


def run_updates(spec: TD3Spec, state: LearnerState, replay: replay_lib.Replay, groups: jax.Array, max_updates: int):
    """``groups`` update groups (a traced number, so no recompile when it changes), each
    critic update on a fresh uniform batch. The random numbers of ``max_updates`` updates
    (the static bound; batch indices and smoothing noise) are drawn up front in two batched
    calls: the same distributions as a draw per update, at a fraction of the cost."""
    key, sample_key, noise_key = jax.random.split(state.key, 3)
    indices = replay_lib.sample_indices(replay, sample_key, (max_updates, spec.batch_size))
    eps = smoothing_noise(spec, noise_key, (max_updates, spec.batch_size, spec.act_dim))
    delay = spec.policy_delay
    groups = jnp.minimum(groups, max_updates // delay)

    def one_group(g, carry):
        state, sums = carry
        first = g * delay
        batches = [replay_lib.gather(replay, indices[first + j]) for j in range(delay)]
        noise = [eps[first + j] for j in range(delay)]
        state, (critic_sum, actor_loss_value, q_sum) = update_group(spec, state, batches, noise)
        return state, (sums[0] + critic_sum, sums[1] + actor_loss_value, sums[2] + q_sum)

    zero = jnp.float32(0.0)
    state, (critic_sum, actor_sum, q_sum) = jax.lax.fori_loop(0, groups, one_group,
                                                             (state._replace(key=key), (zero, zero, zero)))
    n_groups = jnp.maximum(groups, 1).astype(jnp.float32)
    n_critic = n_groups * delay
    return state, Metrics(critic_sum / n_critic, actor_sum / n_groups, q_sum / n_critic)


def make_learn(spec: TD3Spec, max_updates: int):
    """The jitted call the loop dispatches once a chunk: add ``n_new`` transitions of
    ``chunk`` to the buffer, then run ``n_groups`` update groups (at most ``max_updates``
    critic updates). State and buffer are donated."""

    def learn(state, replay, chunk, n_new, n_groups):
        replay = replay_lib.add(replay, chunk, n_new)
        state, metrics = run_updates(spec, state, replay, n_groups, max_updates)
        return state, replay, metrics

    return jax.jit(learn, donate_argnums=(0, 1))


def actor_numpy(state: LearnerState) -> list[dict[str, np.ndarray]]:
    """The online actor as numpy arrays of its own (waits for pending updates to finish; a
    copy, because the learner's buffers are donated to the next update)."""
    return [{"w": np.array(layer["w"]), "b": np.array(layer["b"])} for layer in state.actor]

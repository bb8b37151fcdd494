"""Actor and twin critic as plain MLPs over parameter pytrees.

Parameters are a list of ``{"w": (in, out), "b": (out,)}`` layers, so the same arrays
run in JAX for learning and in numpy for acting (see ``policy.py``). The two critics
share one parameter pytree whose leaves carry a leading axis of size 2 and are
evaluated with ``jax.vmap``: one batched matmul per layer instead of two.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

Params = list[dict[str, jax.Array]]


def init_mlp(key: jax.Array, sizes: list[int]) -> Params:
    """PyTorch's default Linear init (uniform in +-1/sqrt(fan_in)), as in the reference TD3."""
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        key, wkey, bkey = jax.random.split(key, 3)
        bound = 1.0 / jnp.sqrt(fan_in)
        layers.append({
            "w": jax.random.uniform(wkey, (fan_in, fan_out), jnp.float32, -bound, bound),
            "b": jax.random.uniform(bkey, (fan_out,), jnp.float32, -bound, bound),
        })
    return layers


def _row_mean(x: jax.Array) -> jax.Array:
    """The mean of each row, as a matmul with a column of 1/n (on the CPU, XLA runs it faster
    than a reduction over the last axis)."""
    n = x.shape[-1]
    return x @ jnp.full((n, 1), 1.0 / n, x.dtype)


def _layer_norm_forward(x: jax.Array, eps: float):
    centred = x - _row_mean(x)
    inv_std = jax.lax.rsqrt(_row_mean(centred * centred) + eps)
    y = centred * inv_std
    return y, (y, inv_std)


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def layer_norm(x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """Each row to zero mean and unit variance over its features (no learned scale or shift).
    Its gradient is written out (custom VJP) as four row means, faster than autodiff's chain
    of reductions (docs/benchmarks.md)."""
    return _layer_norm_forward(x, eps)[0]


def _layer_norm_bwd(eps, residuals, g):
    y, inv_std = residuals  # d/dx of (x - mean) / std, applied to g
    return (inv_std * (g - _row_mean(g) - y * _row_mean(g * y)),)


layer_norm.defvjp(_layer_norm_forward, _layer_norm_bwd)


def mlp(params: Params, x: jax.Array, normalise: bool = False) -> jax.Array:
    """ReLU hidden layers; ``normalise``: a layer norm before each ReLU."""
    for layer in params[:-1]:
        x = x @ layer["w"] + layer["b"]
        x = jax.nn.relu(layer_norm(x) if normalise else x)
    return x @ params[-1]["w"] + params[-1]["b"]


def actor_sizes(obs_dim: int, act_dim: int, width: int, depth: int) -> list[int]:
    return [obs_dim] + [width] * depth + [act_dim]


def critic_sizes(obs_dim: int, act_dim: int, width: int, depth: int) -> list[int]:
    return [obs_dim + act_dim] + [width] * depth + [1]


def init_actor(key, obs_dim, act_dim, width, depth) -> Params:
    return init_mlp(key, actor_sizes(obs_dim, act_dim, width, depth))


def init_twin_critic(key, obs_dim, act_dim, width, depth) -> Params:
    keys = jax.random.split(key, 2)
    sizes = critic_sizes(obs_dim, act_dim, width, depth)
    return jax.vmap(lambda k: init_mlp(k, sizes))(keys)


def actor_apply(params: Params, obs: jax.Array, scale: jax.Array, offset: jax.Array,
                normalise: bool = False) -> jax.Array:
    """mu(s): tanh output mapped onto [a_low, a_high]; ``normalise``: a layer norm before each ReLU."""
    return jnp.tanh(mlp(params, obs, normalise)) * scale + offset


def twin_critic_apply(params: Params, obs: jax.Array, action: jax.Array, normalise: bool = False) -> jax.Array:
    """(Q1(s, a), Q2(s, a)) with shape (2, batch)."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.vmap(lambda p: mlp(p, x, normalise)[..., 0])(params)


def single_critic_apply(params: Params, index: int, obs: jax.Array, action: jax.Array,
                        normalise: bool = False) -> jax.Array:
    """Q_index(s, a) alone, with shape (batch,)."""
    one = jax.tree.map(lambda leaf: leaf[index], params)
    return mlp(one, jnp.concatenate([obs, action], axis=-1), normalise)[..., 0]

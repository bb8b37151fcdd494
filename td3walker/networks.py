"""Actor and twin critic as plain MLPs over parameter pytrees, or the critics as SimBa networks.

Parameters are a list of ``{"w": (in, out), "b": (out,)}`` layers, so the same arrays
run in JAX for learning and in numpy for acting (see ``policy.py``). The two critics
share one parameter pytree whose leaves carry a leading axis of size 2 and are
evaluated with ``jax.vmap``: one batched matmul per layer instead of two. A SimBa critic
(``algorithm.simba_critics``) is a dict of such layers and layer norms instead of a list.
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


def affine_layer_norm(x: jax.Array, norm: dict[str, jax.Array]) -> jax.Array:
    """A layer norm with a learned scale and shift (SimBa's)."""
    return layer_norm(x) * norm["scale"] + norm["shift"]


def init_simba(key: jax.Array, in_dim: int, width: int, blocks: int) -> dict:
    """SimBa (Lee et al., 2024): a linear embedding to ``width``, ``blocks`` residual blocks, a
    layer norm and a linear output to one value; each block x + W2 relu(W1 LN(x)), 4x as wide inside.
    Initialised as SimBa's code does: orthogonal embedding and output, He-normal blocks, zero biases."""
    orthogonal, he_normal = jax.nn.initializers.orthogonal(1.0), jax.nn.initializers.he_normal()
    keys = iter(jax.random.split(key, 2 * blocks + 2))
    dense = lambda init, n_in, n_out: {"w": init(next(keys), (n_in, n_out), jnp.float32),  # noqa: E731
                                       "b": jnp.zeros(n_out, jnp.float32)}
    norm = lambda: {"scale": jnp.ones(width, jnp.float32), "shift": jnp.zeros(width, jnp.float32)}  # noqa: E731
    return {"embed": dense(orthogonal, in_dim, width),
            "blocks": [{"norm": norm(), "layers": [dense(he_normal, width, 4 * width), dense(he_normal, 4 * width, width)]}
                       for _ in range(blocks)],
            "norm": norm(), "out": dense(orthogonal, width, 1)}


def simba(params: dict, x: jax.Array) -> jax.Array:
    x = x @ params["embed"]["w"] + params["embed"]["b"]
    for block in params["blocks"]:
        up, down = block["layers"]
        x = x + jax.nn.relu(affine_layer_norm(x, block["norm"]) @ up["w"] + up["b"]) @ down["w"] + down["b"]
    return affine_layer_norm(x, params["norm"]) @ params["out"]["w"] + params["out"]["b"]


def critic(params, x: jax.Array, normalise: bool = False) -> jax.Array:
    """One critic's output: a SimBa network's (its parameters a dict), else the MLP's."""
    return simba(params, x) if isinstance(params, dict) else mlp(params, x, normalise)


def actor_sizes(obs_dim: int, act_dim: int, width: int, depth: int) -> list[int]:
    return [obs_dim] + [width] * depth + [act_dim]


def critic_sizes(obs_dim: int, act_dim: int, width: int, depth: int) -> list[int]:
    return [obs_dim + act_dim] + [width] * depth + [1]


def init_actor(key, obs_dim, act_dim, width, depth) -> Params:
    return init_mlp(key, actor_sizes(obs_dim, act_dim, width, depth))


def init_twin_critic(key, obs_dim, act_dim, width, depth, simba_critic: bool = False) -> Params | dict:
    """Two MLP critics of ``depth`` hidden layers, or two SimBa critics of ``depth`` blocks."""
    keys = jax.random.split(key, 2)
    if simba_critic:
        return jax.vmap(lambda k: init_simba(k, obs_dim + act_dim, width, depth))(keys)
    sizes = critic_sizes(obs_dim, act_dim, width, depth)
    return jax.vmap(lambda k: init_mlp(k, sizes))(keys)


def actor_apply(params: Params, obs: jax.Array, scale: jax.Array, offset: jax.Array) -> jax.Array:
    """mu(s): tanh output mapped onto [a_low, a_high]."""
    return jnp.tanh(mlp(params, obs)) * scale + offset


def twin_critic_apply(params: Params, obs: jax.Array, action: jax.Array, normalise: bool = False) -> jax.Array:
    """(Q1(s, a), Q2(s, a)) with shape (2, batch)."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.vmap(lambda p: critic(p, x, normalise)[..., 0])(params)


def single_critic_apply(params: Params, index: int, obs: jax.Array, action: jax.Array,
                        normalise: bool = False) -> jax.Array:
    """Q_index(s, a) alone, with shape (batch,)."""
    one = jax.tree.map(lambda leaf: leaf[index], params)
    return critic(one, jnp.concatenate([obs, action], axis=-1), normalise)[..., 0]

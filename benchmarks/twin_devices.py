"""Can the second core speed up one TD3 update? The twin critics on two XLA CPU devices.

    python benchmarks/twin_devices.py --widths 256 --rounds 4

A measured dead end, kept so that anyone can rerun it. Each twin critic goes to its own
XLA CPU device (``--xla_force_host_platform_device_count=2``, ``jax.shard_map`` over the
twin axis); device 0 also runs the actor. Within a group of ``policy_delay`` critic
updates the targets are fixed, so a group needs two small collectives: device 0's target
actions sent to device 1, and the min of the two target critics. The script times 64
updates this way against ``td3.run_updates`` on one device, alternating, and checks that
both compute the same updates. It also times a chain of (256, w) x (w, w) matmuls on one
device alone and on both devices at once, and with a collective per matmul, which is
where the gain goes.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()

import jax  # noqa: E402  (after XLA_FLAGS)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P  # noqa: E402

from td3walker import networks, replay as replay_lib, td3  # noqa: E402

AXIS = "twin"
UPDATES = 64


def group_on_twin_devices(spec: td3.TD3Spec, state: td3.LearnerState, batches, eps, first):
    """``policy_delay`` critic updates, then the actor's and the targets', inside shard_map:
    this device's critic leaves have a leading axis of 1; the actor is updated on device 0."""
    device = jax.lax.axis_index(AXIS)
    group = [jax.tree.map(lambda x: x[first + j], batches) for j in range(spec.policy_delay)]
    next_obs = jnp.stack([b.next_obs for b in group])
    group_eps = jnp.stack([eps[first + j] for j in range(spec.policy_delay)])
    next_action = jax.vmap(lambda o, e: td3.target_actions(spec, state.actor_target, o, e))(next_obs, group_eps)
    next_action = jax.lax.psum(jnp.where(device == 0, next_action, 0.0), AXIS)  # device 0's
    q_next = jax.vmap(lambda o, a: networks.twin_critic_apply(state.critic_target, o, a)[0])(next_obs, next_action)
    q_next = jax.lax.pmin(q_next, AXIS)
    actor_tx, critic_tx = td3.optimisers(spec)
    for j, b in enumerate(group):
        y = b.reward + spec.gamma * (1.0 - b.terminal) * q_next[j]
        grads, _ = jax.grad(td3.critic_loss, has_aux=True)(state.critic, b.obs, b.action, y)
        updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic)
        state = state._replace(critic=optax.apply_updates(state.critic, updates), critic_opt=critic_opt,
                               updates=state.updates + 1)

    def actor_step(s):
        grads = jax.grad(td3.actor_loss, argnums=1)(spec, s.actor, s.critic, group[-1].obs)
        updates, actor_opt = actor_tx.update(grads, s.actor_opt, s.actor)
        actor = optax.apply_updates(s.actor, updates)
        return actor, actor_opt, td3.polyak(actor, s.actor_target, spec.tau)

    actor, actor_opt, actor_target = jax.lax.cond(
        device == 0, actor_step, lambda s: (s.actor, s.actor_opt, s.actor_target), state)
    return state._replace(actor=actor, actor_opt=actor_opt, actor_target=actor_target,
                          critic_target=td3.polyak(state.critic, state.critic_target, spec.tau),
                          actor_updates=state.actor_updates + 1)


def twin_devices_updates(spec: td3.TD3Spec, state: td3.LearnerState, mesh: Mesh):
    """A jitted function of (state, batches, eps, groups) running ``groups`` groups of
    updates on the two devices, and the state placed on them (critic-side leaves split on the
    twin axis)."""
    def leaf_spec(path, leaf):
        critic_side = path[0].name in ("critic", "critic_target", "critic_opt")
        return P(AXIS) if critic_side and leaf.ndim >= 1 else P()

    specs = jax.tree_util.tree_map_with_path(leaf_spec, state)

    def body(state, batches, eps, groups):
        step = lambda g, s: group_on_twin_devices(spec, s, batches, eps, g * spec.policy_delay)  # noqa: E731
        return jax.lax.fori_loop(0, groups, step, state)

    # out P() for the actor: device 0's copy is the one read back (device 1's is stale)
    run = jax.jit(jax.shard_map(body, mesh=mesh, in_specs=(specs, P(), P(), P()), out_specs=specs, check_vma=False))
    placed = jax.tree.map(lambda x, s: jax.device_put(x, NamedSharding(mesh, s)), state, specs)
    return run, placed


def best_seconds(fn, *args, repeats: int = 6) -> float:
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def matmul_chains(width: int, mesh: Mesh) -> dict[str, float]:
    """us per (256, w) x (w, w) x (w, w) step: one device alone, both at once, both with a pmin."""
    w = jax.random.normal(jax.random.PRNGKey(0), (2, width, width)) / np.sqrt(width)
    x = jax.random.normal(jax.random.PRNGKey(1), (256, width))

    def chain(collective):
        def run(w, x):
            def step(i, h):
                h = jnp.tanh(h @ w[0] @ w[0].T)
                return jax.lax.pmin(h, AXIS) if collective else h
            return jax.lax.fori_loop(0, UPDATES, step, x)[None]
        return jax.jit(jax.shard_map(run, mesh=mesh, in_specs=(P(AXIS), P()), out_specs=P(AXIS), check_vma=False))

    alone = jax.jit(lambda w, x: jax.lax.fori_loop(0, UPDATES, lambda i, h: jnp.tanh(h @ w[0] @ w[0].T), x))
    w_split = jax.device_put(w, NamedSharding(mesh, P(AXIS)))
    x_both = jax.device_put(x, NamedSharding(mesh, P()))
    d0 = jax.devices()[0]
    return {"one device alone": best_seconds(alone, jax.device_put(w, d0), jax.device_put(x, d0)),
            "both devices at once": best_seconds(chain(False), w_split, x_both),
            "both, a pmin per step": best_seconds(chain(True), w_split, x_both)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[120, 256])
    parser.add_argument("--rounds", type=int, default=4, help="timing rounds (0: only the equality check)")
    args = parser.parse_args()
    mesh = Mesh(jax.devices()[:2], (AXIS,))
    rng = np.random.default_rng(0)
    for width in args.widths:
        spec = td3.TD3Spec(obs_dim=24, act_dim=4, action_low=(-1.0,) * 4, action_high=(1.0,) * 4, width=width)
        state = td3.init(spec, jax.random.PRNGKey(0))
        stored = 50_000
        data = replay_lib.Batch(*(jnp.asarray(rng.normal(size=shape).astype(np.float32))
                                  for shape in [(stored, 24), (stored, 4), (stored,), (stored, 24), (stored,)]))
        replay = replay_lib.add(replay_lib.empty(stored, 24, 4), data._replace(terminal=jnp.zeros(stored)),
                                jnp.int32(stored))
        one_device = jax.jit(lambda s, r, count: td3.run_updates(spec, s, r, count, UPDATES))
        # the batches and noise run_updates draws, so that both compute the same updates
        _, sample_key, noise_key = jax.random.split(state.key, 3)
        batches = replay_lib.gather(replay, replay_lib.sample_indices(replay, sample_key, (UPDATES, spec.batch_size)))
        eps = td3.smoothing_noise(spec, noise_key, (UPDATES, spec.batch_size, spec.act_dim))
        two_devices, placed = twin_devices_updates(spec, state, mesh)
        both = NamedSharding(mesh, P())
        batches2, eps2 = jax.device_put(batches, both), jax.device_put(eps, both)
        groups = UPDATES // spec.policy_delay
        for n in (spec.policy_delay, UPDATES):  # one group (rounding only), then all (Adam amplifies it)
            reference, _ = one_device(state, replay, jnp.int32(n))
            result = two_devices(placed, batches2, eps2, jnp.int32(n // spec.policy_delay))
            diff = max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for name in ("actor", "critic")
                       for a, b in zip(jax.tree.leaves(getattr(reference, name)),
                                       jax.tree.leaves(getattr(result, name))))
            print(f"width {width}: largest parameter difference after {n} updates: {diff:.1e}")
        n_all, g_all = jnp.int32(UPDATES), jnp.int32(groups)
        for r in range(args.rounds):
            t1 = best_seconds(one_device, state, replay, n_all) / UPDATES * 1e3
            t2 = best_seconds(two_devices, placed, batches2, eps2, g_all) / UPDATES * 1e3
            print(f"  round {r}: one device {t1:.2f} ms/update, twin critics on two devices {t2:.2f} ms/update"
                  f" ({t2 / t1:.2f}x)")
        if not args.rounds:
            continue
        chains = matmul_chains(width, mesh)
        print("  matmul chain, us/step: " + ", ".join(f"{k} {v / UPDATES * 1e6:.0f}" for k, v in chains.items()))


if __name__ == "__main__":
    main()

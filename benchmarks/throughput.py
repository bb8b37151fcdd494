"""Training throughput of td3walker, Stable-Baselines3 TD3 and sbx TD3, side by side.

    pip install -e '.[bench]'
    python benchmarks/throughput.py                     # widths 120, 190, 256
    python benchmarks/throughput.py --widths 120 --steps 3000 --peers sbx
    python benchmarks/throughput.py --widths 256 --batch-sizes 256 128 --peers   # batch sizes, td3walker only
    python benchmarks/throughput.py --widths 120 --peers --critic-layer-norm     # layer-normed critics, td3walker only
    python benchmarks/throughput.py --widths 120 --learner-threads 1             # JAX on one thread (sbx's too), torch too (SB3)

Every learner trains on BipedalWalker-v3 with the same settings: two hidden layers of the
given width, batch 256 (or each of `--batch-sizes`), one gradient update per env step, policy delay 2, replay size 1M,
learning rate 1e-3, gamma 0.99, tau 0.005, target noise 0.2 clipped at 0.5, Gaussian
exploration 0.1. Throughput is env steps/s once learning runs: td3walker's own figure
(``RunResult.learning_steps_per_second``: from its first update, JIT compile done before,
evaluation off); for the peers, from `--warmup` steps after their first update (which
compiles or warms up) to the end. Ratios come from this one run: the machine is shared and
absolute numbers drift, so compare only figures measured together.

It also prints the time of one env step alone, one td3walker update alone, and the compute
floor: the FLOPs of one update (XLA's cost analysis) over this machine's measured matmul
rate, for a large matmul and for a chain of (batch, width) x (width, width) matmuls.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import itertools
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ENV_ID = "BipedalWalker-v3"
COMMON = dict(gamma=0.99, tau=0.005, lr=1e-3, buffer_size=1_000_000, policy_delay=2,
              target_noise=0.2, target_noise_clip=0.5, exploration_sigma=0.1)


def td3walker_config(width: int, batch_size: int, learning_starts: int, steps: int, layer_norm: bool = False,
                     learner_threads: int = 0):
    """The measured td3walker run: the peers' TD3 settings (COMMON); a ConfigError if td3walker refuses them."""
    from td3walker import TD3Config

    c = COMMON
    return TD3Config.from_dict({
        "env": {"id": ENV_ID},
        "algorithm": {"hidden_width": width, "batch_size": batch_size, "gamma": c["gamma"], "tau": c["tau"],
                      "actor_lr": c["lr"], "critic_lr": c["lr"], "replay_size": c["buffer_size"],
                      "policy_delay": c["policy_delay"], "target_noise": c["target_noise"],
                      "target_noise_clip": c["target_noise_clip"], "learning_starts": learning_starts,
                      "updates_per_step": 1.0, "critic_layer_norm": layer_norm},
        "noise": {"schedule": "constant", "sigma": c["exploration_sigma"]},
        "training": {"total_steps": learning_starts + steps, "eval_every": 0, "checkpoint_every": 0,
                     "learner_threads": learner_threads},
    })


def td3walker_speed(config) -> float:
    """Env steps per second of ``config``'s run once it learns."""
    import td3walker

    with tempfile.TemporaryDirectory() as tmp:
        result = td3walker.train(config, Path(tmp) / "run", tensorboard=False)
    return result.learning_steps_per_second


def peer_speed(library: str, width: int, batch_size: int, learning_starts: int, warmup: int, steps: int,
               learner_threads: int = 0) -> float:
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    if library == "sb3":
        import torch
        from stable_baselines3 import TD3
        extra = {"device": "cpu"}
        if learner_threads:  # torch's intra-op threads, as many as JAX's (default: one per core)
            torch.set_num_threads(learner_threads)
    else:
        from sbx import TD3
        extra = {}

    class Clock(BaseCallback):
        """Times the steps from learning_starts + warmup to the end."""

        def __init__(self):
            super().__init__()
            self.start = None

        def _on_step(self) -> bool:
            if self.start is None and self.num_timesteps >= learning_starts + warmup:
                self.start = (time.perf_counter(), self.num_timesteps)
            return True

    c = COMMON
    env = gym.make(ENV_ID)
    model = TD3("MlpPolicy", env, learning_rate=c["lr"], buffer_size=c["buffer_size"], learning_starts=learning_starts,
                batch_size=batch_size, tau=c["tau"], gamma=c["gamma"], train_freq=1, gradient_steps=1,
                policy_delay=c["policy_delay"], target_policy_noise=c["target_noise"],
                target_noise_clip=c["target_noise_clip"],
                action_noise=NormalActionNoise(np.zeros(4), c["exploration_sigma"] * np.ones(4)),
                policy_kwargs={"net_arch": [width, width]}, seed=0, verbose=0, **extra)
    clock = Clock()
    model.learn(total_timesteps=learning_starts + warmup + steps, callback=clock)
    end = time.perf_counter()
    start_time, start_steps = clock.start
    return (model.num_timesteps - start_steps) / (end - start_time)


def env_step_seconds(n: int = 5000) -> float:
    from td3walker.envs import make_env

    env = make_env(ENV_ID)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - start) / n


def _spec_and_state(width: int, batch_size: int, layer_norm: bool):
    import jax

    from td3walker import td3
    from td3walker.config import AlgorithmConfig

    algorithm = AlgorithmConfig(hidden_width=width, batch_size=batch_size, critic_layer_norm=layer_norm)
    spec = td3.TD3Spec.from_config(algorithm, 24, 4, (-1.0,) * 4, (1.0,) * 4)
    return spec, td3.init(spec, jax.random.PRNGKey(0))


def _random_batch(n: int, rng: np.random.Generator):
    from td3walker import replay as replay_lib

    return replay_lib.Batch(rng.standard_normal((n, 24), np.float32), rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                            rng.standard_normal(n).astype(np.float32), rng.standard_normal((n, 24), np.float32),
                            np.zeros(n, np.float32))


def update_seconds(width: int, batch_size: int = 256, n_chunks: int = 20, chunk: int = 64,
                   layer_norm: bool = False) -> float:
    """Seconds per td3walker update, timed over chunks of `chunk` updates on a 1M buffer."""
    import jax

    from td3walker import replay as replay_lib
    from td3walker import td3

    spec, state = _spec_and_state(width, batch_size, layer_norm)
    replay = replay_lib.empty(COMMON["buffer_size"], 24, 4)
    data = _random_batch(chunk, np.random.default_rng(0))
    learn = td3.make_learn(spec, chunk)
    for _ in range(20):  # fill a little, and compile
        state, replay, metrics = learn(state, replay, data, chunk, 0)
    groups = chunk // spec.policy_delay  # the chunk's updates, in groups of a delay's critic updates
    state, replay, metrics = learn(state, replay, data, chunk, groups)
    jax.block_until_ready(metrics)
    start = time.perf_counter()
    for _ in range(n_chunks):
        state, replay, metrics = learn(state, replay, data, chunk, groups)
    jax.block_until_ready(metrics)
    return (time.perf_counter() - start) / (n_chunks * groups * spec.policy_delay)


def update_flops(width: int, batch_size: int = 256, layer_norm: bool = False) -> float:
    """XLA's FLOP count of one td3walker update: a critic update and 1/policy_delay of an actor update."""
    import jax

    from td3walker import td3

    spec, state = _spec_and_state(width, batch_size, layer_norm)
    batch = _random_batch(spec.batch_size, np.random.default_rng(1))

    def flops_of(fn, *args) -> float:
        cost = jax.jit(fn).lower(*args).compile().cost_analysis()
        return float((cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"])

    eps = td3.smoothing_noise(spec, jax.random.PRNGKey(2), (spec.batch_size, spec.act_dim))
    critic = flops_of(lambda s, b, e: td3.critic_update(spec, s, b, e), state, batch, eps)
    actor = flops_of(lambda s, b: td3.actor_and_target_update(spec, s, b), state, batch)
    return critic + actor / spec.policy_delay


def matmul_rate(n: int, k: int, repeats: int) -> float:
    """FLOP/s of a chain of (n, k) @ (k, k) matmuls in XLA."""
    import jax
    import jax.numpy as jnp

    a = jnp.asarray(np.random.default_rng(0).random((n, k), np.float32))
    w = jnp.asarray(np.random.default_rng(1).random((k, k), np.float32) / k)
    chain = jax.jit(lambda a, w: jax.lax.fori_loop(0, repeats, lambda i, x: jnp.maximum(x @ w, 0.0), a))
    jax.block_until_ready(chain(a, w))
    start = time.perf_counter()
    jax.block_until_ready(chain(a, w))
    return 2 * n * k * k * repeats / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[120, 190, 256])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256], help="mini-batch sizes (default 256)")
    parser.add_argument("--steps", type=int, default=4000, help="measured env steps per learner (default 4000)")
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--warmup", type=int, default=500, help="peers: steps after learning starts left out")
    parser.add_argument("--peers", nargs="*", default=["sb3", "sbx"], choices=["sb3", "sbx"])
    parser.add_argument("--critic-layer-norm", action="store_true",
                        help="td3walker with layer-normed critics (algorithm.critic_layer_norm); td3walker alone")
    parser.add_argument("--learner-threads", type=int, default=0,
                        help="threads of JAX's CPU backend for the whole process, so for td3walker and sbx alike, "
                             "and torch's for SB3 (training.learner_threads; default 0: one per core)")
    args = parser.parse_args()
    if min(args.batch_sizes) < 1 or min(args.widths) < 1:
        parser.error("--widths and --batch-sizes must be positive integers")
    if args.learner_threads < 0:
        parser.error("--learner-threads must be >= 0 (0: one per core)")
    if args.steps < 1:
        parser.error("--steps must be >= 1")
    if args.critic_layer_norm and args.peers:
        parser.error("--critic-layer-norm measures td3walker alone (the peers' TD3 has no layer-normed critics): "
                     "pass --peers with no name")
    from td3walker.errors import ConfigError

    configs = {}
    for width, batch in itertools.product(args.widths, args.batch_sizes):  # refused before any measuring
        try:
            configs[width, batch] = td3walker_config(width, batch, args.learning_starts, args.steps,
                                                     args.critic_layer_norm, args.learner_threads)
        except ConfigError as exc:
            parser.error(f"td3walker refuses --widths {width} --batch-sizes {batch}: {exc}")
    for peer in args.peers:  # fail before any measuring, not halfway through it
        module = {"sb3": "stable_baselines3", "sbx": "sbx"}[peer]
        if importlib.util.find_spec(module) is None:
            parser.error(f"--peers {peer} needs {module}: pip install -e '.[bench]', or pass --peers with no name "
                         "to measure td3walker alone")

    from td3walker import threads

    threads.start_backend(args.learner_threads)  # before any measuring starts JAX
    rows = []
    env_s = env_step_seconds()
    big = matmul_rate(2048, 2048, 3)
    for width, batch in itertools.product(args.widths, args.batch_sizes):
        row = {"width": width, "batch": batch}
        row["td3walker"] = td3walker_speed(configs[width, batch])
        for peer in args.peers:
            row[peer] = peer_speed(peer, width, batch, args.learning_starts, args.warmup, args.steps,
                                   args.learner_threads)
        row["update_ms"] = update_seconds(width, batch, layer_norm=args.critic_layer_norm) * 1e3
        flops = update_flops(width, batch, layer_norm=args.critic_layer_norm)
        small = matmul_rate(batch, width, 200)
        row["mflop"] = flops / 1e6
        row["floor_big_ms"] = flops / big * 1e3
        row["floor_small_ms"] = flops / small * 1e3
        rows.append(row)
        print(row, file=sys.stderr, flush=True)

    peak_rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"# Throughput, {datetime.date.today()}, {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()}")
    print(f"command: python benchmarks/throughput.py {' '.join(sys.argv[1:])}".rstrip())
    if args.critic_layer_norm:
        print("td3walker with layer-normed critics (algorithm.critic_layer_norm = true)")
    if args.learner_threads:
        print(f"JAX's CPU backend on {args.learner_threads} thread(s) (training.learner_threads), for sbx too; "
              f"torch on as many for SB3")
    print(f"env step alone: {env_s * 1e6:.0f} us ({1 / env_s:.0f} steps/s); "
          f"large matmul: {big / 1e9:.0f} GFLOP/s; peak RSS of this process {peak_rss_mib:.0f} MiB\n")
    head = ["width", "batch", "td3walker steps/s"] + [f"{p} steps/s" for p in args.peers] + \
           [f"td3walker/{p}" for p in args.peers] + ["update alone ms", "MFLOP/update", "floor ms (large / small matmul)"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        cells = [str(r["width"]), str(r["batch"]), f"{r['td3walker']:.0f}"] + [f"{r[p]:.0f}" for p in args.peers] + \
                [f"{r['td3walker'] / r[p]:.2f}x" for p in args.peers] + \
                [f"{r['update_ms']:.2f}", f"{r['mflop']:.0f}", f"{r['floor_big_ms']:.2f} / {r['floor_small_ms']:.2f}"]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

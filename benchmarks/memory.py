"""Memory of a full replay buffer: resident size with 1M transitions at width 190, the extra
peak while a checkpoint of it is written, and what its fsync costs.

    python benchmarks/memory.py [--capacity 1000000] [--width 190] [--folder DIR]

The store is float32 (obs, action, reward, next_obs, terminal: 54 floats, 216 bytes a
transition at 24 observations and 4 actions). The whole-run figure (the peak RSS of a real
1M-transition hardcore run) is in docs/notes/results.md.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def status(field: str) -> int:
    """VmRSS or VmHWM of this process in MiB."""
    line = next(l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith(field))
    return int(line.split()[1]) // 1024


def main() -> None:
    import jax
    import numpy as np

    from td3walker import checkpoint, files, td3
    from td3walker.config import AlgorithmConfig
    from td3walker import replay as replay_lib

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parser.add_argument("--width", type=int, default=190)
    parser.add_argument("--folder", help="where the checkpoints are written (default: a temporary folder)")
    parser.add_argument("--repeats", type=int, default=3, help="checkpoints timed each way")
    args = parser.parse_args()

    spec = td3.TD3Spec.from_config(AlgorithmConfig(hidden_width=args.width), 24, 4, (-1.0,) * 4, (1.0,) * 4)
    state = td3.init(spec, jax.random.PRNGKey(0))
    before = status("VmRSS")
    replay = replay_lib.empty(args.capacity, 24, 4)  # as training allocates it: every page written
    replay = replay._replace(size=jax.numpy.int32(args.capacity))  # and checkpoint it as full
    jax.block_until_ready(replay)
    stored = sum(np.asarray(v).nbytes for v in replay) / 2**20
    held = status("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak (VmHWM) to the current size
    with tempfile.TemporaryDirectory(dir=args.folder) as folder:
        checkpoint.save(Path(folder) / "c.safetensors", state, replay, {}, {})
        size = (Path(folder) / "c.safetensors").stat().st_size / 2**20
        peak = status("VmHWM")
        timings = {}
        for label, fsync in (("with fsync", os.fsync), ("without fsync", lambda fd: None)):
            files.os.fsync = fsync  # the one call that makes a write durable
            seconds = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                checkpoint.save(Path(folder) / "c.safetensors", state, replay, {}, {})
                seconds.append(time.perf_counter() - start)
            timings[label] = min(seconds)
        files.os.fsync = os.fsync
    print(f"replay of {args.capacity} transitions: {stored:.0f} MiB of arrays; process RSS {held} MiB "
          f"({held - before} MiB more than before it)")
    print(f"writing a checkpoint of it ({size:.0f} MiB file): peak RSS {peak} MiB, {peak - held} MiB above")
    print(f"a checkpoint write, best of {args.repeats}: {timings['with fsync']:.2f} s with fsync, "
          f"{timings['without fsync']:.2f} s without ({timings['with fsync'] - timings['without fsync']:+.2f} s)")


if __name__ == "__main__":
    main()

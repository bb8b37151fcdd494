"""Full training state on disk: learner (networks, targets, optimiser moments, RNG key,
counters), replay buffer, and the loop's own state as JSON metadata.

One safetensors file per checkpoint, written durably to a temporary name and renamed into
place (``files.write_atomic``). The checkpoint before it is kept as
``checkpoint-previous.safetensors`` until the new one is on disk, and a resume falls back to it,
saying so, when the newest is missing or unreadable. Nothing is pickled: arrays are named by
their pytree path, metadata is JSON.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from td3walker import files
from td3walker import replay as replay_lib
from td3walker.errors import CheckpointError
from td3walker.td3 import LearnerState

FORMAT = "td3walker-checkpoint-1"
CHECKPOINT_NAME = "checkpoint.safetensors"
PREVIOUS_NAME = "checkpoint-previous.safetensors"  # the one before, until the newest is durable


def _named_leaves(tree) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def save(path: Path, state: LearnerState, replay: replay_lib.Replay, loop: dict[str, Any],
         loop_arrays: dict[str, np.ndarray] | None = None) -> Path:
    """Write the checkpoint durably and atomically, keeping the one before it beside it. The
    replay buffer is stored only up to its fill; ``loop_arrays`` are the loop's own arrays
    (stored as ``loop.NAME``)."""
    tensors = {f"learner{name}": value for name, value in _named_leaves(state).items()}
    for name, value in (loop_arrays or {}).items():
        tensors[f"loop.{name}"] = np.asarray(value)
    size = int(replay.size)
    for name, value in replay_lib.to_numpy(replay).items():
        tensors[f"replay.{name}"] = value[:size] if value.ndim else value
    # C order without a copy where it already is (the buffer is a view of the learner's arrays)
    tensors = {k: v if v.flags.c_contiguous else np.array(v, order="C") for k, v in tensors.items()}
    meta = {"format": FORMAT, "replay_capacity": int(replay.reward.shape[0]), "loop": loop}
    return files.write_safetensors(path, tensors, {"td3walker": json.dumps(meta)},
                                   keep_previous=path.with_name(PREVIOUS_NAME))


def usable(path: Path) -> Path:
    """The checkpoint to resume from: ``path``, or the one kept before it when ``path`` is missing
    or unreadable (a power loss mid-write), said on stderr; a CheckpointError if neither reads."""
    try:
        _read(path, with_arrays=False)
        return path
    except CheckpointError as newest:
        previous = path.with_name(PREVIOUS_NAME)
        if not previous.is_file():
            raise
        _read(previous, with_arrays=False)
        print(f"td3walker: {newest}; using the checkpoint before it, {previous}", file=sys.stderr)
        return previous


def load(path: Path, template: LearnerState, capacity: int) -> tuple[LearnerState, replay_lib.Replay, dict, dict]:
    """Read a checkpoint into the structure of ``template`` (a freshly initialised learner of
    the same config); every array's name and shape must match. Returns (learner, replay,
    loop metadata, loop arrays)."""
    meta, tensors = _read(path, with_arrays=True)
    stored_capacity = meta["replay_capacity"]
    if stored_capacity > capacity:
        raise CheckpointError(f"{path}: replay capacity {stored_capacity} is above the config's {capacity}")
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    restored = []
    for key_path, leaf in leaves:
        name = f"learner{jax.tree_util.keystr(key_path)}"
        if name not in tensors or tensors[name].shape != np.shape(leaf):
            raise CheckpointError(f"{path}: '{name}' is missing or has the wrong shape for this config")
        restored.append(jnp.asarray(tensors[name], dtype=leaf.dtype))
    state = jax.tree_util.tree_unflatten(treedef, restored)
    arrays = {}
    for name, blank in replay_lib.empty_numpy(capacity, *_replay_dims(template)).items():
        stored = tensors.get(f"replay.{name}")
        if stored is None or stored.ndim != blank.ndim or stored.shape[1:] != blank.shape[1:]:
            raise CheckpointError(f"{path}: replay '{name}' is missing or has the wrong shape")
        if blank.ndim:
            blank[: len(stored)] = stored
            arrays[name] = blank
        else:
            arrays[name] = stored
    if stored_capacity < capacity:  # a branch's larger buffer: a full ring oldest first, then filled on after it
        size, oldest = int(arrays["size"]), int(arrays["position"])
        if size == stored_capacity and oldest:
            for value in arrays.values():
                if value.ndim:
                    value[:size] = np.roll(value[:size], -oldest, axis=0)
        arrays["position"] = np.asarray(size, np.int32)
    loop_arrays = {name[len("loop."):]: value for name, value in tensors.items() if name.startswith("loop.")}
    return state, replay_lib.from_numpy(arrays), meta["loop"], loop_arrays


def read_loop_state(path: Path) -> dict:
    """The loop's JSON state of a checkpoint (env steps, episodes, ...), without its arrays."""
    loop = _read(path, with_arrays=False)[0]["loop"]
    if "env_steps" not in loop:
        raise CheckpointError(f"{path}: corrupt checkpoint metadata (missing loop.env_steps)")
    return loop


def _read(path: Path, with_arrays: bool) -> tuple[dict, dict[str, np.ndarray]]:
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = json.loads((f.metadata() or {})["td3walker"])
            tensors = {name: f.get_tensor(name) for name in f.keys()} if with_arrays else {}
    except (SafetensorError, OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else meta
        raise CheckpointError(f"{path}: not a td3walker checkpoint (format {found!r})")
    missing = [key for key in ("replay_capacity", "loop") if key not in meta]
    if missing or not isinstance(meta["loop"], dict):
        raise CheckpointError(f"{path}: corrupt checkpoint metadata (missing {', '.join(missing) or 'loop'})")
    return meta, tensors


def _replay_dims(state: LearnerState) -> tuple[int, int]:
    obs_dim = state.actor[0]["w"].shape[0]
    act_dim = state.actor[-1]["w"].shape[1]
    return obs_dim, act_dim

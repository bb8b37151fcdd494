"""Policy: the deterministic actor in numpy, and its file format; Ensemble: the mean action of several.

A policy file is safetensors: the actor's layers as ``actor.{i}.w`` / ``actor.{i}.b``
plus one JSON metadata entry (env id, sizes, action bounds, preset, steps trained, eval
score). Loading never unpickles anything; acting needs numpy only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from td3walker.errors import PolicyFileError, StorageError

FORMAT = "td3walker-policy-1"
POLICY_NAME = "policy.safetensors"  # a run directory's final policy
BEST_NAME = "best.safetensors"  # and its best by evaluation
AVERAGE_NAME = "average.safetensors"  # and, if asked for, the average of its evaluated policies
EVAL_POLICIES = "eval-policies"  # and every evaluated policy, as eval-policies/step-N.safetensors
SNAPSHOTS = "snapshots"  # with training.snapshot_every: unevaluated policies, snapshots/step-N.safetensors
METADATA_KEY = "td3walker"
LAYER_NORM_EPS = 1e-5  # networks.layer_norm's, which the learner's actor uses


@dataclass
class Policy:
    """``Policy(obs)`` maps one observation (obs_dim,) or a batch (n, obs_dim) to float32
    actions within the bounds: tanh(MLP(obs)) scaled onto [action_low, action_high]. With
    ``metadata["actor_layer_norm"]`` true, the MLP has a layer norm before each ReLU."""

    layers: list[dict[str, np.ndarray]]
    action_low: np.ndarray
    action_high: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.layers = [{"w": np.asarray(l["w"], np.float32), "b": np.asarray(l["b"], np.float32)} for l in self.layers]
        self.action_low = np.asarray(self.action_low, np.float32)
        self.action_high = np.asarray(self.action_high, np.float32)
        self._scale = (self.action_high - self.action_low) / 2
        self._offset = (self.action_high + self.action_low) / 2

    @property
    def layer_norm(self) -> bool:
        return bool(self.metadata.get("actor_layer_norm", False))

    @property
    def obs_dim(self) -> int:
        return self.layers[0]["w"].shape[0]

    @property
    def act_dim(self) -> int:
        return self.layers[-1]["w"].shape[1]

    @property
    def env_id(self) -> str | None:
        return self.metadata.get("env_id")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The actions computed in float64 and rounded to float32 once, so that they do not depend on
        how the CPU's vector units round a float32 sum: a walker's physics turns such last digits into
        another episode (docs/notes/results.md, 2026-12-18)."""
        return self._act(obs, np.float64)

    def act_float32(self, obs: np.ndarray) -> np.ndarray:
        """The same actions computed in float32 throughout: training explores and evaluates with
        it (faster, and its runs stay as they were), so its last digits depend on the CPU."""
        return self._act(obs, np.float32)

    def _act(self, obs: np.ndarray, dtype) -> np.ndarray:
        x = np.asarray(obs, np.float32)
        if x.shape[-1:] != (self.obs_dim,) or x.ndim not in (1, 2):
            raise ValueError(f"expected an observation of shape ({self.obs_dim},) or (n, {self.obs_dim}), got {x.shape}")
        x = x.astype(dtype, copy=False)
        normalise = self.layer_norm
        for layer in self.layers[:-1]:
            x = x @ layer["w"].astype(dtype, copy=False) + layer["b"]
            x = np.maximum(layer_norm(x) if normalise else x, 0.0)
        last = self.layers[-1]
        action = np.tanh(x @ last["w"].astype(dtype, copy=False) + last["b"]) * self._scale + self._offset
        return np.clip(action.astype(np.float32, copy=False), self.action_low, self.action_high)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """SB3-style alias; the actor is deterministic."""
        return self(obs)

    # -- file format ----------------------------------------------------------------
    def save(self, path: str | Path, **metadata: Any) -> Path:
        """Write durably and atomically (``files.write_atomic``); extra keyword args join the metadata."""
        from td3walker.files import write_safetensors

        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot write {path}: {exc.strerror or exc}") from None
        meta = dict(self.metadata, **metadata, format=FORMAT, obs_dim=self.obs_dim, act_dim=self.act_dim,
                    hidden_sizes=[l["w"].shape[1] for l in self.layers[:-1]],
                    action_low=self.action_low.tolist(), action_high=self.action_high.tolist())
        write_safetensors(path, layer_tensors(self.layers), {METADATA_KEY: json.dumps(meta)})
        self.metadata = {k: v for k, v in meta.items() if k not in _DERIVED}
        return path


def layer_norm(x: np.ndarray, eps: float = LAYER_NORM_EPS) -> np.ndarray:
    """``networks.layer_norm`` in numpy: each row to zero mean and unit variance, in x's dtype."""
    centred = x - x.mean(axis=-1, keepdims=True)
    return centred / np.sqrt((centred * centred).mean(axis=-1, keepdims=True) + x.dtype.type(eps))


def layer_tensors(layers: list[dict[str, np.ndarray]], prefix: str = "actor") -> dict[str, np.ndarray]:
    """An MLP's layers as flat named tensors, ``PREFIX.{i}.w`` / ``PREFIX.{i}.b``."""
    return {f"{prefix}.{i}.{name}": np.ascontiguousarray(layer[name]) for i, layer in enumerate(layers)
            for name in ("w", "b")}


def layers_from_tensors(tensors: dict[str, np.ndarray], n_layers: int, prefix: str = "actor") -> list[dict]:
    """The inverse of ``layer_tensors`` (a missing tensor raises KeyError naming it)."""
    return [{"w": tensors[f"{prefix}.{i}.w"], "b": tensors[f"{prefix}.{i}.b"]} for i in range(n_layers)]


_DERIVED = ("format", "obs_dim", "act_dim", "hidden_sizes", "action_low", "action_high")


def load_policy_file(path: str | Path) -> Policy:
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"policy file not found: {path}")
    try:
        with safe_open(str(path), framework="numpy") as f:
            # checked before any tensor is read (a checkpoint holds a large replay buffer)
            meta = _policy_metadata(path, (f.metadata() or {}).get(METADATA_KEY))
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise PolicyFileError(f"{path}: not a readable safetensors policy file ({exc})") from None
    try:
        n_layers = len(meta["hidden_sizes"]) + 1
        layers = layers_from_tensors(tensors, n_layers)
        policy = Policy(layers, np.asarray(meta["action_low"]), np.asarray(meta["action_high"]),
                        {k: v for k, v in meta.items() if k not in _DERIVED})
        _check_shapes(path, policy, meta)
    except (KeyError, ValueError, TypeError) as exc:
        detail = f"no {exc}" if isinstance(exc, KeyError) else str(exc)
        raise PolicyFileError(f"{path}: corrupt policy metadata or tensors ({detail})") from None
    return policy


def _policy_metadata(path: Path, raw_meta: str | None) -> dict[str, Any]:
    """The file's td3walker metadata as a dict, or a PolicyFileError saying why it is not a policy's."""
    if raw_meta is None:
        raise PolicyFileError(f"{path}: safetensors file without td3walker metadata")
    corrupt = f"{path}: corrupt policy metadata or tensors"
    try:
        meta = json.loads(raw_meta)
    except ValueError as exc:
        raise PolicyFileError(f"{corrupt} ({exc})") from None
    if not isinstance(meta, dict):
        raise PolicyFileError(f"{corrupt} (metadata is {type(meta).__name__}, expected a JSON object)")
    if str(meta.get("format", "")).startswith("td3walker-checkpoint"):  # checkpoint.FORMAT (that module needs JAX)
        raise PolicyFileError(f"{path} is a training checkpoint, not a policy: give its run directory "
                              f"or the {POLICY_NAME} in it")
    if meta.get("format") != FORMAT:
        raise PolicyFileError(f"{corrupt} (format is {meta.get('format')!r}, expected {FORMAT!r})")
    return meta


def _check_shapes(path: Path, policy: Policy, meta: dict[str, Any]) -> None:
    sizes = [meta["obs_dim"]] + list(meta["hidden_sizes"]) + [meta["act_dim"]]
    for i, layer in enumerate(policy.layers):
        expected_w, expected_b = (sizes[i], sizes[i + 1]), (sizes[i + 1],)
        if layer["w"].shape != expected_w or layer["b"].shape != expected_b:
            raise PolicyFileError(f"{path}: layer {i} has shapes {layer['w'].shape}/{layer['b'].shape}, "
                                  f"metadata says {expected_w}/{expected_b}")
    if meta.get("obs_history", 1) != 1:  # a removed switch; files written before carry 1
        raise PolicyFileError(f"{path}: trained with env.obs_history = {meta['obs_history']!r}, which td3walker "
                              f"no longer has (policies of the observation alone, 1, still load)")
    if not isinstance(meta.get("actor_layer_norm", False), bool):
        raise PolicyFileError(f"{path}: corrupt policy metadata (actor_layer_norm is {meta['actor_layer_norm']!r}, "
                              f"expected true or false)")
    if policy.action_low.shape != (policy.act_dim,) or policy.action_high.shape != (policy.act_dim,):
        raise PolicyFileError(f"{path}: action bounds do not match the action size {policy.act_dim}")
    for i, layer in enumerate(policy.layers):
        for name in ("w", "b"):
            if not np.isfinite(layer[name]).all():
                raise PolicyFileError(f"{path}: corrupt policy (layer {i} has a weight that is NaN or infinite)")
    if not (np.isfinite(policy.action_low).all() and np.isfinite(policy.action_high).all()) \
            or (policy.action_low > policy.action_high).any():
        raise PolicyFileError(f"{path}: corrupt policy (its action bounds are not finite, or low > high)")
    env_id = meta.get("env_id")
    if env_id is not None and (not isinstance(env_id, str) or ":" in env_id):
        # gymnasium imports the module of a 'module:Env' id: a file must never make it run code
        raise PolicyFileError(f"{path}: its env id {env_id!r} names a module to import; a policy file may only "
                              f"name a registered env (give one with --env)")


def average_policies(policies: Sequence[Policy]) -> Policy:
    """The policy whose weights are the element-wise mean of ``policies``' weights: stochastic
    weight averaging (Izmailov et al. 2018; Nikishin et al. 2018 for deep RL). Meant for the
    policies one run evaluated along the way, which share an architecture and an env."""
    if not policies:
        raise PolicyFileError("no policies to average")
    first = policies[0]
    shapes = [(l["w"].shape, l["b"].shape) for l in first.layers]
    for i, other in enumerate(policies[1:], start=1):
        if [(l["w"].shape, l["b"].shape) for l in other.layers] != shapes:
            raise PolicyFileError(f"policy {i} has other layer sizes than policy 0: cannot average them")
        if other.env_id != first.env_id:
            raise PolicyFileError(f"policy {i} is for {other.env_id!r}, policy 0 for {first.env_id!r}")
        if not (np.array_equal(other.action_low, first.action_low) and np.array_equal(other.action_high, first.action_high)):
            raise PolicyFileError(f"policy {i} has other action bounds than policy 0")
        if other.layer_norm != first.layer_norm:
            raise PolicyFileError(f"policy {i} {'has' if other.layer_norm else 'lacks'} the actor's layer norm and "
                                  f"policy 0 {'has' if first.layer_norm else 'lacks'} it: cannot average them")
    layers = [{name: np.mean([p.layers[i][name] for p in policies], axis=0, dtype=np.float64)
               for name in ("w", "b")} for i in range(len(shapes))]
    # the average has trained as long as its latest member: keep that one's metadata
    steps = [p.metadata.get("steps_trained") for p in policies]
    latest = max(policies, key=lambda p: p.metadata.get("steps_trained") or 0)
    metadata = {k: v for k, v in latest.metadata.items() if k not in ("eval_score", "eval_episodes")}
    metadata.update(averaged_policies=len(policies), averaged_steps=steps)
    return Policy(layers, first.action_low, first.action_high, metadata)


class Ensemble:
    """The mean action of several policies of one env: ``Ensemble(members)(obs)`` is the float32
    mean of the members' float32 actions, summed member by member (the same on every CPU). Within
    the bounds, since each member's action is."""

    def __init__(self, members: Sequence[Policy]) -> None:
        if len(members) < 2:
            raise PolicyFileError(f"an ensemble needs at least two policies, got {len(members)}")
        first = members[0]
        for i, other in enumerate(members[1:], start=1):
            if (other.obs_dim, other.act_dim) != (first.obs_dim, first.act_dim):
                raise PolicyFileError(f"policy {i} takes {other.obs_dim} observations and gives {other.act_dim} "
                                      f"actions, policy 0 {first.obs_dim} and {first.act_dim}: cannot ensemble them")
            if other.env_id != first.env_id:
                raise PolicyFileError(f"policy {i} is for {other.env_id!r}, policy 0 for {first.env_id!r}")
        self.members = list(members)

    obs_dim = property(lambda self: self.members[0].obs_dim)
    act_dim = property(lambda self: self.members[0].act_dim)
    env_id = property(lambda self: self.members[0].env_id)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.mean([member(obs) for member in self.members], axis=0)


def eval_policy_path(run_dir: str | Path, step: int) -> Path:
    """Where a run keeps the policy it evaluated at env step ``step``."""
    return Path(run_dir) / EVAL_POLICIES / f"step-{step}.safetensors"


def snapshot_path(run_dir: str | Path, step: int) -> Path:
    """Where a run with training.snapshot_every keeps the policy it had at env step ``step``."""
    return Path(run_dir) / SNAPSHOTS / f"step-{step}.safetensors"


def evaluated_policy_files(run_dir: str | Path) -> dict[int, Path]:
    """The policies a run evaluated during training, by env step: RUN_DIR/eval-policies/step-N.safetensors."""
    if not (Path(run_dir) / EVAL_POLICIES).is_dir():
        raise PolicyFileError(f"{run_dir} has no {EVAL_POLICIES}/ folder (is it a run directory that evaluated?)")
    return step_files(Path(run_dir) / EVAL_POLICIES)


def snapshot_files(run_dir: str | Path) -> dict[int, Path]:
    """A run's snapshots (training.snapshot_every), by env step: RUN_DIR/snapshots/step-N.safetensors."""
    if not (Path(run_dir) / SNAPSHOTS).is_dir():
        raise PolicyFileError(f"{run_dir} has no {SNAPSHOTS}/ folder (was it trained with training.snapshot_every?)")
    return step_files(Path(run_dir) / SNAPSHOTS)


def step_files(folder: Path) -> dict[int, Path]:
    """FOLDER/step-N.safetensors by N, in order."""
    files = {}
    for path in folder.glob("step-*.safetensors"):
        step = path.name[len("step-"):-len(".safetensors")]
        if step.isdigit():
            files[int(step)] = path
    return dict(sorted(files.items()))


def average_evaluated_policies(run_dir: str | Path, from_step: int = 0, to_step: int | None = None) -> Policy:
    """``average_policies`` of the policies ``run_dir`` evaluated at env steps ``from_step`` to
    ``to_step`` (both included; None: to the last)."""
    files = evaluated_policy_files(run_dir)
    chosen = [path for step, path in files.items() if step >= from_step and (to_step is None or step <= to_step)]
    if not chosen:
        have = f"steps {min(files)} to {max(files)}" if files else "none"
        upto = "the last" if to_step is None else str(to_step)
        raise PolicyFileError(f"{run_dir}: no evaluated policy from step {from_step} to {upto} (it has {have})")
    return average_policies([load_policy_file(path) for path in chosen])

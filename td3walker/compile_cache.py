"""A disk cache of the compiled learner, so that a run does not wait for XLA to compile it again.

Compiling the jitted learner (``td3.make_learn``) takes seconds on this project's 2-core
machine, and the run waits for it at its first chunk: with layer-normed critics about 7 s alone
and 35 s beside two trainings (benchmarks/RESULTS.md, "SB3 on one torch thread too, and a
compile cache"). JAX's persistent compilation cache writes the compiled program to disk; a
later run with the same networks and settings (same program, same JAX) loads it instead, and
computes the same numbers bit for bit.

Where it is kept: ``$TD3WALKER_COMPILE_CACHE`` if set (``off`` turns it off), else
``$XDG_CACHE_HOME/td3walker/xla`` or ``~/.cache/td3walker/xla``. A directory that JAX itself was
given (``JAX_COMPILATION_CACHE_DIR``) is used as it is. The cache holds programs that JAX runs, so
it is made private to the user (JAX: "do not share a compilation cache with users you do not trust").
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache

VARIABLE = "TD3WALKER_COMPILE_CACHE"
MAX_BYTES = 256 * 2**20  # JAX evicts the least recently used programs beyond this (one is ~0.5 MiB)


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "td3walker" / "xla"


def enable() -> Path | None:
    """Point JAX's compilation cache at td3walker's directory; returns the directory in use
    (None: no cache). A directory that cannot be made is warned about, and runs go on without
    a cache."""
    if jax.config.jax_compilation_cache_dir:  # the user's own choice, for JAX
        return Path(jax.config.jax_compilation_cache_dir)
    setting = os.environ.get(VARIABLE, "").strip()
    if setting.lower() == "off":
        return None
    path = Path(setting).expanduser() if setting else default_dir()
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError("not writable")
    except OSError as exc:
        warnings.warn(f"{VARIABLE}: cannot keep compiled programs in {path} ({exc}); compiling without a cache "
                      f"(set {VARIABLE}=off to silence this)", RuntimeWarning, stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    compilation_cache.set_cache_dir(str(path))
    compilation_cache.reset_cache()  # JAX decides once per process whether to cache: ask it again
    return path

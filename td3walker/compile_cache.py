"""A disk cache of the compiled learner, so that a run does not wait for XLA to compile it again.

Compiling the jitted learner (``td3.make_learn``) takes seconds, and the run waits for it at
its first chunk (docs/notes/results.md). JAX's persistent compilation cache writes the compiled
program to disk; a later run with the same networks and settings (same program, same JAX)
loads it instead, and computes the same numbers bit for bit.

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


def default_dir() -> Path | None:
    """$XDG_CACHE_HOME/td3walker/xla or ~/.cache/td3walker/xla; None where neither names an absolute path."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        home = os.environ.get("HOME", "")
        if not os.path.isabs(home):  # e.g. HOME="": no cache rather than one at /.cache
            return None
        base = os.path.join(home, ".cache")
    return Path(base) / "td3walker" / "xla"


def _loose(path: Path) -> str | None:
    """Why ``path`` (or a folder above it) lets others put programs in it, if it does."""
    for folder in [path, *path.parents]:
        try:
            mode = folder.stat()
        except OSError:
            continue
        sticky = mode.st_mode & 0o1000
        if mode.st_mode & 0o002 and not (sticky and folder != path):  # /tmp is world-writable but sticky
            return f"{folder} is writable by every user"
        if folder == path and mode.st_uid != os.getuid():
            return f"{folder} belongs to another user"
    return None


def enable() -> Path | None:
    """Point JAX's compilation cache at td3walker's directory; returns the directory in use
    (None: no cache). A directory that cannot be made is warned about, and runs go on without
    a cache."""
    if jax.config.jax_compilation_cache_dir:  # the user's own choice, for JAX
        return Path(jax.config.jax_compilation_cache_dir)
    setting = os.environ.get(VARIABLE, "").strip()
    if setting.lower() == "off":
        return None
    where = f"{VARIABLE}={setting}" if setting else "the compile cache"
    path = Path(setting).expanduser() if setting else default_dir()
    if path is None:
        _warn(f"{where}: no home directory to keep compiled programs in (HOME is not an absolute path)")
        return None
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError("not writable")
    except OSError as exc:
        _warn(f"{where}: cannot keep compiled programs in {path} ({exc})")
        return None
    loose = _loose(path)
    if loose:  # JAX runs what is in it: as ssh refuses a key file others can write
        _warn(f"{where}: not using {path}, since {loose} and JAX runs the programs kept there")
        return None
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    compilation_cache.set_cache_dir(str(path))
    compilation_cache.reset_cache()  # JAX decides once per process whether to cache: ask it again
    return path


def _warn(message: str) -> None:
    warnings.warn(f"{message}; compiling without a cache (set {VARIABLE}=off to silence this)", RuntimeWarning,
                  stacklevel=3)

"""Durable, atomic file writes: a temporary file of our own name, fsynced, renamed into place,
then the directory fsynced (as SQLite and etcd do), so that neither a killed process nor a
power loss leaves half a file. Temporaries are named ``.NAME.tmp-PID`` beside their target;
``remove_orphans`` clears those a killed process left.

Safetensors files are written here in the format's own layout (an 8-byte little-endian header
size, a JSON header of dtypes, shapes and byte offsets, then the raw little-endian bytes),
streaming each array from memory without a copy; they are read back with the safetensors
library. A failed write (a full disk, a read-only file system) raises ``StorageError``.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
from pathlib import Path
from typing import Callable, IO

import numpy as np

from td3walker.errors import StorageError

TMP_MARK = ".tmp-"  # in every temporary's name: .NAME.tmp-PID
DTYPES = {np.dtype(np.float32): "F32", np.dtype(np.float64): "F64", np.dtype(np.int32): "I32",
          np.dtype(np.int64): "I64", np.dtype(np.uint32): "U32", np.dtype(np.uint8): "U8", np.dtype(np.bool_): "BOOL"}


def temporary_path(path: Path) -> Path:
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")


def fsync_directory(folder: Path) -> None:
    """Make a rename in ``folder`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: str | Path, write: Callable[[IO[bytes]], None], keep_previous: Path | None = None) -> Path:
    """Call ``write(f)`` on a temporary file, then make it ``path`` durably and atomically; with
    ``keep_previous``, the file ``path`` was becomes that one (only once the new one is durable)."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if keep_previous is not None and path.exists():
            os.replace(path, keep_previous)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise StorageError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_directory(path.parent)
    return path


def write_text(path: str | Path, text: str) -> Path:
    return write_atomic(path, lambda f: f.write(text.encode()))


def write_safetensors(path: str | Path, tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None,
                      keep_previous: Path | None = None) -> Path:
    """Write ``tensors`` (C-contiguous numpy arrays) and string ``metadata`` as a safetensors file."""
    header: dict[str, object] = {"__metadata__": dict(metadata)} if metadata else {}
    arrays, offset = [], 0
    for name in sorted(tensors):  # the library's own order: by name
        array = np.asarray(tensors[name])
        array = array if array.flags.c_contiguous else np.array(array, order="C")  # 0-d stays 0-d
        if array.dtype.byteorder == ">":
            array = array.astype(array.dtype.newbyteorder("<"))
        if array.dtype not in DTYPES:
            raise TypeError(f"{name}: cannot store dtype {array.dtype} in safetensors")
        header[name] = {"dtype": DTYPES[array.dtype], "shape": list(array.shape),
                        "data_offsets": [offset, offset + array.nbytes]}
        arrays.append(array)
        offset += array.nbytes
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)  # the data starts 8-byte aligned

    def write(f: IO[bytes]) -> None:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        for array in arrays:
            if array.nbytes:
                f.write(memoryview(array.reshape(-1)).cast("B"))

    return write_atomic(path, write, keep_previous)


def remove_orphans(folder: Path) -> list[Path]:
    """Delete the temporaries a killed process left in ``folder`` and its subfolders (safetensors'
    own ``.tmpXXXXXX`` files too, which runs before this module wrote); returns them."""
    found = [p for p in folder.rglob(".*") if p.is_file() and (TMP_MARK in p.name or p.name.startswith(".tmp"))]
    found += [p for p in folder.rglob("*.tmp") if p.is_file()]
    for path in found:
        path.unlink(missing_ok=True)
    return found


def ignore_temporaries(folder: str, names: list[str]) -> list[str]:
    """For ``shutil.copytree``: every temporary, ours and safetensors', never copied."""
    return [n for n in names if TMP_MARK in n or n.startswith(".tmp") or n.endswith(".tmp")]


def free_bytes(folder: Path) -> int | None:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None

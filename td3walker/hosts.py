"""The machines a run trained on: RUN_DIR/hosts.csv gets a row each time training starts or
resumes there (when, from which env step, the cores, the CPU and its widest vector unit, JAX's device, Python, JAX and td3walker), so
that a model card says where its policy trained rather than where the card was written.
"""

from __future__ import annotations

import csv
import io
import os
import platform
import warnings
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

from td3walker import files
from td3walker.errors import TD3WalkerError

HOSTS_NAME = "hosts.csv"
FIELDS = ("started", "env_steps", "cores", "cpu", "device", "python", "jax", "td3walker", "vector_units")
REQUIRED = FIELDS[:-1]  # files written before vector_units was kept have no such column
VECTOR_UNITS = ("avx512f", "avx2", "avx", "neon", "asimd")  # the widest first: XLA's float rounding follows them


def cpuinfo() -> str:
    """Linux's /proc/cpuinfo, '' where there is none."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_name() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what platform knows."""
    for line in cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def vector_units(info: str | None = None) -> str:
    """The CPU's widest vector instruction set from /proc/cpuinfo's flags ('avx512f', 'avx2', ...), else '-'."""
    flags = next((line.split(":", 1)[1].split() for line in (cpuinfo() if info is None else info).splitlines()
                  if line.startswith(("flags", "Features"))), [])
    return next((unit for unit in VECTOR_UNITS if unit in flags), "-")


def version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "-"


def this_host(env_steps: int) -> dict[str, str]:
    """This machine, as a hosts.csv row for training that starts at ``env_steps``."""
    import jax

    return {"started": datetime.now(timezone.utc).isoformat(timespec="seconds"), "env_steps": str(env_steps),
            "cores": str(os.cpu_count()), "cpu": cpu_name(), "device": jax.default_backend(),
            "python": platform.python_version(), "jax": version("jax"), "td3walker": version("td3walker"),
            "vector_units": vector_units()}


def describe(row: dict[str, str]) -> str:
    """A row as a card says it: '2 cores (AMD EPYC, avx2), no GPU, Python 3.11.7'."""
    device = "no GPU" if row.get("device", "cpu") == "cpu" else f"JAX on {row['device']}"
    cpu = row["cpu"] if row.get("vector_units") in (None, "", "-") else f"{row['cpu']}, {row['vector_units']}"
    return f"{row['cores']} cores ({cpu}), {device}, Python {row['python']}"


def read_hosts(run_dir: str | Path) -> list[dict[str, str]]:
    """RUN_DIR/hosts.csv's rows, oldest first ([] for a run trained before td3walker kept them)."""
    path = Path(run_dir) / HOSTS_NAME
    if not path.is_file():
        return []
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise TD3WalkerError(f"{path}: not a readable hosts file ({exc})") from None
    for number, row in enumerate(rows, start=2):  # line 1 is the header
        missing = [name for name in REQUIRED if not row.get(name)]
        if missing or not row["env_steps"].isdigit():
            raise TD3WalkerError(f"{path}: line {number} is not a hosts row "
                                 f"({'no ' + ', '.join(missing) if missing else 'env_steps is not a count'})")
    return rows


def record_host(run_dir: str | Path, env_steps: int) -> None:
    """Add this machine to RUN_DIR/hosts.csv (the whole file rewritten atomically: it is a few rows).
    A file it cannot read is left as it is, with a warning: it is a record, not what training needs."""
    try:
        rows = read_hosts(run_dir) + [this_host(env_steps)]
    except TD3WalkerError as exc:
        warnings.warn(f"{exc}; this machine is not added to it", UserWarning, stacklevel=2)
        return
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    files.write_text(Path(run_dir) / HOSTS_NAME, text.getvalue())

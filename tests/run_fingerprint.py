"""A run directory's fingerprint: a hash of every array and row it holds, wall clocks aside.

Two runs with equal fingerprints computed the same numbers bit for bit: checkpoint (learner,
replay buffer, the loop's arrays and counters), every policy file and every CSV row.
``python tests/run_fingerprint.py RUN_DIR [--out FILE.json]`` prints or writes it.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
from pathlib import Path

from safetensors import safe_open

CLOCKS = {"wall_seconds"}  # differ between two runs of the same numbers


def _array_hash(array) -> str:
    return f"{array.dtype}{list(array.shape)}:{hashlib.sha256(array.tobytes()).hexdigest()[:16]}"


def _without_clocks(value):
    if isinstance(value, dict):
        return {k: _without_clocks(v) for k, v in value.items() if k not in CLOCKS}
    if isinstance(value, list):
        return [_without_clocks(v) for v in value]
    return value


def safetensors_fingerprint(path: Path) -> dict:
    with safe_open(str(path), framework="numpy") as f:
        arrays = {name: _array_hash(f.get_tensor(name)) for name in sorted(f.keys())}
        meta = json.loads((f.metadata() or {}).get("td3walker", "{}"))
    return {"arrays": arrays, "metadata": _without_clocks(meta)}


def csv_fingerprint(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k not in CLOCKS} for row in csv.DictReader(f)]


def fingerprint(run_dir: str | Path) -> dict:
    run_dir = Path(run_dir)
    result = {}
    for path in sorted(run_dir.rglob("*.safetensors")):
        result[str(path.relative_to(run_dir))] = safetensors_fingerprint(path)
    for path in sorted(run_dir.glob("*.csv")):
        result[path.name] = csv_fingerprint(path)
    return result


def differences(a: dict, b: dict, limit: int = 10, ignore: tuple[str, ...] = ()) -> list[str]:
    """Where two fingerprints differ, a line each (at most ``limit``); keys named in ``ignore``
    are left out wherever they are."""
    found = []

    def walk(x, y, where):
        if len(found) >= limit:
            return
        if isinstance(x, dict) and isinstance(y, dict):
            for key in sorted((set(x) | set(y)) - set(ignore)):
                if key not in x or key not in y:
                    found.append(f"{where}/{key}: only in {'second' if key in y else 'first'}")
                else:
                    walk(x[key], y[key], f"{where}/{key}")
        elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
            for i, (u, v) in enumerate(zip(x, y)):
                walk(u, v, f"{where}[{i}]")
        elif x != y:
            found.append(f"{where}: {str(x)[:80]} != {str(y)[:80]}")

    walk(a, b, "")
    return found


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--out")
    parser.add_argument("--compare", metavar="FILE.json", help="compare with a fingerprint written before")
    parser.add_argument("--ignore", nargs="*", default=[], metavar="KEY", help="keys left out of the comparison")
    args = parser.parse_args()
    found = fingerprint(args.run_dir)
    if args.out:
        Path(args.out).write_text(json.dumps(found, indent=0, sort_keys=True) + "\n")
    if args.compare:
        diff = differences(json.loads(Path(args.compare).read_text()), found, ignore=tuple(args.ignore))
        print("\n".join(diff) if diff else f"identical: {len(found)} files")
        sys.exit(1 if diff else 0)
    if not args.out:
        print(json.dumps(found, indent=1, sort_keys=True))

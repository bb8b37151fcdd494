"""The benchmark scripts still run against the package's current API (they are not part of the
package, so nothing else imports them)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.fixture(scope="module")
def throughput():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import throughput
        yield throughput
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_throughput_times_an_update_and_counts_its_flops(throughput):
    small_seconds, small_flops = throughput.update_seconds_and_flops(8, n_chunks=1, chunk=4)
    _, wide_flops = throughput.update_seconds_and_flops(16, n_chunks=1, chunk=4)
    assert small_seconds > 0
    assert 0 < small_flops < wide_flops


def test_curve_report_reads_the_committed_hardcore_run():
    run = BENCHMARKS / "learning-runs" / "hardcore-seed0"
    out = subprocess.run([sys.executable, str(BENCHMARKS / "curve_report.py"), str(run)],
                         capture_output=True, text=True, check=True).stdout
    # The run's evaluations.csv: first mean >= 250 at 350,000 env steps, never >= 300.
    row_250 = next(line for line in out.splitlines() if line.startswith("| 250 "))
    assert "350000" in row_250
    row_300 = next(line for line in out.splitlines() if line.startswith("| 300 "))
    assert row_300 == "| 300 | - | - | - | - |"


def test_average_report_plays_single_and_averaged_policies(tmp_path):
    import numpy as np
    from test_policy import write_run_policies

    write_run_policies(tmp_path, np.random.default_rng(8), (1000, 2000, 3000))
    out = subprocess.run([sys.executable, str(BENCHMARKS / "average_report.py"), str(tmp_path), "--single", "1000",
                          "--windows", "2000:3000", "--episodes", "1"], capture_output=True, text=True, check=True).stdout
    rows = [line for line in out.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [row.split(" | ")[0] for row in rows] == ["| step 1000 alone", "| average of 2 from 2000 to 3000"]
    bad = subprocess.run([sys.executable, str(BENCHMARKS / "average_report.py"), str(tmp_path), "--single", "5"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "evaluated no policy at step 5" in bad.stderr

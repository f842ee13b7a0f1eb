"""``benchmarks/timed.py``: the steal share from /proc/stat counters and the wrapper's report."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.timed import cpu_times, steal_share

ROOT = Path(__file__).resolve().parents[1]

STAT = """cpu  100 5 20 300 10 0 5 60 7 0
cpu0 50 2 10 150 5 0 2 30 3 0
intr 12345
"""


def test_cpu_times_sums_the_first_eight_counters_and_takes_the_eighth_as_steal() -> None:
    assert cpu_times(STAT) == (100 + 5 + 20 + 300 + 10 + 0 + 5 + 60, 60)  # guest not added


def test_steal_share_is_the_stolen_part_of_the_interval() -> None:
    assert steal_share((1000, 100), (3000, 900)) == pytest.approx(0.4)
    assert steal_share((1000, 100), (1000, 100)) == 0.0


def test_cpu_times_names_a_malformed_file() -> None:
    with pytest.raises(ValueError, match="no 'cpu' line"):
        cpu_times("intr 1\n")
    with pytest.raises(ValueError, match="3 counters"):
        cpu_times("cpu 1 2 3\n")


def test_the_wrapper_passes_the_exit_code_and_reports_wall_cpu_and_steal() -> None:
    command = [
        sys.executable,
        str(ROOT / "benchmarks" / "timed.py"),
        "--",
        sys.executable,
        "-c",
        "import sys; sum(range(10**6)); sys.exit(3)",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 3
    report = done.stderr.strip().splitlines()[-1]
    assert report.startswith("[timed] exit 3; wall ")
    assert "CPU " in report and "steal " in report

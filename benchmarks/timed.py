"""Run a command and report its wall time, its CPU time and the machine's steal time meanwhile.

    python benchmarks/timed.py -- make train
    python benchmarks/timed.py --interval 60 -- python train.py stage=2d

On a virtual machine the hypervisor may run other guests on this machine's cores: the kernel
counts that as *steal* time (``/proc/stat``), and a command then takes longer in wall time for
no reason of its own (measured on the project's 2-core EPYC: 40 % of the cores' time stolen
in a 10-s sample at the start of one run of ``make train``). A wall time is only worth
quoting with the steal share beside it. Every ``--interval`` seconds a line on stderr gives
the share over that interval, and at the end the whole run's share, the wall time and the
command's user + system CPU time (which steal does not inflate). Linux only: elsewhere the
steal share is reported as unknown.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

STAT = Path("/proc/stat")


def cpu_times(text: str) -> tuple[int, int]:
    """(total, steal) clock ticks summed over all CPUs, from the ``cpu`` line of /proc/stat.

    The line is ``cpu user nice system idle iowait irq softirq steal guest guest_nice``; guest
    time is already counted in user, so the total is the first eight fields.

    Raises:
        ValueError: no ``cpu`` line, or fewer than eight counters on it.
    """
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu":
            if len(fields) < 9:
                raise ValueError(f"/proc/stat: cpu line has {len(fields) - 1} counters, need 8")
            ticks = [int(v) for v in fields[1:9]]
            return sum(ticks), ticks[7]
    raise ValueError("/proc/stat: no 'cpu' line")


def steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Share (0-1) of all CPUs' time stolen between two ``cpu_times`` readings."""
    total = after[0] - before[0]
    return (after[1] - before[1]) / total if total > 0 else 0.0


def _read() -> tuple[int, int] | None:
    return cpu_times(STAT.read_text()) if STAT.is_file() else None


def _monitor(stop: threading.Event, interval: float) -> None:
    last = _read()
    while not stop.wait(interval):
        now = _read()
        if last and now:
            print(
                f"[timed] steal {100 * steal_share(last, now):.0f} % over the last "
                f"{interval:.0f} s",
                file=sys.stderr,
                flush=True,
            )
        last = now


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--interval", type=float, default=120.0, help="seconds between lines")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("no command given (python benchmarks/timed.py -- <command>)")
    start_ticks, start = _read(), time.perf_counter()
    stop = threading.Event()
    thread = threading.Thread(target=_monitor, args=(stop, args.interval), daemon=True)
    thread.start()
    child_start = os.times()
    code = subprocess.call(command)
    stop.set()
    wall = time.perf_counter() - start
    end, child_end = _read(), os.times()
    cpu = (
        child_end.children_user
        - child_start.children_user
        + child_end.children_system
        - child_start.children_system
    )
    share = f"{100 * steal_share(start_ticks, end):.1f} %" if start_ticks and end else "unknown"
    print(
        f"[timed] exit {code}; wall {wall:.1f} s ({wall / 60:.1f} min), CPU {cpu:.1f} s "
        f"(user + system, {cpu / wall:.2f} cores), steal {share} of the machine's time",
        file=sys.stderr,
    )
    return code


if __name__ == "__main__":
    sys.exit(main())

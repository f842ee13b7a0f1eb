"""OpenMP's wait policy: ``OMP_WAIT_POLICY=PASSIVE`` against OpenMP's default, 2D step and 3D stage.

Usage: ``python benchmarks/wait_policy.py [--rounds 1] [--frames 160] [--epochs 3]
[--ckpt-2d PATH] [override ...]`` (overrides as for ``train.py``, e.g.
``trainer.precision=32-true``).

The OpenMP runtime reads the policy once, when it starts, so each arm runs in its own process;
arms alternate (PASSIVE, default, default, PASSIVE per round) so that machine noise hits both alike.

- 2D: ``benchmarks/step2d.py --arms new`` (a Lightning fit of ``make train``'s 2D stage on the
  first ``--frames`` training frames), its median step time after the first epoch.
- 3D, with ``--ckpt-2d``: ``train.py stage=3d`` from that 2D checkpoint for 30 training batches
  per epoch and 2 test batches, no logger: its wall time (start-up included) and test PRQ, which
  must be equal in both arms (the policy only changes how idle threads wait).

Under PASSIVE an idle thread sleeps at once and every parallel kernel waits for it to wake; the
default spins briefly first. The figures are in docs/speed2d.md.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("PASSIVE", "default")


def _env(policy: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    return env | ({"OMP_WAIT_POLICY": policy} if policy != "default" else {})


def _run(command: list[str], policy: str) -> str:
    done = subprocess.run(command, cwd=ROOT, env=_env(policy), capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return done.stdout + done.stderr


def step_2d(policy: str, args) -> float:
    """Median 2D training step (s) after the first epoch, from ``benchmarks/step2d.py``."""
    out = _run([sys.executable, "benchmarks/step2d.py", "--arms", "new", "--rounds", "1",
                "--frames", str(args.frames), "--epochs", str(args.epochs), *args.overrides],
               policy)  # fmt: skip
    return float(re.search(r"new: median step [\d.]+ s in epoch 1, ([\d.]+) s", out).group(1))


def stage_3d(policy: str, args) -> tuple[float, str]:
    """Wall time (s) and test PRQ (as printed) of a short ``train.py stage=3d``."""
    start = time.perf_counter()
    out = _run([sys.executable, "train.py", "stage=3d", f"ckpt_2d={args.ckpt_2d}", "logger=none",
                "print_config=false", "trainer.enable_progress_bar=false",
                "budget.stage3d.limit_train_batches=30", "budget.stage3d.limit_test_batches=2",
                *args.overrides], policy)  # fmt: skip
    return time.perf_counter() - start, re.search(r"test/prq\s*│\s*([\d.]+)", out).group(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=1, help="ABBA blocks (2 runs per arm)")
    parser.add_argument("--frames", type=int, default=160)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--ckpt-2d", help="a 2D checkpoint: also time the 3D stage")
    parser.add_argument("overrides", nargs="*", help="train.py overrides")
    args = parser.parse_args()
    order = [p for _ in range(args.rounds) for p in (*POLICIES, *POLICIES[::-1])]  # ABBA
    steps: dict[str, list[float]] = {p: [] for p in POLICIES}
    walls: dict[str, list[float]] = {p: [] for p in POLICIES}
    prqs: set[str] = set()
    for policy in order:
        steps[policy].append(step_2d(policy, args))
        if args.ckpt_2d:
            wall, prq = stage_3d(policy, args)
            walls[policy].append(wall)
            prqs.add(prq)
        line = f"{policy:8s} 2D step {steps[policy][-1]:.3f} s"
        line += f", 3D stage {wall:.1f} s, test PRQ {prq}" if args.ckpt_2d else ""
        print(line, flush=True)
    med = {p: statistics.median(v) for p, v in steps.items()}
    print(f"2D step, median of {args.rounds * 2} fits: PASSIVE {med['PASSIVE']:.3f} s, default "
          f"{med['default']:.3f} s; PASSIVE / default {med['PASSIVE'] / med['default']:.2f}x")
    if args.ckpt_2d:
        med = {p: statistics.median(v) for p, v in walls.items()}
        print(f"3D stage: PASSIVE {med['PASSIVE']:.1f} s, default {med['default']:.1f} s; "
              f"PASSIVE / default {med['PASSIVE'] / med['default']:.2f}x; test PRQ "
              f"{'equal: ' + prqs.pop() if len(prqs) == 1 else 'DIFFERS: ' + str(sorted(prqs))}")


if __name__ == "__main__":
    main()

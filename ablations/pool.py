"""Run an ablation sweep as a pool of local processes: N jobs at a time, cores / N threads each.

On a small machine two one-thread jobs side by side finish more work than one two-thread job
after another (1.17x on this project's 2-core machine, docs/results.md, "Cost of make
ablations"), and the 2D model of each seed must exist before that seed's rows start. The pool
therefore runs:

- one ``stage=2d`` task per seed (it fills the 2D cache; the rows then reuse the model), and
- one task per (seed, row), each waiting for its seed's 2D task,

starting the first ready task in that order whenever a slot is free, so the 2D model of the
next seed trains beside the rows of the first. Every task is ``train.py`` in its own folder of
the sweep (``<k>_<row>_seed<S>``, the multirun's names), so ``ablations.report`` reads it
unchanged. A task whose folder already holds its result is skipped, so ``run_pool`` over an
existing sweep folder finishes it; a folder holding a checkpoint resumes from it by itself
(``buol.checkpointing``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path


def sweep_folder(name: str, root: Path) -> Path:
    """``outputs/<name>/<time>`` under ``BUOL_ROOT`` when it is set, else under ``root``: where
    ``paths.log_dir`` of conf/paths/default.yaml puts every run's outputs."""
    stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    return Path(os.environ.get("BUOL_ROOT") or root).resolve() / "outputs" / name / stamp


def threads_per_job(jobs: int) -> int:
    """OMP threads of each of ``jobs`` processes: ``OMP_NUM_THREADS`` if set, else cores / jobs."""
    return int(os.environ.get("OMP_NUM_THREADS", 0)) or max(1, (os.cpu_count() or 1) // jobs)


@dataclass
class Task:
    """One ``train.py`` process of the pool."""

    name: str  # folder name inside the sweep
    overrides: list[str]
    needs: str | None = None  # name of the task that must succeed first
    done_file: str = "test_metrics.json"  # present in the folder once the task has succeeded
    times: dict[str, float] = field(default_factory=dict)


def plan(seeds: list[str], rows: list[str], common: list[str]) -> list[Task]:
    """The tasks of a sweep over ``seeds`` x ``rows``: 2D per seed first, then the rows."""
    # The 2D task runs as the first row, whose 2D config (hence cache key) every row shares.
    first = [f"+row={rows[0]}", "stage=2d"]
    tasks = [Task(f"2d_seed{s}", [*common, f"seed={s}", *first], done_file="model2d.ckpt")
             for s in seeds]  # fmt: skip
    for k, (s, row) in enumerate((s, r) for s in seeds for r in rows):
        overrides = [*common, f"seed={s}", f"+row={row}"]
        tasks.append(Task(f"{k}_{row}_seed{s}", overrides, needs=f"2d_seed{s}"))
    return tasks


TRAIN = [sys.executable, "train.py", "--config-dir", "ablations/conf"]


def _start(task: Task, sweep: Path, env: dict[str, str], program: list[str]) -> subprocess.Popen:
    folder = sweep / task.name
    folder.mkdir(parents=True, exist_ok=True)
    command = [*program, *task.overrides, "hydra.mode=RUN", f"hydra.run.dir={folder}"]
    task.times["start"] = time.time()
    with open(folder / "process.log", "ab") as log:  # the child keeps its own descriptor
        return subprocess.Popen(command, cwd=Path(__file__).resolve().parents[1], env=env,
                                stdout=log, stderr=subprocess.STDOUT)  # fmt: skip


def run_pool(
    tasks: list[Task], sweep: Path, *, jobs: int, threads: int, program: list[str] = TRAIN
) -> list[str]:
    """Run ``tasks`` ``jobs`` at a time with ``threads`` threads each; return the failed names.

    ``program`` is the command each task's overrides are appended to (``train.py``).

    A task whose prerequisite failed is not started (and counts as failed). The timeline
    (start, end, return code of every task) is written to ``<sweep>/pool.json``.
    """
    if jobs < 1 or threads < 1:
        raise ValueError(f"jobs and threads must be >= 1, got jobs={jobs} threads={threads}")
    env = os.environ | {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    state = {t.name: "done" if (sweep / t.name / t.done_file).exists() else "todo" for t in tasks}
    running: dict[str, subprocess.Popen] = {}
    by_name = {t.name: t for t in tasks}
    try:
        while any(s in ("todo", "running") for s in state.values()):
            for name, proc in list(running.items()):
                if proc.poll() is not None:
                    by_name[name].times |= {"end": time.time(), "rc": proc.returncode}
                    state[name] = "done" if proc.returncode == 0 else "failed"
                    del running[name]
            for task in tasks:
                need = state.get(task.needs, "done") if task.needs else "done"
                if state[task.name] == "todo" and need in ("failed", "skipped"):
                    state[task.name] = "skipped"
                elif state[task.name] == "todo" and need == "done" and len(running) < jobs:
                    running[task.name] = _start(task, sweep, env, program)
                    state[task.name] = "running"
            time.sleep(1.0)
    finally:
        for proc in running.values():  # interrupted: SIGTERM makes each job checkpoint and exit
            proc.terminate()
        for proc in running.values():
            proc.wait()
        timeline = {t.name: {"state": state[t.name], **t.times} for t in tasks}
        (sweep / "pool.json").write_text(json.dumps(timeline, indent=1))
    return [name for name, s in state.items() if s in ("failed", "skipped")]

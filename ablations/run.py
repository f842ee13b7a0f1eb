"""`make ablations`: run the ablation sweep (both paper tables, 3 seeds) and render the report.

    python -m ablations.run [--jobs N] [+sweep=prior] [hydra overrides ...]

Runs ``train.py -m --config-dir ablations/conf +sweep=<name>`` (default ``ablation``) into
``outputs/<name>/<time>``, under ``BUOL_ROOT`` when it is set as every run's outputs (with
``--jobs N``: the same jobs as a local pool of N processes,
``ablations.pool``; ``make ablations`` uses 2), then ``ablations.report`` into
``ablations/results`` (another sweep: ``ablations/results/<name>``) and writes ``RUN.md`` there
with the command, the commit it ran at and the wall time.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from omegaconf import OmegaConf

from ablations.pool import plan, run_pool, sweep_folder, threads_per_job
from ablations.report import render

ROOT = Path(__file__).resolve().parents[1]


def _commit() -> str:
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + (" (with uncommitted changes)" if dirty else "")


def _shown(path: Path) -> str:
    """``path`` relative to the repository when inside it, else absolute."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _pool(name: str, overrides: list[str], sweep: Path, jobs: int) -> tuple[list[str], str]:
    """Run the sweep ``name`` as a local pool; returns the failed tasks and how it was run."""
    params = OmegaConf.load(ROOT / "ablations" / "conf" / "sweep" / f"{name}.yaml")
    grid = {k: str(v) for k, v in params.hydra.sweeper.params.items()}
    common = [f"+sweep={name}"]
    for override in overrides:  # seed=... and +row=... narrow the grid, the rest go to every job
        key, _, value = override.partition("=")
        if key in grid:
            grid[key] = value
        elif key != "+sweep":
            common.append(override)
    seeds, rows = grid["seed"].split(","), grid["+row"].split(",")
    threads = threads_per_job(jobs)
    failed = run_pool(plan(seeds, rows, common), sweep, jobs=jobs, threads=threads)
    how = f"a pool of {jobs} processes with {threads} thread(s) each (`ablations.pool`)"
    return failed, how


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=0, help="local pool of N jobs (0: multirun)")
    args, overrides = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    # +sweep=prior picks another sweep of ablations/conf/sweep; its report goes to a subfolder
    chosen = [o.split("=", 1)[1] for o in overrides if o.startswith("+sweep=")]
    name = chosen[-1] if chosen else "ablation"
    sweep = sweep_folder(name, ROOT)
    command = [
        sys.executable,
        "train.py",
        "-m",
        "--config-dir",
        "ablations/conf",
        *([] if chosen else ["+sweep=ablation"]),
        f"hydra.sweep.dir={sweep}",
        *overrides,
    ]
    commit, start = _commit(), time.time()
    if args.jobs:
        sweep.mkdir(parents=True)
        failed, how = _pool(name, overrides, sweep, args.jobs)
        shown = " ".join(["python -m ablations.run", f"--jobs {args.jobs}", *overrides])
    else:
        subprocess.run(command, cwd=ROOT, check=True)
        failed, how = [], "one Hydra multirun"
        shown = " ".join(["python", *command[1:]]).replace(str(ROOT) + "/", "")
    wall = time.time() - start
    if failed:
        print(f"failed tasks (logs: <folder>/process.log under {sweep}): {', '.join(failed)}")
        return 1
    out = ROOT / "ablations" / "results" / ("" if name == "ablation" else name)
    render(sweep, out)
    (out / "RUN.md").write_text(
        f"# How these results were produced\n\n- command: `{shown}`\n"
        f"- commit: `{commit}`\n- wall time: {wall / 60:.1f} min on this machine, {how}\n"
        f"- sweep folder: `{_shown(sweep)}`\n"
    )
    print(f"ablation sweep done in {wall / 60:.1f} min; report in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`make ablations`: run the ablation sweep (both paper tables, 3 seeds) and render the report.

    python -m ablations.run [+sweep=prior] [hydra overrides ...]

Runs ``train.py -m --config-dir ablations/conf +sweep=<name>`` (default ``ablation``) into
``outputs/<name>/<time>``, then ``ablations.report`` into ``ablations/results`` (another sweep:
``ablations/results/<name>``) and writes ``RUN.md`` there with the command, the commit it ran
at and the wall time.
"""

from __future__ import annotations

import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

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


def main(argv: list[str] | None = None) -> int:
    overrides = list(sys.argv[1:] if argv is None else argv)
    # +sweep=prior picks another sweep of ablations/conf/sweep; its report goes to a subfolder
    chosen = [o.split("=", 1)[1] for o in overrides if o.startswith("+sweep=")]
    name = chosen[-1] if chosen else "ablation"
    stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    sweep = ROOT / "outputs" / name / stamp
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
    subprocess.run(command, cwd=ROOT, check=True)
    wall = time.time() - start
    out = ROOT / "ablations" / "results" / ("" if name == "ablation" else name)
    render(sweep, out)
    shown = " ".join(["python", *command[1:]]).replace(str(ROOT) + "/", "")
    (out / "RUN.md").write_text(
        f"# How these results were produced\n\n- command: `{shown}` (via `make ablations`)\n"
        f"- commit: `{commit}`\n- wall time: {wall / 60:.1f} min on this machine\n"
        f"- sweep folder: `{sweep.relative_to(ROOT)}`\n"
    )
    print(f"ablation sweep done in {wall / 60:.1f} min; report in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

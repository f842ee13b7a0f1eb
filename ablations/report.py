"""Collect an ablation sweep and render the paper's tables: ours (mean ± std over seeds) vs paper.

    python -m ablations.report [--sweep outputs/ablation/<time> ...] [--out ablations/results]

Several ``--sweep`` folders are merged (e.g. one sweep per seed, run on different machines or
side by side); a row and seed found in two of them is an error, never a silent pick.

Writes ``tables.md``, ``summary.csv``, ``per_category.csv``, ``runs.csv`` and one PNG bar
chart of PRQ by category per variant (plus ``prq_by_category.png`` with all variants).
"""

from __future__ import annotations

import argparse
import csv
import statistics
from pathlib import Path

from ablations import paper
from ablations.collect import as_list, collect, collect_2d
from buol.config_guard import ConfigRefused

METRICS = ("prq", "rsq", "rrq", "prq_th", "prq_st")


def stage2d_table(scores: dict[int, dict[str, float]]) -> list[str]:
    """Val IoU of the 2D semantics per category and seed, thing and overall mIoU first."""
    if not scores:
        return ["No 2D validation scores found (2D models trained before they were saved)."]
    seeds = sorted(scores)
    keys = ["miou_th", "miou", *(f"iou/{c}" for c in paper.CATEGORIES)]
    lines = ["| 2D val | " + " | ".join(f"seed {s}" for s in seeds) + " |",
             "|---|" + "---|" * len(seeds)]  # fmt: skip
    for key in keys:
        cells = [f"{scores[s][key]:.1f}" if key in scores[s] else "–" for s in seeds]
        lines.append(f"| {key.removeprefix('iou/')} | " + " | ".join(cells) + " |")
    return lines


def stats(runs: dict[int, dict[str, float]], key: str) -> tuple[float, float, int] | None:
    values = [m[key] for m in runs.values() if key in m]
    if not values:
        return None
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return statistics.fmean(values), std, len(values)


def _cell(s: tuple[float, float, int] | None) -> str:
    """mean ± std over seeds; one seed has no spread, so its value stands alone."""
    if s is None:
        return "–"
    return f"{s[0]:.2f}" if s[2] == 1 else f"{s[0]:.2f} ± {s[1]:.2f}"


def _paper(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}"


def summary_table(
    runs: dict, rows: tuple[str, ...], metrics: tuple[str, ...], first: str
) -> list[str]:
    head = [first] + [
        f"{m.upper().replace('_TH', '_th').replace('_ST', '_st')} ours | paper" for m in metrics
    ]
    header = "| " + " | ".join(head) + " |"
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for row in rows:
        label = (
            paper.ROWS[row]["label"]
            if first == "Method"
            else (f"{paper.ROWS[row]['lifted']} | {paper.ROWS[row]['assignment']}")
        )
        cells = [
            f"{_cell(stats(runs.get(row, {}), m))} | {_paper(paper.SUMMARY.get(row, {}).get(m))}"
            for m in metrics
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def category_table(runs: dict) -> list[str]:
    rows = [r for r in paper.ROWS if r in runs]
    head = ["category"] + [f"{paper.ROWS[r]['label']} ours | paper" for r in rows]
    header = "| " + " | ".join(head) + " |"
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for c in paper.CATEGORIES:
        cells = [
            f"{_cell(stats(runs[r], f'prq/{c}'))} | {_paper(paper.PER_CATEGORY.get(r, {}).get(c))}"
            for r in rows
        ]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return lines


def paired_gaps(better: dict, worse: dict, key: str = "prq") -> dict[int, float]:
    """seed -> ``better[seed][key] - worse[seed][key]`` for the seeds both rows finished.

    Every row of a seed lifts the same cached 2D model, which dominates the seed-to-seed spread
    (one seed's 2D model can cost every row 4 PRQ), so rows are compared seed by seed."""
    seeds = sorted(s for s in better if s in worse and key in better[s] and key in worse[s])
    return {s: better[s][key] - worse[s][key] for s in seeds}


def orderings(runs: dict, claims: tuple = paper.ORDERINGS) -> list[str]:
    """Each ordering of ``claims`` (better row, worse row, what): our means, the paired
    per-seed gaps, a plain verdict."""
    lines = []
    for better, worse, what in claims:
        a, b = stats(runs.get(better, {}), "prq"), stats(runs.get(worse, {}), "prq")
        gaps = paired_gaps(runs.get(better, {}), runs.get(worse, {}))
        if a is None or b is None or not gaps:
            lines.append(f"- {what}: not measured (missing runs)")
            continue
        values = list(gaps.values())
        n = len(values)
        every, none = {1: ("", ""), 2: (" in both seeds", " in either seed")}.get(
            n, (f" in all {n} seeds", f" in any of {n} seeds")
        )
        if all(g > 0 for g in values):
            verdict = "holds" + every
        elif all(g < 0 for g in values):
            verdict = "does not hold" + none
        else:
            verdict = "mixed: holds in some seeds, not in others"
        per_seed = ", ".join(f"seed {s}: {g:+.2f}" for s, g in gaps.items())
        lines.append(
            f"- {what}: **{verdict}** — {_cell(a)} vs {_cell(b)} PRQ; "
            f"paired gap {statistics.fmean(values):+.2f} ({per_seed})"
        )
    return lines


def write_csvs(runs: dict, out: Path) -> None:
    with open(out / "runs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "seed", *METRICS])
        for row, seeds in runs.items():
            for seed, m in sorted(seeds.items()):
                w.writerow([row, seed, *(m.get(k, "") for k in METRICS)])
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "metric", "mean", "std", "seeds", "paper"])
        for row in paper.ROWS:
            for m in METRICS:
                s = stats(runs.get(row, {}), m)
                if s is not None:
                    w.writerow(
                        [row, m, f"{s[0]:.4f}", f"{s[1]:.4f}", s[2],
                         paper.SUMMARY.get(row, {}).get(m, "")]
                    )  # fmt: skip
    with open(out / "per_category.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "category", "mean", "std", "seeds", "paper"])
        for row in paper.ROWS:
            for c in paper.CATEGORIES:
                s = stats(runs.get(row, {}), f"prq/{c}")
                if s is not None:
                    w.writerow(
                        [
                            row,
                            c,
                            f"{s[0]:.4f}",
                            f"{s[1]:.4f}",
                            s[2],
                            paper.PER_CATEGORY.get(row, {}).get(c, ""),
                        ]
                    )


def plot(runs: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = [r for r in paper.ROWS if r in runs]
    x = np.arange(len(paper.CATEGORIES))
    paths = []
    fig_all, ax_all = plt.subplots(figsize=(12, 4))
    width = 0.8 / max(len(rows), 1)
    for i, row in enumerate(rows):
        means = [(stats(runs[row], f"prq/{c}") or (0.0, 0.0, 0))[0] for c in paper.CATEGORIES]
        stds = [(stats(runs[row], f"prq/{c}") or (0.0, 0.0, 0))[1] for c in paper.CATEGORIES]
        fig, ax = plt.subplots(figsize=(9, 3.5))
        ax.bar(x, means, yerr=stds, color="tab:blue", label="ours (synthetic)")
        ref = paper.PER_CATEGORY.get(row)
        if ref:
            ax.scatter(
                x,
                [ref[c] for c in paper.CATEGORIES],
                color="tab:red",
                zorder=3,
                label="paper (3D-Front)",
            )
        ax.set_xticks(x, paper.CATEGORIES, rotation=30, ha="right")
        ax.set_ylabel("PRQ (%)")
        ax.set_title(f"PRQ by category: {paper.ROWS[row]['label']}")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"prq_by_category_{row}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
        ax_all.bar(x + i * width, means, width, yerr=stds, label=paper.ROWS[row]["label"])
    ax_all.set_xticks(x + 0.4 - width / 2, paper.CATEGORIES, rotation=30, ha="right")
    ax_all.set_ylabel("PRQ (%)")
    ax_all.legend(fontsize=8)
    fig_all.tight_layout()
    fig_all.savefig(out / "prq_by_category.png", dpi=100)
    plt.close(fig_all)
    return paths + [out / "prq_by_category.png"]


def diagnostic_sections(runs: dict) -> list[str]:
    """The sweeps beside the paper's tables (``paper.DIAGNOSTICS``) that have runs here:
    a table of their rows and their paired comparisons."""
    text = []
    for title, rows, claims in paper.DIAGNOSTICS:
        if any(r in runs for r in rows if r not in paper.SUMMARY):
            text += [f"## {title}", "", *summary_table(runs, rows, METRICS, "Method"), "",
                     *orderings(runs, claims), ""]  # fmt: skip
    return text


def render(sweeps: Path | list[Path], out: Path, trust: bool = False) -> str:
    """Write the tables and charts of ``sweeps`` into ``out``; ``trust``: read job configs
    that ``buol.config_guard`` refuses (``ablations.collect``)."""
    sweeps = as_list(sweeps)
    runs = collect(sweeps, trust)
    out.mkdir(parents=True, exist_ok=True)
    seeds = sorted({s for r in runs.values() for s in r})
    where = ", ".join(f"`{s}`" for s in sweeps)
    head = [
        f"# Ablations on the synthetic benchmark (sweep{'s' if len(sweeps) > 1 else ''} {where})",
        "",
        f"Seeds: {seeds}. Values: mean ± std over seeds, in %; paper values are 3D-Front.",
        "",
    ]
    text = list(head)
    if any(r in runs for r in paper.VARIANT_ROWS + paper.ASSIGNMENT_ROWS):
        text += ["## The 2D stage (IoU in % on the val split, last validation)", "",
                 *stage2d_table(collect_2d(sweeps, trust)), ""]  # fmt: skip
        text += paper_sections(runs)
    text += diagnostic_sections(runs)  # after the paper's tables, which they help to read
    markdown = "\n".join(text)
    (out / "tables.md").write_text(markdown)
    write_csvs(runs, out)
    plot(runs, out)
    return markdown


def paper_sections(runs: dict) -> list[str]:
    """Tables 4 and 5 of the paper, PRQ per category and the paper's orderings."""
    return [
        "## Variants (paper Table 4)",
        "",
        *summary_table(runs, paper.VARIANT_ROWS, METRICS, "Method"),
        "",
        "## Lifting and instance-channel assignment (paper Table 5)",
        "",
        *summary_table(runs, paper.ASSIGNMENT_ROWS, METRICS[:3], "Lifted | Assignment"),
        "",
        "## PRQ per category",
        "",
        *category_table(runs),
        "",
        "## Which orderings of the paper hold here",
        "",
        "Rows of one seed share its 2D model, so each ordering is judged on the per-seed",
        "differences (paired gap), not on the spread of the means.",
        "",
        *orderings(runs),
        "",
    ]


def latest_sweep(root: Path) -> Path:
    sweeps = sorted(p for p in root.glob("*") if p.is_dir())
    if not sweeps:
        raise FileNotFoundError(f"no sweep folders under {root}; run `make ablations` first")
    return sweeps[-1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sweep",
        type=Path,
        nargs="+",
        action="extend",
        default=None,
        help="multirun folder(s), merged (default: newest under outputs/ablation)",
    )
    parser.add_argument("--out", type=Path, default=Path("ablations/results"))
    parser.add_argument(
        "--trust-run-config",
        action="store_true",
        help="read job configs that name a callable (only sweep folders you trust)",
    )
    args = parser.parse_args(argv)
    sweeps = args.sweep or [latest_sweep(Path("outputs/ablation"))]
    try:
        print(render(sweeps, args.out, args.trust_run_config))
    except ConfigRefused as err:  # one line naming the job's config file
        raise SystemExit(f"error: {err}") from None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

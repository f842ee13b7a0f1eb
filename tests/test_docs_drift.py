"""Every result that README.md and docs/ quote equals the committed file the run wrote.

A result has one home: the files a run writes (`ablations/results/**/runs.csv`, `summary.csv`,
`per_category.csv`, `tables.md`, `RUN.md`) or, for a measurement no run records (`make train`'s
wall time), the one docs table that states it with its command and machine. Each entry of
QUOTES finds a quote in a page by a regular expression (every group one quoted number) and
recomputes those numbers from their home at the precision quoted. A quote rewritten so that its
expression no longer matches fails too, naming the page: the registry moves with the prose.
`test_every_mean_and_std_is_a_committed_one` is the net under the registry: every "m ± s" of the
pages must stand in some committed `tables.md`.

After a sweep re-runs, update the numbers in the pages until this file passes; a QUOTES entry
changes only when the sentence around its numbers does.
"""

from __future__ import annotations

import csv
import re
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "ablations" / "results"
MINUS = "\u2212"  # the pages write negative gaps with a typographic minus
METRICS = ("prq", "rsq", "rrq", "prq_th", "prq_st")


def runs(folder: str) -> dict[tuple[str, int], dict[str, float]]:
    """(row, seed) -> metric -> value of `results/<folder>/runs.csv`."""
    with open(RESULTS / folder / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    skip = ("row", "seed")
    return {
        (r["row"], int(r["seed"])): {k: float(v) for k, v in r.items() if k not in skip}
        for r in rows
    }


def summary(folder: str, name: str = "summary.csv") -> dict[tuple[str, str], dict[str, str]]:
    """(row, metric or category) -> {mean, std, paper, ...} of a summary / per-category CSV."""
    with open(RESULTS / folder / name) as f:
        return {(r["row"], r.get("metric") or r["category"]): r for r in csv.DictReader(f)}


def pm(folder: str, row: str, metric: str = "prq", name: str = "summary.csv") -> str:
    """The "mean ± std" of one summary / per-category entry, at the pages' two decimals."""
    r = summary(folder, name)[(row, metric)]
    return f"{float(r['mean']):.2f} ± {float(r['std']):.2f}"


def signed(x: float) -> str:
    return f"{x:+.2f}".replace("-", MINUS)


def seed_gaps(a: str, b: str, metric: str) -> list[str]:
    """Per-seed paired gaps `a - b` of the ablation, as the pages write them (+1.50, −0.80)."""
    table = runs("")
    return [signed(table[(a, s)][metric] - table[(b, s)][metric]) for s in (0, 1, 2)]


def ordering(folder: str, claim: str) -> list[str]:
    """[mean, seed 0, seed 1, seed 2] of a paired gap as the sweep's `tables.md` states it."""
    text = (RESULTS / folder / "tables.md").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith(f"- {claim}"))
    gap = r"([+-][\d.]+)"
    pattern = rf"paired gap {gap} \(seed 0: {gap}, seed 1: {gap}, seed 2: {gap}\)"
    return list(re.search(pattern, line).groups())


def miou_th() -> list[str]:
    """Val thing mIoU of the three 2D models (the 2D table of `tables.md`)."""
    text = (RESULTS / "tables.md").read_text()
    return list(
        re.search(r"^\| miou_th \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|", text, re.M).groups()
    )


def depth_2d() -> list[str]:
    """Val depth error of the three 2D models, as `RUN.md` records them."""
    one = r"seed {} [\d.]+ % / ([\d.]+) m"
    pattern = ", ".join(one.format(s) for s in (0, 1, 2))
    return list(re.search(pattern, (RESULTS / "RUN.md").read_text()).groups())


def readme_table() -> list[str]:
    out = []
    for row in ("td_pd_random", "td_pd_category", "bu_3d", "bu", "buol"):
        out += [pm("", row), f"{float(summary('')[(row, 'prq')]['paper']):.2f}"]
        th_st = [pm("", row, m) for m in ("prq_th", "prq_st")]
        out += ["–", "–"] if row == "td_pd_category" else th_st
    return out


def readme_gap() -> list[str]:
    buol, bu = (float(summary("")[(row, "prq")]["paper"]) for row in ("buol", "bu"))
    paper = buol - bu
    return [ordering("", "occupancy-aware")[0], f"{paper:.2f}"]


def readme_2d() -> list[str]:
    return [f"{statistics.mean(map(float, miou_th())):.0f}", min(depth_2d())]


def make_train() -> list[str]:
    """The Zen 5 `make train` row of docs/benchmarks.md: wall time, peak RSS, test PRQ, wall and
    floor PRQ."""
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    row = (
        r"Zen 5, bf16-mixed[^|]*\| \*\*(\d+ min \d+ s)\*\* \| \*\*([\d.]+) GB\*\* \| "
        r"\*\*([\d.]+)\*\* \([^)]*wall ([\d.]+), floor ([\d.]+)\)"
    )
    return list(re.search(row, text).groups())


def results_gap() -> list[str]:
    gap = ordering("", "occupancy-aware")
    return [g.lstrip("+") for g in gap[1:] + gap[:1]]


def row_time() -> list[str]:
    """The shortest and longest row of the quiet seeds 0-1 sweep, as `RUN.md` records them."""
    return list(
        re.search(r"([\d.]+)-([\d.]+) min a row", (RESULTS / "RUN.md").read_text()).groups()
    )


def rounding_moves() -> list[str]:
    """Smallest, largest and mean |PRQ change| of a (row, seed) from the pairpath sweep to the
    same sweep at 1283553 (earlier3d/, the 3D layers before the official ones)."""
    old, new = runs("pairpath"), runs("earlier3d")
    moves = [abs(new[k]["prq"] - old[k]["prq"]) for k in new]
    return [f"{min(moves):.2f}", f"{max(moves):.2f}", f"{statistics.mean(moves):.2f}"]


def prior_row(row: str) -> Callable[[], list[str]]:
    return lambda: [f"{runs('prior')[(row, 0)][m]:.2f}" for m in METRICS]


def depth_error_row() -> list[str]:
    table = runs("depth_error")
    rows = [f"{v}{s}" for s in ("", "_err80", "_err50", "_err0") for v in ("bu", "buol")]
    return [f"{table[(r, 0)]['prq']:.2f}" for r in rows]


@dataclass(frozen=True)
class Quote:
    page: str  # relative to the repository root
    pattern: str  # every group is one quoted number
    home: str  # where the numbers live, for the failure message
    expected: Callable[[], list[str]]  # what the home gives, in group order


N = r"([\d.]+)"
PM = r"\**([\d.]+ ± [\d.]+|–)\**"  # a "mean ± std" cell, maybe bold
TABLE = "".join(
    rf"^\| {re.escape(m)} \| {PM} \| {N} \| {PM} \| {PM} \|\n"
    for m in ("TD-PD", "TD-PD (category)", "BU-3D", "BU", "BUOL")
)
PRIOR = (("BU, band prior", "bu_gt2d"), ("BU, no prior", "bu_gt2d_noprior"))
PRIOR += (("BUOL, band prior", "buol_gt2d"), ("BUOL, no prior", "buol_gt2d_noprior"))
SEEDS = r"(\S+) / (\S+) / (\S+)"
GAPS = " / ".join([r"([+-][\d.]+)"] * 3)  # the per-seed gaps of one ordering
ORDERINGS = (  # (as docs/results.md names it, the start of its line in tables.md)
    ("BU > TD-PD", "bottom-up beats top-down"),
    ("BUOL > TD-PD", "BUOL beats the top-down"),
    ("semantic lifting > category-sorted instance channels", "semantic lifting beats"),
    ("category > random channels", "category-sorted beats random"),
    ("BU > BU-3D", "2D centers group better"),
)
R, D = "docs/results.md", "docs/depth2d.md"
QUOTES = [
    Quote("README.md", TABLE, "results/summary.csv", readme_table),
    Quote("README.md", rf"\*\*{N}-{N} min\*\* two at a time", "results/RUN.md", row_time),
    Quote(
        "README.md",
        r"the smallest \(mean ([+-][\d.]+); paper \+([\d.]+)\)",
        "tables.md",
        readme_gap,
    ),
    Quote(
        "README.md",
        r"reach (\d+) % thing mIoU and a depth error of ([\d.]+) m",
        "RUN.md",
        readme_2d,
    ),
    Quote(
        "README.md",
        r"took \*\*(\d+ min \d+ s)\*\* in a fresh clone on a 2-core AMD EPYC Zen 5.*?"
        r"([\d.]+) GB at most.*?test PRQ of \*\*([\d.]+)\*\*:\s+wall ([\d.]+), floor ([\d.]+)",
        "docs/benchmarks.md",
        make_train,
    ),
    Quote(
        R,
        rf"thing mIoU of {N} / {N} / {N} % and a val depth error of {N} / {N} / {N} m",
        "results/tables.md, RUN.md",
        lambda: miou_th() + depth_2d(),
    ),
    Quote(R, rf"\+{N} / \+{N} / \+{N} PRQ, mean \+{N} \(paper", "results/tables.md", results_gap),
    Quote(R, rf"PRQ_st {SEEDS} against", "runs.csv", lambda: seed_gaps("buol", "bu", "prq_st")),
    Quote(R, rf"PRQ_th {SEEDS} \(paper", "runs.csv", lambda: seed_gaps("buol", "bu", "prq_th")),
    *(
        Quote(R, rf"{re.escape(label)} {GAPS}", "tables.md", lambda c=claim: ordering("", c)[1:])
        for label, claim in ORDERINGS
    ),
    Quote(
        R,
        r"\*\*The wall\*\*: BU scores ([\d.]+ ± [\d.]+) PRQ, past the target of 20, "
        r"BUOL ([\d.]+ ± [\d.]+)",
        "per_category.csv",
        lambda: [pm("", r, "wall", "per_category.csv") for r in ("bu", "buol")],
    ),
    Quote(
        R,
        rf"a row moved by \*\*{N}-{N} PRQ \(mean {N}\)\*\*",
        "runs.csv, pairpath/",
        rounding_moves,
    ),
    *(
        Quote(
            R,
            rf"^\| {label} \| {N} \| {N} \| {N} \| {N} \| {N} \|$",
            "prior/runs.csv",
            prior_row(row),
        )
        for label, row in PRIOR
    ),
    Quote(
        D,
        r"^\| PRQ BU / BUOL \| " + r" \| ".join([f"{N} / {N}"] * 4) + r" \|$",
        "results/depth_error/runs.csv",
        depth_error_row,
    ),
    Quote(
        D,
        r"BU ([\d.]+ ± [\d.]+), BUOL ([\d.]+ ± [\d.]+)",
        "results/depth_error/summary.csv",
        lambda: [pm("depth_error", r) for r in ("bu_err80", "buol_err80")],
    ),
]


def quoted(q: Quote, root: Path = ROOT) -> list[str]:
    """The numbers the page quotes. Prose patterns match the text with every run of whitespace
    read as one space (lines wrap anywhere); table patterns (`^...`) match the lines as written."""
    text = (root / q.page).read_text()
    if not q.pattern.startswith("^"):
        text = re.sub(r"\s+", " ", text)
    m = re.search(q.pattern, text, re.M | re.S)
    assert m, f"{q.page}: the quote of {q.home} /{q.pattern[:50]}/ is gone; update this registry"
    return [re.sub(r"\s+", " ", g) for g in m.groups()]


@pytest.mark.parametrize("q", QUOTES, ids=lambda q: f"{q.page}:{q.home}")
def test_quoted_results_equal_their_home(q):
    got, want = quoted(q), q.expected()
    assert got == want, f"{q.page} quotes {got}, {q.home} gives {want}"


def test_every_mean_and_std_is_a_committed_one():
    committed = "\n".join(p.read_text() for p in RESULTS.rglob("tables.md"))
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    stray = [
        f"{page.relative_to(ROOT)}: {value}"
        for page in pages
        for value in re.findall(r"\d+\.\d+ ± \d+\.\d+", re.sub(r"±\s+", "± ", page.read_text()))
        if value not in committed
    ]
    assert not stray, "a mean ± std in no committed tables.md: " + "; ".join(stray)


def test_a_drifted_copy_fails(tmp_path):
    """Control: the README with BUOL's PRQ cell moved by 0.04 no longer matches summary.csv."""
    readme = (ROOT / "README.md").read_text()
    cell = f"**{pm('', 'buol')}**"  # whatever the committed mean and std are
    assert readme.count(cell) == 1
    value, std = pm("", "buol").split(" ± ")
    drifted = f"**{float(value) + 0.04:.2f} ± {std}**"
    (tmp_path / "README.md").write_text(readme.replace(cell, drifted))
    assert drifted.strip("*") in quoted(QUOTES[0], tmp_path)
    assert quoted(QUOTES[0], tmp_path) != QUOTES[0].expected() == quoted(QUOTES[0])

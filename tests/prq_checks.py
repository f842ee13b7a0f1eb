"""What an end-to-end run's ``test_metrics.json`` must satisfy whatever the model learned: the PRQ
table recomputed from its own per-category counts (``buol.metrics.functional._prq_compute``'s
definitions written out), and whether the run predicted any segment at all."""

from __future__ import annotations

import json
import math
from pathlib import Path

from buol.classes import class_table

# Lightning logs float32: 1e-5 relative on values up to 100.
TOL = 1e-3


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= TOL + 1e-5 * abs(b)


def assert_consistent_metrics(metrics: dict[str, float] | Path, prefix: str = "test/") -> None:
    """Per category: rrq = 100 tp / (tp + fp/2 + fn/2), prq = rsq * rrq / 100, rsq = 0 without a
    true positive, all in [0, 100]; a category with a true positive is in the table; prq, prq_th
    and prq_st are the means over the table's categories, things and stuff (NaN for none)."""
    if isinstance(metrics, Path):
        metrics = json.loads(metrics.read_text())
    table = class_table("front3d")
    values = {k[len(prefix) :]: float(v) for k, v in metrics.items() if k.startswith(prefix)}
    names = [table.name(c) for c in table.categories]
    assert all(f"tp/{n}" in values for n in names), sorted(values)
    included = []
    for name in names:
        tp, fp, fn = (values[f"{kind}/{name}"] for kind in ("tp", "fp", "fn"))
        assert min(tp, fp, fn) >= 0 and all(float(x).is_integer() for x in (tp, fp, fn)), name
        if f"prq/{name}" not in values:
            assert tp == 0, f"{name}: {tp} true positives but not in the table"
            continue
        included.append(name)
        prq, rsq, rrq = (values[f"{kind}/{name}"] for kind in ("prq", "rsq", "rrq"))
        assert all(0.0 <= x <= 100.0 for x in (prq, rsq, rrq)), (name, prq, rsq, rrq)
        assert _close(rrq, 100 * tp / (tp + fp / 2 + fn / 2)), (name, rrq, tp, fp, fn)
        assert _close(prq, rsq * rrq / 100), (name, prq, rsq, rrq)
        assert tp > 0 or rsq == 0, (name, rsq)
    things = {table.name(c) for c in table.things}
    for suffix, members in (("", included), ("_th", [n for n in included if n in things]),
                            ("_st", [n for n in included if n not in things])):  # fmt: skip
        mean = sum(values[f"prq/{n}"] for n in members) / len(members) if members else math.nan
        got = values[f"prq{suffix}"]
        assert (math.isnan(got) and math.isnan(mean)) or _close(got, mean), (suffix, got, mean)


def predicted_segments(metrics: dict[str, float] | Path, prefix: str = "test/") -> int:
    """Segments the run predicted on the test split (true + false positives, all categories)."""
    if isinstance(metrics, Path):
        metrics = json.loads(metrics.read_text())
    return int(sum(v for k, v in metrics.items() if k.startswith((f"{prefix}tp/", f"{prefix}fp/"))))

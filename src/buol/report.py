"""Paper-format PRQ tables from flat metric dicts (``prq``, ``prq_th``, ``prq/chair``, ...)."""

from __future__ import annotations

from collections.abc import Mapping

from buol.classes import CATEGORY_NAMES

SUMMARY_COLUMNS = ("prq", "rsq", "rrq", "prq_th", "rsq_th", "rrq_th", "prq_st", "rsq_st", "rrq_st")


def _get(metrics: Mapping[str, float], key: str) -> str:
    value = metrics.get(key)
    return "-" if value is None else f"{float(value):.2f}"


def format_table(metrics: Mapping[str, float], prefix: str = "") -> str:
    """Markdown: one summary row (PRQ RSQ RRQ | thing | stuff), then PRQ/RSQ/RRQ per category.

    Args:
        metrics: values in percent, keys as returned by ``PanopticReconstructionQuality``,
            optionally carrying ``prefix`` (e.g. ``"test/"``).
    """
    header = (
        "| "
        + " | ".join(c.upper().replace("_TH", "_th").replace("_ST", "_st") for c in SUMMARY_COLUMNS)
        + " |"
    )
    lines = [header, "|" + "---|" * len(SUMMARY_COLUMNS)]
    lines.append("| " + " | ".join(_get(metrics, prefix + c) for c in SUMMARY_COLUMNS) + " |")
    names = [n for n in CATEGORY_NAMES.values() if f"{prefix}prq/{n}" in metrics]
    if names:
        lines += ["", "| category | PRQ | RSQ | RRQ |", "|---|---|---|---|"]
        for n in names:
            row = [_get(metrics, f"{prefix}{m}/{n}") for m in ("prq", "rsq", "rrq")]
            lines.append(f"| {n} | " + " | ".join(row) + " |")
    return "\n".join(lines)

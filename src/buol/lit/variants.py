"""Which (variant, instance-channel assignment) pairs exist.

Top-down TD-PD lifts 2D instance masks into instance channels, so it needs a channel assignment
(``random`` as in the paper's TD-PD row, or ``category``); the bottom-up variants lift semantics
into deterministic per-category channels, which is the ``semantic`` assignment.
"""

from __future__ import annotations

VALID_ASSIGNMENTS: dict[str, tuple[str, ...]] = {
    "td_pd": ("random", "category"),
    "bu": ("semantic",),
    "bu_3d": ("semantic",),
    "buol": ("semantic",),
}


def check_combination(model: str, assignment: str) -> None:
    """Raise a ValueError listing the valid combinations unless model x assignment is one."""
    combos = ", ".join(f"model={m} assignment={'|'.join(a)}" for m, a in VALID_ASSIGNMENTS.items())
    if model not in VALID_ASSIGNMENTS:
        raise ValueError(f"unknown model {model!r}; valid combinations: {combos}")
    if assignment not in VALID_ASSIGNMENTS[model]:
        raise ValueError(
            f"model={model} cannot be combined with assignment={assignment}; "
            f"valid combinations: {combos}"
        )

"""Command line and Markdown table of the scale diagnostic (`python -m buol.diagnostics.scale`)."""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from collections.abc import Sequence

from buol.data.io import atomic_path
from buol.diagnostics.scale import WHOLE, run

LABELS = {
    "occupied_in_lifted": "(a) lifted voxels that GT multi-plane occupancy marks occupied",
    "surface_in_lifted": "(b) GT surface inside the lifted region",
    "thing_surface_in_lifted": "(b) GT thing surface inside the lifted region",
    "surface_in_region": "GT surface inside the output region",
    "thing_surface_in_region": "GT thing surface inside the output region",
}
MISSES = {"no_pixel": "projecting into no pixel", "in_front": "in front of plane(d) - front",
          "behind": "behind the room bound + back"}
LABELS |= {f"{kind}_miss_{reason}": f"GT {kind.replace('_', ' ')} outside the lifted region, {text}"
           for kind in ("surface", "thing_surface") for reason, text in MISSES.items()}


def _pct(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{100 * value:.1f} %"


def _prq(values: dict) -> str:
    return " / ".join("n/a" if not math.isfinite(values[k]) else f"{values[k]:.1f}"
                      for k in ("prq", "prq_th", "prq_st"))


def format_markdown(result: dict) -> str:
    """The summary of ``run`` as a Markdown table (shares in %, PRQ / PRQ_th / PRQ_st)."""
    summary = result["summary"]
    lines = [f"{summary['frames']} frames of {result['root']} ({result['split']})", "",
             "| statistic | variant | mean over frames | pooled |", "|---|---|---|---|"]
    for name, value in summary["shares"].items():
        key, variant = name.split("/")
        lines.append(f"| {LABELS[key]} | {variant} | {_pct(value['mean'])} | "
                     f"{_pct(value['pooled'])} |")
    ceilings = summary["ceilings"]
    for name, value in ceilings.items():
        label = "no region (grouping only)" if name == WHOLE else name
        lines.append(f"| (c) reach ceiling PRQ / PRQ_th / PRQ_st | {label} | "
                     f"{_prq(value['mean'])} | {_prq(value['pooled'])} |")
    if {"bu", "buol"} <= set(ceilings):
        gap = {k: ceilings["buol"]["pooled"][k] - ceilings["bu"]["pooled"][k]
               for k in ("prq", "prq_th", "prq_st")}
        mean = {k: ceilings["buol"]["mean"][k] - ceilings["bu"]["mean"][k] for k in gap}
        lines.append(f"| (c) ceiling gap BUOL - BU | | {_prq(mean)} | {_prq(gap)} |")
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m buol.diagnostics.scale",
        description="Shares of the GT surface and reach ceilings of the variants, from GT only.")
    parser.add_argument("root", help="dataset root (data.root)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of conf/train.yaml")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frame", action="append", dest="frames", metavar="SCENE/FRAME",
                        help="use these frames of ROOT instead of its split list (repeatable)")
    parser.add_argument("--limit", type=int, default=None, help="first N frames of the split")
    parser.add_argument("--workers", type=int, default=1, help="processes (one core each)")
    parser.add_argument("--variants", nargs="+", default=["bu", "buol"])
    parser.add_argument("--output", help="write the full result (per-frame counts) as JSON")
    args = parser.parse_intermixed_args(argv)
    if args.limit is not None and args.limit < 1:
        parser.error(f"--limit must be >= 1, got {args.limit}")
    return args


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(argv)
    result = run(args.root, args.overrides, split=args.split, frames=args.frames,
                 variants=args.variants, limit=args.limit, workers=args.workers)
    result["command"] = shlex.join(["python", "-m", "buol.diagnostics.scale",
                                    *(sys.argv[1:] if argv is None else argv)])
    if args.output:
        with atomic_path(args.output) as tmp:
            tmp.write_text(json.dumps(result, indent=1))
    print(json.dumps(result["settings"]))
    print(format_markdown(result))
    return result

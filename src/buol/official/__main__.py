"""``python -m buol.official convert SRC --dataset front3d|matterport --out DST [OVERRIDE ...]``.

Reads a released BUOL file (``front3d.pth`` / ``matterport3d.pth``) strictly and weights-only
and writes a buol 3D checkpoint of ``experiment=<dataset>_paper`` that ``predict.py`` and
``eval.py`` take as ``ckpt_path=`` (Hydra overrides after it, such as ``data.num_planes=128``,
change that config). ``export`` writes a buol 3D checkpoint in the released layout
(the inverse, used by the round-trip test). Errors are one line, exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from buol.official.build import EXPERIMENTS, compose_experiment, save_converted
from buol.safe_load import CheckpointError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m buol.official", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    for name, text in (("convert", "released file -> buol 3D checkpoint"),
                       ("export", "buol 3D checkpoint -> released layout")):  # fmt: skip
        cmd = sub.add_parser(name, help=text)
        cmd.add_argument("src", type=Path)
        cmd.add_argument("--dataset", choices=sorted(EXPERIMENTS), required=name == "convert",
                         default="front3d", help="whose experiment config to build")  # fmt: skip
        cmd.add_argument("--out", type=Path, required=True)
    return parser


def convert(src: Path, dataset: str, out: Path, overrides: list[str] | None = None) -> Path:
    """Released file ``src`` -> buol 3D checkpoint ``out`` (``experiment=<dataset>_paper``
    with ``overrides``)."""
    from buol.official.build import stage3d_from_released
    from buol.official.reader import read_released

    released = read_released(src, option="SRC")
    module = stage3d_from_released(released, compose_experiment(dataset, overrides),
                                    f"SRC={src}")  # fmt: skip
    return save_converted(module, out)


def export(src: Path, out: Path) -> Path:
    """buol 3D checkpoint ``src`` -> a plain state dict in the released layout at ``out``."""
    from buol.atomic import atomic_write
    from buol.official.reader import official_table, to_official
    from buol.safe_load import load_checkpoint

    ckpt = load_checkpoint(src, option="SRC")
    if not isinstance(ckpt, dict) or ckpt.get("buol_stage") != "3d":
        raise CheckpointError(f"SRC={src} is not a buol 3D checkpoint (model3d.ckpt)")
    state = to_official(ckpt["state_dict"], official_table())
    return atomic_write(out, lambda tmp: torch.save(state, tmp))


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args, overrides = parser.parse_known_args(argv)  # KEY=VALUE Hydra overrides (convert)
    bad = [o for o in overrides if "=" not in o or o.startswith("-") or args.command != "convert"]
    if bad:
        parser.error(f"unrecognized arguments: {' '.join(bad)}")
    try:
        if args.command == "convert":
            path = convert(args.src, args.dataset, args.out, overrides)
        else:
            path = export(args.src, args.out)
    except (CheckpointError, FileNotFoundError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

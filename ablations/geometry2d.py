"""How good each trained 2D model's geometry is on the test frames the ablation scores.

    python -m ablations.geometry2d CKPT [CKPT ...] [--frames 104] [hydra overrides ...]

Per Stage2D checkpoint (e.g. the cached ``<root>/cache/stage2d/<key>/model2d.ckpt`` of each seed),
on the first ``--frames`` test frames: the mean absolute depth error (m, GT-valid pixels); the
multi-plane occupancy head against its target (precision, recall, IoU of ``logit > 0`` over the
weighted entries); and, after BU's and BUOL's lifting of the predicted outputs, the share of
the GT surface voxels (TDF < 1 voxel) inside the lifted region (and, for BUOL, inside its
occupied part), beside the same shares lifted from ground-truth 2D. The geometry sweep
replaces exactly these inputs (``oracle2d=[depth, occupancy2d]``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from buol.classes import NUM_LOGITS
from buol.lit.frozen2d import load_model2d
from buol.models.oracle2d import oracle_outputs

CONF = Path(__file__).resolve().parents[1] / "conf"


def _lifted_shares(lifting, out2d: dict, batch: dict, prefix: str) -> dict[str, int]:
    """GT surface voxels inside the lifted region (and its occupied part, with occupancy)."""
    lifted = lifting(depth=out2d["depth"], intrinsic=batch["intrinsic"],
                     semantic2d=out2d["semantic2d"], occupancy2d=out2d["occupancy2d"])
    surface = (batch["geometry"] < 1) & batch["frustum_mask"]
    counts = {f"{prefix}region": int((surface & lifted["mask"]).sum())}
    if "occupancy" in lifted:
        occupied = lifted["mask"] & (lifted["occupancy"][:, 0] > 0.5)
        counts[f"{prefix}occupied"] = int((surface & occupied).sum())
    return counts


def evaluate(ckpt: Path, data, liftings: dict) -> dict[str, float]:
    """The figures of the module docstring for one checkpoint; ``liftings``: name -> Lifting."""
    model, _ = load_model2d(ckpt)
    sums = dict.fromkeys(("depth_err", "depth_px", "tp", "fp", "fn", "surface"), 0.0)
    shares: dict[str, int] = {}
    with torch.no_grad():
        for batch in data.test_dataloader():
            out2d = model(batch["image"])
            valid = batch["depth"] > 0
            sums["depth_err"] += float((out2d["depth"][:, 0] - batch["depth"]).abs()[valid].sum())
            sums["depth_px"] += int(valid.sum())
            weight, target = batch["occupancy2d_weight"] > 0, batch["occupancy2d"] > 0.5
            pred = out2d["occupancy2d"] > 0
            sums["tp"] += int((pred & target & weight).sum())
            sums["fp"] += int((pred & ~target & weight).sum())
            sums["fn"] += int((~pred & target & weight).sum())
            sums["surface"] += int(((batch["geometry"] < 1) & batch["frustum_mask"]).sum())
            gt = oracle_outputs(batch, num_classes=NUM_LOGITS)
            for name, lifting in liftings.items():
                for source, outputs in (("", out2d), ("gt_", gt)):
                    for key, n in _lifted_shares(lifting, outputs, batch, source).items():
                        shares[f"{name}_{key}"] = shares.get(f"{name}_{key}", 0) + n
    tp, fp, fn = sums["tp"], sums["fp"], sums["fn"]
    return {
        "depth_abs_m": sums["depth_err"] / sums["depth_px"],
        "occ_precision": 100 * tp / max(tp + fp, 1),
        "occ_recall": 100 * tp / max(tp + fn, 1),
        "occ_iou": 100 * tp / max(tp + fp + fn, 1),
        **{f"surface_in_{k}": 100 * n / sums["surface"] for k, n in shares.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--frames", type=int, default=104, help="first test frames")
    args, overrides = parser.parse_known_args()
    liftings = {}
    for name in ("bu", "buol"):
        with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
            cfg = compose("train", overrides=[f"model={name}", f"data.limit_frames={args.frames}",
                                              *overrides])
        liftings[name] = instantiate(cfg.model.stage3d.lifting)
    data = instantiate(cfg.data)
    data.batch_size, data.num_workers = 8, 0
    data.prepare_data()
    data.setup("test")
    for ckpt in args.checkpoints:
        row = evaluate(ckpt, data, liftings)
        print(ckpt, " ".join(f"{k}={v:.3f}" for k, v in row.items()), flush=True)


if __name__ == "__main__":
    main()

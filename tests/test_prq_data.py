"""PRQ on the real 3D-Front and Matterport3D samples (256^3): perfect = 100, perturbed = naive."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from prq_reference import assert_same, reference_prq

from buol.metrics import panoptic_reconstruction_quality

MATTERPORT_ID = "4e8783c34d27454e95c4bedd4f62154f"


@pytest.fixture(scope="module")
def front3d(reference_data: Path) -> dict[str, np.ndarray]:
    folder = reference_data / "front3d-sample"
    seg = np.load(folder / "segmentation_0007.mapped.npz")["data"]
    return {
        "gt_semantic": seg[0],
        "gt_instance": seg[1],
        "gt_distance": np.load(folder / "geometry_0007.npz")["data"],
        "frustum_mask": np.load(reference_data / "frustum_mask.npz")["mask"],
    }


@pytest.fixture(scope="module")
def matterport(reference_data: Path) -> dict[str, np.ndarray]:
    folder = reference_data / "matterport-sample"
    seg = np.load(folder / f"{MATTERPORT_ID}_segmentation1_4.mapped.npz")["data"]
    geometry = np.load(folder / f"{MATTERPORT_ID}_geometry1_4.npz")
    sem, ins = seg[0], seg[1].copy()
    ins[np.isin(sem, (10, 11, 12))] = 0  # input convention: stuff carries instance 0
    return {
        "gt_semantic": sem,
        "gt_instance": ins,
        "gt_distance": geometry["data"],
        "frustum_mask": ~geometry["mask"],  # the file's mask is True outside the frustum
    }


def perturbed(gt: dict[str, np.ndarray], seed: int) -> dict[str, np.ndarray]:
    """A prediction: one instance shifted, one dropped, one relabelled, an extra lamp, noise."""
    rng = np.random.default_rng(seed)
    sem, ins = gt["gt_semantic"].astype(np.int64), gt["gt_instance"].astype(np.int64)
    ids = [k for k in np.unique(ins).tolist() if k > 0]
    shifted, dropped, relabelled = ids[0], ids[1], ids[-1]
    moved = np.roll(ins == shifted, 2, axis=0)
    cls = sem[ins == shifted][0]
    pred_sem, pred_ins = sem.copy(), ins.copy()
    pred_sem[ins == shifted], pred_ins[ins == shifted] = 0, 0
    pred_sem[moved], pred_ins[moved] = cls, shifted
    pred_sem[ins == dropped], pred_ins[ins == dropped] = 0, 0
    pred_sem[ins == relabelled] = 1
    xs, ys, zs = np.nonzero(sem == 11)
    lamp = (
        slice(xs.min(), xs.min() + 6),
        slice(ys.min() - 8, ys.min() - 2),
        slice(zs.max() - 6, zs.max()),
    )
    pred_sem[lamp], pred_ins[lamp] = 8, 999
    flip = (rng.random(sem.shape) < 0.2) & (sem == 10)
    pred_sem[flip] = 0
    distance = np.where(pred_sem > 0, 0.5, 3.0).astype(np.float32)
    distance[(rng.random(sem.shape) < 0.1) & (pred_sem > 0)] = 1.2  # labelled, off the surface
    return gt | {"pred_semantic": pred_sem, "pred_instance": pred_ins, "pred_distance": distance}


def score(frame: dict[str, np.ndarray], **kwargs) -> dict[str, float]:
    return panoptic_reconstruction_quality(
        **{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in frame.items()}, **kwargs
    )


def perfect(gt: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return gt | {"pred_semantic": gt["gt_semantic"], "pred_instance": gt["gt_instance"],
                 "pred_distance": gt["gt_distance"]}  # fmt: skip


@pytest.mark.parametrize("protocol", ["dahnert", "buol"])
def test_front3d_perfect_prediction_scores_100(front3d, protocol):
    result = score(perfect(front3d), protocol=protocol)
    assert result["prq"] == result["rsq"] == result["rrq"] == 100.0
    # sofa, table (two instances), other furniture, wall, floor
    assert result["tp/table"] == 2 and result["tp/sofa"] == 1 and result["tp/wall"] == 1


def test_matterport_perfect_prediction_scores_100(matterport):
    result = score(perfect(matterport), protocol="buol", dataset="matterport")
    assert result["prq"] == 100.0 and result["tp/ceiling"] == 1


@pytest.mark.parametrize(
    "protocol",
    ["dahnert", pytest.param("buol", marks=pytest.mark.slow)],  # naive: ~10 s each
)
def test_front3d_perturbed_prediction_equals_the_naive_port(front3d, protocol):
    frame = perturbed(front3d, seed=0)
    result = score(frame, protocol=protocol)
    assert 0 < result["prq"] < 100 and result["fp/lamp"] == 1
    assert_same(result, reference_prq([frame], rule=protocol))


@pytest.mark.slow
def test_matterport_perturbed_prediction_equals_the_naive_port(matterport):
    frame = perturbed(matterport, seed=1)
    result = score(frame, protocol="buol", dataset="matterport")
    assert 0 < result["prq"] < 100
    assert_same(result, reference_prq([frame], rule="buol", dataset="matterport"))

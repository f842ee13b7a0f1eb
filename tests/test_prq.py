"""PRQ on hand-made frames: the worked examples of the reference rules, against the naive port."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from prq_reference import assert_same, reference_prq

from buol.classes import FRONT3D, MATTERPORT
from buol.metrics import (
    PanopticReconstructionQuality,
    build_segments,
    panoptic_reconstruction_quality,
)

G = 24
CHAIR, TABLE, LAMP, WALL, FLOOR = 3, 5, 8, 10, 11


def scene() -> dict[str, np.ndarray]:
    """GT = prediction: a 4^3 chair (id 1), a 4^3 table (id 2), a wall and a floor plane."""
    sem = np.zeros((G, G, G), dtype=np.int64)
    ins = np.zeros_like(sem)
    sem[:, 2:, 1] = WALL
    sem[:, 1, :] = FLOOR
    put(sem, ins, (slice(3, 7), slice(3, 7), slice(3, 7)), CHAIR, 1)
    put(sem, ins, (slice(11, 15), slice(3, 7), slice(10, 14)), TABLE, 2)
    return frame(sem, ins)


def put(sem, ins, box, category, instance) -> None:
    sem[box] = category
    ins[box] = instance


def frame(sem, ins, pred_sem=None, pred_ins=None) -> dict[str, np.ndarray]:
    pred_sem = sem.copy() if pred_sem is None else pred_sem
    pred_ins = ins.copy() if pred_ins is None else pred_ins
    return {
        "gt_semantic": sem,
        "gt_instance": ins,
        "pred_semantic": pred_sem,
        "pred_instance": pred_ins,
        "gt_distance": distance(sem),
        "pred_distance": distance(pred_sem),
    }


def distance(sem: np.ndarray) -> np.ndarray:
    """Labelled voxels on the surface (0.5), the rest at the truncation (3)."""
    return np.where(sem > 0, 0.5, 3.0)


def remove(f: dict, category: int, *, side: str = "pred") -> None:
    sem, ins = f[f"{side}_semantic"], f[f"{side}_instance"]
    ins[sem == category] = 0
    sem[sem == category] = 0
    f[f"{side}_distance"] = distance(sem)


def score(frames: list[dict], protocol: str = "dahnert", **kwargs) -> dict[str, float]:
    """The metric's result, checked against the naive reference on the same frames."""
    metric = PanopticReconstructionQuality(protocol=protocol, **kwargs)
    for f in frames:
        metric.update(**{k: torch.from_numpy(v) for k, v in f.items()})
    result = metric.compute()
    expected = reference_prq(frames, rule=protocol, **kwargs)
    assert_same(result, expected)
    return result


@pytest.mark.parametrize("protocol", ["dahnert", "buol"])
def test_perfect_prediction_is_100_and_only_gt_classes_enter(protocol):
    result = score([scene()], protocol)
    assert result["prq"] == result["rsq"] == result["rrq"] == 100.0
    assert result["prq_th"] == result["prq_st"] == 100.0
    assert {k for k in result if k.startswith("prq/")} == {
        "prq/chair", "prq/table", "prq/wall", "prq/floor"
    }  # fmt: skip
    assert result["tp/chair"] == 1 and result["fp/lamp"] == 0


@pytest.mark.parametrize("protocol", ["dahnert", "buol"])
def test_shifted_chair_scores_its_thickened_iou(protocol):
    f = scene()
    sem, ins = f["pred_semantic"], f["pred_instance"]
    sem[sem == CHAIR], ins[ins == 1] = 0, 0
    put(sem, ins, (slice(5, 9), slice(3, 7), slice(3, 7)), CHAIR, 1)
    f["pred_distance"] = distance(sem)
    result = score([f], protocol)
    # 4^3 cubes thicken to 6^3; shifted by 2: IoU = 4 / 8 (raw surface IoU would be 2 / 6).
    assert result["prq/chair"] == pytest.approx(50.0)
    assert result["rrq/chair"] == 100.0 and result["prq/table"] == 100.0


@pytest.mark.parametrize("protocol", ["dahnert", "buol"])
def test_missed_table_is_a_false_negative_in_the_averages(protocol):
    f = scene()
    remove(f, TABLE)
    result = score([f], protocol)
    assert result["fn/table"] == 1 and result["prq/table"] == 0.0 and result["rsq/table"] == 0.0
    assert result["prq"] == pytest.approx(75.0)


def test_extra_chair_adds_half_a_false_positive():
    f = scene()
    put(f["pred_semantic"], f["pred_instance"], (slice(16, 20), slice(12, 16), slice(16, 20)),
        CHAIR, 7)  # fmt: skip
    f["pred_distance"] = distance(f["pred_semantic"])
    result = score([f])
    assert result["fp/chair"] == 1 and result["prq/chair"] == pytest.approx(100 / 1.5)


@pytest.mark.parametrize("protocol", ["dahnert", "buol"])
def test_false_positive_of_a_class_absent_from_gt_is_dropped(protocol):
    f = scene()
    put(f["pred_semantic"], f["pred_instance"], (slice(16, 20), slice(12, 16), slice(16, 20)),
        LAMP, 9)  # fmt: skip
    f["pred_distance"] = distance(f["pred_semantic"])
    result = score([f], protocol)
    assert result["fp/lamp"] == 1 and "prq/lamp" not in result and result["prq"] == 100.0


@pytest.mark.parametrize(("shift", "matched"), [(3, False), (2, True)])
def test_iou_exactly_a_quarter_is_no_match(shift, matched):
    f = scene()
    sem, ins = f["pred_semantic"], f["pred_instance"]
    for s in (sem, f["gt_semantic"]):
        s[s == CHAIR] = 0
    for i in (ins, f["gt_instance"]):
        i[i == 1] = 0
    # 3^3 cubes thicken to 5^3; shift 3 gives IoU 2 / 8 = 0.25 exactly, shift 2 gives 3 / 7.
    put(f["gt_semantic"], f["gt_instance"], (slice(3, 6),) * 3, CHAIR, 1)
    put(sem, ins, (slice(3 + shift, 6 + shift), slice(3, 6), slice(3, 6)), CHAIR, 1)
    f["gt_distance"], f["pred_distance"] = distance(f["gt_semantic"]), distance(sem)
    result = score([f])
    assert result["tp/chair"] == int(matched) and result["fn/chair"] == int(not matched)


def test_no_floor_anywhere_dahnert_counts_empty_segments_buol_does_not():
    f = scene()
    remove(f, FLOOR, side="gt")
    remove(f, FLOOR, side="pred")
    dahnert = score([f], "dahnert")
    assert dahnert["fn/floor"] == dahnert["fp/floor"] == 1 and dahnert["prq/floor"] == 0.0
    buol = score([f], "buol")
    assert "prq/floor" not in buol and buol["fn/floor"] == buol["fp/floor"] == 0
    assert buol["prq"] == 100.0


@pytest.mark.parametrize(("matching", "tp"), [("greedy", 1), ("optimal", 2)])
def test_greedy_order_decides_the_match(matching, tp):
    sem = np.zeros((G, G, G), dtype=np.int64)
    ins = np.zeros_like(sem)
    yz = (slice(3, 6), slice(3, 6))
    put(sem, ins, (slice(3, 5), *yz), CHAIR, 1)  # A, first in GT order
    put(sem, ins, (slice(5, 6), *yz), CHAIR, 2)  # B
    pred_sem, pred_ins = np.zeros_like(sem), np.zeros_like(ins)
    # P1 (id 1) passes for A (IoU 0.6) but fits B better (0.75); P2 (id 2) fits A (0.75), not B.
    put(pred_sem, pred_ins, (slice(4, 6), *yz), CHAIR, 1)
    put(pred_sem, pred_ins, (slice(3, 4), *yz), CHAIR, 2)
    f = frame(sem, ins, pred_sem, pred_ins)
    if matching == "greedy":
        result = score([f], "buol")
    else:
        result = panoptic_reconstruction_quality(
            **{k: torch.from_numpy(v) for k, v in f.items()}, protocol="buol", matching=matching
        )
    assert result["tp/chair"] == tp
    assert result["prq/chair"] == pytest.approx(100 * (0.6 if tp == 1 else 1.5) / 2)


def test_frames_accumulate_before_averaging():
    missed = scene()
    remove(missed, CHAIR)
    result = score([scene(), missed])
    # chair: tp 1, fn 1 over the split -> PQ 1 / 1.5; the per-frame mean would be (100 + 75) / 2.
    assert result["prq/chair"] == pytest.approx(100 / 1.5)
    assert result["prq"] == pytest.approx((300 + 100 / 1.5) / 4)


def test_frustum_and_surface_restrict_the_masks():
    f = scene()
    f["pred_distance"] = f["pred_distance"].copy()
    f["pred_distance"][3:7, 3:7, 3:5] = 1.0  # half the predicted chair is off the surface (>= 1)
    frustum = np.ones((G, G, G), dtype=bool)
    frustum[12:] = False  # cuts the table
    f["frustum_mask"] = frustum
    for protocol in ("dahnert", "buol"):
        result = score([f], protocol)
        assert 0 < result["prq/chair"] < 100 and result["prq/table"] == 100.0


def test_batched_update_equals_frame_by_frame_and_functional():
    frames = [scene(), scene()]
    remove(frames[1], TABLE)
    batch = {k: torch.from_numpy(np.stack([f[k] for f in frames])) for k in frames[0]}
    metric = PanopticReconstructionQuality(protocol="buol")
    metric.update(**batch)
    batched = metric.compute()
    assert_same(batched, score(frames, "buol"))
    assert_same(batched, panoptic_reconstruction_quality(**batch, protocol="buol"))
    metric.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert math.isnan(metric.compute()["prq"])  # empty metric: no category, NaN


def test_centred_and_no_thickening_departures_match_the_naive_port():
    f = scene()
    sem, ins = f["pred_semantic"], f["pred_instance"]
    sem[sem == CHAIR], ins[ins == 1] = 0, 0
    put(sem, ins, (slice(5, 9), slice(3, 7), slice(3, 7)), CHAIR, 1)
    f["pred_distance"] = distance(sem)
    none = score([f], thickening="none")
    assert none["prq/chair"] == pytest.approx(100 * 2 / 6)
    assert score([f], thickening="centred")["prq/chair"] == pytest.approx(50.0)


@pytest.mark.parametrize(("thickening", "iou"), [("shifted", 4 / 6), ("centred", 4 / 7)])
def test_thickening_is_anchored_at_the_voxel_and_clipped_at_the_grid(thickening, iou):
    f = scene()
    for side, x in (("gt", 20), ("pred", 18)):
        sem, ins = f[f"{side}_semantic"], f[f"{side}_instance"]
        sem[sem == CHAIR], ins[ins == 1] = 0, 0
        put(sem, ins, (slice(x, x + 4), slice(12, 16), slice(12, 16)), CHAIR, 1)
        f[f"{side}_distance"] = distance(sem)
    # GT touches the +x border: shifted, it grows only to the border; centred, it grows to -x.
    assert score([f], thickening=thickening)["prq/chair"] == pytest.approx(100 * iou)


def _inputs(**changes) -> dict[str, torch.Tensor]:
    base = {k: torch.from_numpy(v) for k, v in scene().items()}
    return base | changes


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"pred_semantic": torch.zeros(G, G, G + 1, dtype=torch.long)}, "pred_semantic has shape"),
        ({"gt_instance": torch.zeros(G, G, G)}, "gt_instance must be an integer tensor"),
        ({"pred_distance": torch.zeros(G, G, G, dtype=torch.int32)}, "pred_distance must be a"),
        ({"frustum_mask": torch.ones(G, G, G)}, "frustum_mask must be a bool"),
        ({"gt_semantic": torch.full((G, G, G), 13)}, r"gt_semantic contains labels \[13\]"),
        ({"pred_semantic": torch.full((G, G, G), -2)}, r"pred_semantic contains labels \[-2\]"),
        ({"pred_instance": torch.full((G, G, G), -1)}, "pred_instance holds ids"),
        ({"gt_semantic": np.zeros((G, G, G))}, "gt_semantic must be a torch.Tensor"),
        ({"gt_semantic": torch.zeros(G, G, dtype=torch.long)}, "gt_semantic must be"),
    ],
)
def test_bad_input_names_the_argument(changes, message):
    with pytest.raises(ValueError, match=message):
        panoptic_reconstruction_quality(**_inputs(**changes))


def test_ceiling_is_rejected_by_the_front3d_table_and_inert_by_default():
    f = scene()
    put(f["pred_semantic"], f["pred_instance"], (slice(16, 20), slice(20, 22), slice(2, 20)),
        12, 0)  # fmt: skip
    f["pred_distance"] = distance(f["pred_semantic"])
    inputs = {k: torch.from_numpy(v) for k, v in f.items()}
    with pytest.raises(ValueError, match=r"pred_semantic contains labels \[12\]"):
        panoptic_reconstruction_quality(**inputs, class_table=FRONT3D)
    result = score([f], "buol")
    assert result["fp/ceiling"] == 1 and result["prq"] == 100.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"protocol": "panoptic"}, "protocol must be one of"),
        ({"dataset": "scannet"}, "dataset must be one of"),
        ({"thickening": "round"}, "thickening must be one of"),
        ({"matching": "hungarian"}, "matching must be one of"),
    ],
)
def test_bad_constructor_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PanopticReconstructionQuality(**kwargs)


def test_segment_order_and_classes_of_both_rules():
    # voxels: (semantic, instance)
    sem = torch.tensor([5, 3, 10, 11, 3, 12, 5, 4, 3, 0, 10])
    ins = torch.tensor([7, 9, 4, 0, 2, 0, 0, 9, 9, 3, 0])
    dahnert = build_segments(sem, ins, rule="dahnert", class_table=MATTERPORT)
    # ids 2, 7, 9 (id 9: chair twice, sofa once -> chair; id 4 only on wall: no segment).
    assert dahnert.classes.tolist() == [CHAIR, TABLE, CHAIR, WALL, FLOOR]
    assert dahnert.index.tolist() == [1, 2, 3, 4, 0, -1, -1, 2, 2, -1, 3]
    buol = build_segments(sem, ins, rule="buol", class_table=MATTERPORT)
    # (3, 2), (3, 9), (4, 9), (5, 7), (10, 0), (11, 0), (12, 0); thing voxels with id 0: none.
    assert buol.classes.tolist() == [CHAIR, CHAIR, 4, TABLE, WALL, FLOOR, 12]
    assert buol.index.tolist() == [3, 1, 4, 5, 0, 6, -1, 2, 1, -1, 4]
    empty = build_segments(sem[:0], ins[:0], rule="dahnert", class_table=MATTERPORT)
    assert empty.classes.tolist() == [WALL, FLOOR] and len(empty) == 2


@pytest.mark.parametrize("protocol", ["dahnert", "buol"])
def test_instance_ids_need_not_be_small(protocol):
    small = scene()
    large = {k: v.copy() for k, v in small.items()}
    for key in ("gt_instance", "pred_instance"):
        large[key][large[key] == 1] = 2_000_000_011  # beyond LABEL_DIVISOR and the rank table
        large[key][large[key] == 2] = 1000
    assert_same(score([large], protocol), score([small], protocol))


@pytest.mark.parametrize("shape", [(4, 8, 16), (3, 5, 7)])
def test_unravel_shift_and_division_paths_equal_numpy(shape):
    from buol.metrics.surface import _unravel

    flat = torch.arange(math.prod(shape))[::3]
    expected = np.stack(np.unravel_index(flat.numpy(), shape))
    np.testing.assert_array_equal(_unravel(flat, torch.Size(shape)).numpy(), expected)


@pytest.mark.parametrize("divisor", [8, 16, 6])
def test_floor_division_by_shift_matches_floor_divide_on_negatives(divisor):
    from buol.metrics.overlap import _floor_div_

    x = torch.arange(-40, 41)
    expected = torch.div(x, divisor, rounding_mode="floor")
    assert torch.equal(_floor_div_(x.clone(), divisor), expected)


@pytest.mark.parametrize("values", [(0, 1, 5, 12), (10, 11), ()])
def test_is_in_lookup_equals_isin_including_out_of_range_ids(values):
    from buol.classes import is_in

    labels = torch.arange(-3, 20)
    expected = torch.isin(labels, torch.tensor(values, dtype=torch.long))
    assert torch.equal(is_in(labels, values), expected)


def test_overlap_counts_stay_exact_under_bf16_autocast():
    # Lightning's bf16-mixed wraps the eval step in autocast; a bfloat16 matmul rounds counts
    # above 256 (1300 -> 1296), which shifted the in-training PRQ.
    from buol.metrics.overlap import _gram

    blocks = torch.zeros(1, 1, 4096, dtype=torch.int64)  # (blocks, words, voxels): 2 mask bits
    blocks[0, 0, :1000] = 0b11
    blocks[0, 0, 1000:1301] = 0b01
    with torch.autocast("cpu", dtype=torch.bfloat16):
        gram = _gram(blocks, 2, 63)
    assert gram.tolist() == [[1301, 1000], [1000, 1000]]

"""PRQ on random volumes equals the naive port, for every preset and departure."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from prq_reference import OFFSETS, assert_same, maxpool, reference_prq, thicken

from buol.classes import MATTERPORT
from buol.metrics import PanopticReconstructionQuality, PRQProtocol, build_segments, prq_protocol
from buol.metrics.overlap import thickened_overlaps

PALETTE = np.array([0, 0, 0, 1, 3, 3, 5, 10, 11, 12])


def random_frame(rng: np.random.Generator, shape: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """Blocky GT, a perturbed prediction (shifted, relabelled, noisy), distances, frustum."""
    coarse = [max(1, s // 2) for s in shape]
    sem = np.kron(rng.choice(PALETTE, coarse), np.ones((2, 2, 2), dtype=np.int64))
    ins = np.kron(rng.integers(0, 4, coarse), np.ones((2, 2, 2), dtype=np.int64))
    sem, ins = _fit(sem, shape), _fit(ins, shape)
    noise = rng.random(shape) < 0.1
    sem[noise] = rng.choice(PALETTE, noise.sum())
    pred_sem = np.roll(sem, rng.integers(-1, 2, 3), axis=(0, 1, 2))
    pred_ins = np.roll(ins, rng.integers(-1, 2, 3), axis=(0, 1, 2))
    flip = rng.random(shape) < 0.15
    pred_sem[flip] = rng.choice(PALETTE, flip.sum())
    pred_ins[flip] = rng.integers(0, 5, flip.sum())
    frame = {"gt_semantic": sem, "gt_instance": ins, "pred_semantic": pred_sem,
             "pred_instance": pred_ins}  # fmt: skip
    for side in ("gt", "pred"):
        if rng.random() < 0.8:
            frame[f"{side}_distance"] = rng.uniform(-2.5, 2.5, shape)
    if rng.random() < 0.7:
        frame["frustum_mask"] = rng.random(shape) < 0.85
    return frame


def _fit(vol: np.ndarray, shape) -> np.ndarray:
    out = np.zeros(shape, dtype=np.int64)
    x, y, z = (min(a, b) for a, b in zip(shape, vol.shape))
    out[:x, :y, :z] = vol[:x, :y, :z]
    return out


def metric_result(frames, protocol, dataset, thickening):
    metric = PanopticReconstructionQuality(protocol, dataset, thickening=thickening)
    for frame in frames:
        metric.update(**{k: torch.from_numpy(v) for k, v in frame.items()})
    return metric.compute()


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.tuples(st.integers(3, 11), st.integers(3, 11), st.integers(3, 11)),
    num_frames=st.integers(1, 3),
    protocol=st.sampled_from(["dahnert", "buol"]),
    dataset=st.sampled_from(["front3d", "matterport"]),
    thickening=st.sampled_from(["shifted", "centred", "none"]),
)
def test_random_frames_match_the_naive_port(seed, shape, num_frames, protocol, dataset, thickening):
    rng = np.random.default_rng(seed)
    frames = [random_frame(rng, shape) for _ in range(num_frames)]
    expected = reference_prq(frames, rule=protocol, dataset=dataset, thickening=thickening)
    assert_same(metric_result(frames, protocol, dataset, thickening), expected)


@pytest.mark.parametrize("count", [6, 12, 24, 40, 70])
@pytest.mark.parametrize("dataset", ["front3d", "matterport"])
def test_many_overlapping_instances_of_one_class(count, dataset):
    """8, 15, 31, 63 bits per word and several words: a 2^3 chair every 3 voxels, the
    prediction shifted by one voxel, so thickened neighbours overlap on both sides."""
    side = int(np.ceil(np.sqrt(count)))
    shape = (3 * side + 3, 3 * side + 3, 6)
    sem = np.zeros(shape, dtype=np.int64)
    ins = np.zeros_like(sem)
    for k in range(count):
        x, y = 3 * (k // side) + 1, 3 * (k % side) + 1
        sem[x : x + 2, y : y + 2, 1:3] = 3
        ins[x : x + 2, y : y + 2, 1:3] = k + 1
    frame = {"gt_semantic": sem, "gt_instance": ins, "pred_semantic": np.roll(sem, 1, axis=0),
             "pred_instance": np.roll(ins, 1, axis=0)}  # fmt: skip
    result = metric_result([frame], "buol", dataset, "shifted")
    assert result["tp/chair"] > 0
    assert_same(result, reference_prq([frame], rule="buol", dataset=dataset))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rule=st.sampled_from(["dahnert", "buol"]))
def test_segments_of_the_labelled_voxels_equal_those_of_the_volume(seed, rule):
    rng = np.random.default_rng(seed)
    sem = torch.from_numpy(rng.choice(PALETTE, (6, 5, 4)))
    ins = torch.from_numpy(rng.integers(0, 6, (6, 5, 4)))
    table = prq_protocol(rule).class_table
    dense = build_segments(sem, ins, rule=rule, class_table=table)
    labelled = sem != 0
    sparse = build_segments(sem[labelled], ins[labelled], rule=rule, class_table=table)
    assert torch.equal(dense.classes, sparse.classes)
    assert torch.equal(dense.index[labelled], sparse.index)
    assert (dense.index[~labelled] == -1).all()


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.tuples(st.integers(2, 13), st.integers(2, 13), st.integers(2, 13)),
    thickening=st.sampled_from(["shifted", "centred", "none"]),
    downsample=st.booleans(),
    tile=st.sampled_from([1, 2, 3, 5, 8, 64]),
    with_frustum=st.booleans(),
)
def test_block_sparse_overlaps_equal_dense_masks(
    seed, shape, thickening, downsample, tile, with_frustum
):
    rng = np.random.default_rng(seed)
    num_masks = [int(k) for k in rng.integers(0, 5, 3)]
    voxels = int(rng.integers(0, 40))
    flat = rng.integers(0, np.prod(shape), voxels)
    group = rng.integers(0, 3, voxels)
    member = rng.integers(0, 10**6, voxels) % np.maximum(1, np.take(num_masks, group))
    keep = np.take(num_masks, group) > 0
    triples = np.unique(np.stack((flat, group, member))[:, keep], axis=1)
    flat, group, member = triples
    frustum = rng.random(shape) < 0.7 if with_frustum else None
    window = PRQProtocol("buol", MATTERPORT, 1.0, downsample, thickening).window
    result = thickened_overlaps(
        torch.from_numpy(np.stack(np.unravel_index(flat, shape))),
        torch.from_numpy(group),
        torch.from_numpy(member),
        num_masks,
        grid_shape=shape,
        window=window,
        frustum=None if frustum is None else torch.from_numpy(frustum),
        tile=tile,
    )
    for g, k in enumerate(num_masks):
        masks = []
        for m in range(k):
            mask = np.zeros(shape, dtype=bool)
            mask.flat[flat[(group == g) & (member == m)]] = True
            mask = thicken(maxpool(mask) if downsample else mask, OFFSETS[thickening])
            if frustum is not None:
                mask &= frustum[::2, ::2, ::2] if downsample else frustum
            masks.append(mask.reshape(-1).astype(np.int64))
        assert (g in result) == (k > 0)
        if k:
            expected = np.array(masks) @ np.array(masks).T
            np.testing.assert_array_equal(result[g].numpy(), expected)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize(("protocol", "dataset"), [("dahnert", "front3d"), ("buol", "matterport")])
def test_cuda_equals_cpu(protocol, dataset):
    rng = np.random.default_rng(3)
    frames = [random_frame(rng, (12, 10, 11)) for _ in range(3)]
    results = []
    for device in ("cpu", "cuda"):
        metric = PanopticReconstructionQuality(protocol, dataset).to(device)
        for frame in frames:
            metric.update(**{k: torch.from_numpy(v).to(device) for k, v in frame.items()})
        results.append(metric.compute())
    assert_same(results[1], results[0])

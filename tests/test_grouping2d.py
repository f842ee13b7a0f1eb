"""2D post-processing: center NMS and pixel grouping against naive loops, hand-made panoptics."""

from __future__ import annotations

import pytest
import torch

from buol.models.grouping2d import find_instance_centers, group_pixels, panoptic2d


def _naive_centers(heat: torch.Tensor, threshold: float, kernel: int, top_k: int) -> list:
    h, w = heat.shape
    r = kernel // 2
    peaks = []
    for y in range(h):
        for x in range(w):
            v = float(heat[y, x])
            window = heat[max(y - r, 0) : y + r + 1, max(x - r, 0) : x + r + 1]
            if v > threshold and v == float(window.max()):
                peaks.append((-v, y * w + x, y, x))
    peaks = sorted(peaks)[:top_k]  # highest first, earlier raster position on ties
    return sorted((y, x) for _, _, y, x in peaks)


def test_centers_on_a_hand_made_heatmap() -> None:
    heat = torch.zeros(1, 12, 16)
    heat[0, 2, 3] = 0.9  # a clear peak
    heat[0, 4, 5] = 0.5  # within 3 px of the first: suppressed by the 7x7 NMS
    heat[0, 9, 13] = 0.3  # far away: kept
    heat[0, 9, 2] = 0.1  # not above the threshold
    centers = find_instance_centers(heat, threshold=0.1, nms_kernel=7, top_k=200)
    assert centers.dtype == torch.int64
    assert centers.tolist() == [[2, 3], [9, 13]]
    assert find_instance_centers(heat, nms_kernel=3).tolist() == [[2, 3], [4, 5], [9, 13]]
    assert find_instance_centers(heat, top_k=1).tolist() == [[2, 3]]
    assert find_instance_centers(torch.zeros(1, 5, 5)).shape == (0, 2)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(("kernel", "top_k"), [(7, 200), (3, 5), (5, 1)])
def test_centers_match_a_naive_loop(seed: int, kernel: int, top_k: int) -> None:
    g = torch.Generator().manual_seed(seed)
    # Quantised values make plateaus and equal scores, the cases where NMS rules matter.
    heat = torch.round(torch.rand(1, 13, 17, generator=g) * 6) / 6
    heat = heat * (torch.rand(1, 13, 17, generator=g) > 0.4)
    got = find_instance_centers(heat, threshold=0.1, nms_kernel=kernel, top_k=top_k)
    assert [tuple(c) for c in got.tolist()] == _naive_centers(heat[0], 0.1, kernel, top_k)


def test_group_pixels_two_instances() -> None:
    h, w = 10, 12
    mask = torch.zeros(h, w, dtype=torch.bool)
    mask[1:5, 1:6] = True  # instance A around (2.5, 3)
    mask[6:9, 7:11] = True  # instance B around (7, 8.5)
    centers = torch.tensor([[7, 8], [2, 3]])
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    in_a = ys < 5
    cy = torch.where(in_a, 2.5, 7.0)
    cx = torch.where(in_a, 3.0, 8.5)
    offset = torch.stack([cy - ys, cx - xs]).float()
    instance = group_pixels(centers, offset, mask)
    expected = torch.zeros(h, w, dtype=torch.int64)
    expected[1:5, 1:6] = 2  # the second center
    expected[6:9, 7:11] = 1
    assert instance.dtype == torch.int64
    assert torch.equal(instance, expected)
    assert torch.equal(group_pixels(centers, offset, torch.zeros_like(mask)), torch.zeros(h, w))
    assert torch.equal(group_pixels(torch.zeros(0, 2), offset, mask), torch.zeros(h, w))


def test_group_pixels_matches_a_naive_loop() -> None:
    g = torch.Generator().manual_seed(7)
    h, w = 9, 11
    centers = torch.randint(0, 9, (5, 2), generator=g)
    offset = 3 * torch.randn(2, h, w, generator=g)
    mask = torch.rand(h, w, generator=g) > 0.3
    got = group_pixels(centers, offset, mask)
    for y in range(h):
        for x in range(w):
            if not mask[y, x]:
                assert got[y, x] == 0
                continue
            ty, tx = y + float(offset[0, y, x]), x + float(offset[1, y, x])
            d = [(ty - float(cy)) ** 2 + (tx - float(cx)) ** 2 for cy, cx in centers]
            assert got[y, x] == 1 + d.index(min(d)), (y, x)


def _scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """14 x 16 frame: wall (10) left, floor (11) bottom strip, chair (3) and table (5) objects."""
    h, w, c = 14, 16, 13
    label = torch.full((h, w), 10)
    label[12:, :] = 11  # 32 floor pixels, below stuff_area=64
    label[2:7, 2:8] = 3  # chair, 30 pixels ...
    label[2:4, 2:8] = 4  # ... of which 12 predicted as sofa: the vote says chair
    label[7:11, 10:15] = 5  # table
    logits = 5.0 * torch.nn.functional.one_hot(label, c).permute(2, 0, 1).float()
    center = torch.zeros(1, h, w)
    center[0, 4, 5] = 0.8
    center[0, 8, 12] = 0.7
    center[0, 1, 14] = 0.6  # a center on the wall that no thing pixel picks
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    chair = ys < 7
    offset = torch.stack([torch.where(chair, 4, 8) - ys, torch.where(chair, 5, 12) - xs]).float()
    return logits, center, offset


def test_panoptic2d_hand_made_frame() -> None:
    logits, center, offset = _scene()
    result = panoptic2d(logits, center, offset, thing_ids=range(1, 10), stuff_area=64)
    assert result.centers.dtype == torch.float32
    assert result.centers.tolist() == [[4.0, 5.0], [8.0, 12.0]]
    assert result.classes.tolist() == [3, 5]
    expected = torch.zeros(14, 16, dtype=torch.int64)
    expected[2:7, 2:8] = 1
    expected[7:11, 10:15] = 2
    assert torch.equal(result.instance, expected)
    semantic = torch.full((14, 16), 10)
    semantic[12:, :] = 0  # the small floor segment is void
    semantic[2:7, 2:8] = 3
    semantic[7:11, 10:15] = 5
    assert torch.equal(result.semantic, semantic)
    kept_floor = panoptic2d(logits, center, offset, thing_ids=range(1, 10), stuff_area=32)
    assert (kept_floor.semantic[12:] == 11).all()


def test_panoptic2d_without_centers_leaves_things_void() -> None:
    logits, _, offset = _scene()
    result = panoptic2d(logits, torch.zeros(1, 14, 16), offset, thing_ids=range(1, 10))
    assert result.centers.shape == (0, 2) and result.classes.shape == (0,)
    assert (result.instance == 0).all()
    assert (result.semantic[2:7, 2:8] == 0).all()


def test_bad_input() -> None:
    logits, center, offset = _scene()
    with pytest.raises(ValueError, match=r"center2d: expected shape \(1, h, w\), got \(14, 16\)"):
        find_instance_centers(center[0])
    with pytest.raises(ValueError, match="nms_kernel"):
        find_instance_centers(center, nms_kernel=4)
    with pytest.raises(ValueError, match=r"offset2d: expected shape \(2, h, w\)"):
        group_pixels(torch.zeros(1, 2), offset[:1], torch.ones(14, 16, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask: expected bool"):
        group_pixels(torch.zeros(1, 2), offset, torch.ones(14, 16))
    with pytest.raises(ValueError, match=r"centers: expected shape \(K, 2\)"):
        group_pixels(torch.zeros(2), offset, torch.ones(14, 16, dtype=torch.bool))
    with pytest.raises(ValueError, match="offset2d: expected spatial size"):
        panoptic2d(logits, center, offset[:, :-1], thing_ids=[3])
    with pytest.raises(ValueError, match="thing_ids"):
        panoptic2d(logits, center, offset, thing_ids=[13])

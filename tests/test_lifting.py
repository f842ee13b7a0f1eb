"""Lifting against naive per-voxel loops on a 24^3 grid over a 16 x 12 image."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from buol.geometry import FRONT3D_INTRINSICS, FrustumGrid, Intrinsics
from buol.models.instance_channels import assign_instance_channels, instance_channel_targets
from buol.models.lifting import Lifting
from buol.models.room_layout import room_layout_depth

G, VOXEL, M, H, W, C = 24, 0.32, 20, 12, 16, 13
GRID_KW = dict(grid_size=G, voxel_size=VOXEL, num_planes=M)
K0 = FRONT3D_INTRINSICS.rescale(W, H)
K1 = Intrinsics(fx=K0.fx * 0.93, fy=K0.fy * 1.05, cx=K0.cx + 0.6, cy=K0.cy - 0.4, width=W, height=H)


def _matrix(k: Intrinsics) -> torch.Tensor:
    return torch.from_numpy(k.matrix()).float()


def _inputs(batch: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {
        "depth": 0.6 + 4.8 * torch.rand(batch, 1, H, W, generator=gen),
        "semantic2d": torch.randn(batch, C, H, W, generator=gen),
        "occupancy2d": torch.randn(batch, M, H, W, generator=gen),
    }


def _naive_voxels(k: Intrinsics):
    """Every valid voxel as (flat index, pixel row, pixel column, z, plane), by a Python loop."""
    grid = FrustumGrid(k, **GRID_KW)
    c = grid.centre
    for i in range(G):
        for j in range(G):
            for kk in range(G):
                x, y, z = (c[0] - i) * VOXEL, (c[1] - j) * VOXEL, (kk - c[2]) * VOXEL
                if not grid.depth_min <= z <= grid.depth_max:
                    continue
                u, v = k.fx * x / z + k.cx, k.fy * y / z + k.cy
                if 0 <= u < W and 0 <= v < H:
                    plane = min(max(math.floor(z * M / grid.plane_depth), 0), M - 1)
                    yield (i * G + j) * G + kk, math.floor(v), math.floor(u), z, plane


def _naive_room(depth: np.ndarray, semantic: np.ndarray, erosion: int = 5) -> np.ndarray:
    """The official room bound (reference §7.2) transcribed as loops, for one (h, w) frame; a
    pixel stays layout when every in-image pixel of its ``erosion`` x ``erosion`` window is."""
    h, w = depth.shape
    r = erosion // 2
    layout = np.isin(semantic, (10, 11, 12))
    eroded = np.zeros_like(layout)
    for v in range(h):
        for u in range(w):
            eroded[v, u] = all(layout[y, x] for y in range(max(v - r, 0), min(v + r + 1, h))
                               for x in range(max(u - r, 0), min(u + r + 1, w)))  # fmt: skip
    room = depth * eroded

    def first(values):
        return next((x for x in values if x != 0), 0.0)

    padded = room.copy()
    row_max, col_max = room.max(1), room.max(0)
    for line, fill in (
        (np.s_[0, :], first(row_max)),
        (np.s_[-1, :], first(row_max[::-1])),
        (np.s_[:, 0], first(col_max)),
        (np.s_[:, -1], first(col_max[::-1])),
    ):
        original = room[line]
        padded[line] = np.where(original == 0, fill, original)

    def fill_gaps(a):
        a = a.copy()
        for idx in np.flatnonzero(a == 0):
            left, right = a[:idx][a[:idx] != 0], a[idx + 1 :][a[idx + 1 :] != 0]
            a[idx] = max(left.min() if len(left) else 0.0, right.min() if len(right) else 0.0)
        return a

    col, row = fill_gaps(padded.max(0)), fill_gaps(padded.max(1))
    return np.minimum(col[None, :], row[:, None])


def _naive_lift(
    mode: str,
    inputs,
    ks,
    channel_of_id=None,
    far="frustum",
    front=3,
    back=5,
    band=3.0,
    plane_code=False,
):
    b = inputs["depth"].shape[0]
    depth = inputs["depth"][:, 0].double().numpy()
    soft = inputs["semantic2d"].softmax(1).double().numpy()
    occ = inputs["occupancy2d"].sigmoid().double().numpy() if mode == "occupancy" else None
    out = {
        "semantic": np.zeros((b, C, G**3)),
        "depth_code": np.zeros((b, 2, G**3)),
        "occupancy": np.zeros((b, G**3)),
        "mask": np.zeros((b, G**3), bool),
        "band": np.zeros((b, G**3), bool),
    }
    if channel_of_id is not None:
        out["instance"] = np.zeros((b, 17, G**3))
    for f in range(b):
        room = _naive_room(depth[f], soft[f].argmax(0)) if far == "room" else None
        for flat, pv, pu, z, plane in _naive_voxels(ks[f]):
            d = depth[f, pv, pu]
            d_plane = min(math.floor(d * M / 6.0), M - 1)
            if mode == "occupancy":
                inside = plane > d_plane - front
                if room is not None:
                    inside &= plane < min(math.floor(room[pv, pu] * M / 6.0), M - 1) + back
            else:
                inside = abs(z - d) <= band * VOXEL
            if not inside:
                continue
            out["mask"][f, flat] = True
            out["band"][f, flat] = abs(z - d) <= band * VOXEL  # the semantic prior's region
            out["semantic"][f, :, flat] = soft[f, :, pv, pu]
            offset = (plane - d_plane) * 6.0 / M if plane_code else z - d
            out["depth_code"][f, :, flat] = (np.sign(offset), abs(offset))
            if occ is not None:
                out["occupancy"][f, flat] = occ[f, plane, pv, pu]
            if channel_of_id is not None:
                pixel_id = inputs["instance2d"][f, pv, pu]
                out["instance"][f, channel_of_id[f, pixel_id], flat] = 1.0
    return out


def _compare(lifted, naive, keys):
    b = lifted["mask"].shape[0]
    np.testing.assert_array_equal(lifted["mask"].reshape(b, -1).numpy(), naive["mask"])
    assert naive["mask"].sum() > 200, "test region too small to mean anything"
    for key in keys:
        got = lifted[key].reshape(b, -1, G**3).double().numpy()
        np.testing.assert_allclose(
            got.squeeze(1) if key in ("occupancy", "band") else got,
            naive[key],
            atol=1e-5,
            err_msg=key,
        )


@pytest.mark.parametrize("plane_code", [False, True])
def test_occupancy_mode_to_frustum_end_matches_loop(plane_code):
    inputs = _inputs()
    lift = Lifting(mode="occupancy", far_bound="frustum", plane_depth_code=plane_code, **GRID_KW)
    lifted = lift(intrinsic=torch.stack([_matrix(K0), _matrix(K1)]), **inputs)
    naive = _naive_lift("occupancy", inputs, [K0, K1], plane_code=plane_code)
    _compare(lifted, naive, ("semantic", "occupancy", "depth_code", "band"))
    assert set(lifted) == {"semantic", "occupancy", "depth_code", "mask", "band", "frustum"}
    for f, k in enumerate((K0, K1)):  # each frame's own frustum, which holds what it lifts
        assert torch.equal(lifted["frustum"][f], lift.grid(_matrix(k), W, H).frustum_mask())
    assert not (lifted["mask"] & ~lifted["frustum"]).any()
    assert 0 < naive["band"].sum() < naive["mask"].sum()
    assert lifted["semantic"].shape == (2, C, G, G, G) and lifted["mask"].dtype == torch.bool


def _layout_inputs() -> dict[str, torch.Tensor]:
    """Wall left and top, floor at the bottom, a thing in the middle, void on the right."""
    inputs = _inputs(batch=2, seed=3)
    labels = torch.full((2, H, W), 3)
    labels[:, :, :6] = 10
    labels[:, :4, :] = 10
    labels[:, 9:, :10] = 11
    labels[1, :, 12:] = 0
    inputs["semantic2d"] = torch.nn.functional.one_hot(labels, C).permute(0, 3, 1, 2) * 8.0
    inputs["semantic2d"] += 0.1 * torch.randn(2, C, H, W)
    return inputs


def test_room_bound_matches_official_loops():
    inputs = _layout_inputs()
    depth = inputs["depth"][:, 0]
    semantic = inputs["semantic2d"].argmax(1)
    got = room_layout_depth(depth, semantic)
    for f in range(2):
        want = _naive_room(depth[f].double().numpy(), semantic[f].numpy())
        np.testing.assert_allclose(got[f].double().numpy(), want, atol=1e-6)
        assert (want > 0).all()
    gen = torch.Generator().manual_seed(5)
    random_depth = 0.5 + torch.rand(3, 9, 11, generator=gen) * 5
    random_labels = torch.randint(10, 13, (3, 9, 11), generator=gen)  # wall, floor, ceiling
    random_labels[torch.rand(3, 9, 11, generator=gen) < 0.08] = 3  # 8 % scattered chairs
    random_labels[2] = 3  # no layout pixel at all: bound 0 everywhere
    by_erosion = {}
    for erosion in (1, 3, 5):
        got = room_layout_depth(random_depth, random_labels, erosion=erosion)
        for f in range(3):
            want = _naive_room(random_depth[f].double().numpy(), random_labels[f].numpy(), erosion)
            np.testing.assert_allclose(got[f].double().numpy(), want, atol=1e-6, err_msg=erosion)
        assert (got[2] == 0).all() and (got[:2] > 0).all()
        by_erosion[erosion] = got[:2]
    # The window matters on these frames: each erosion gives another bound.
    assert not torch.equal(by_erosion[1], by_erosion[3])
    assert not torch.equal(by_erosion[3], by_erosion[5])


def test_occupancy_mode_with_room_bound_matches_loop():
    inputs = _layout_inputs()
    lift = Lifting(mode="occupancy", far_bound="room", **GRID_KW)
    lifted = lift(intrinsic=_matrix(K0), **inputs)
    naive = _naive_lift("occupancy", inputs, [K0, K0], far="room")
    _compare(lifted, naive, ("semantic", "occupancy", "depth_code"))
    to_end = Lifting(mode="occupancy", far_bound="frustum", **GRID_KW)(
        intrinsic=_matrix(K0), **inputs
    )["mask"]
    assert lifted["mask"].sum() < to_end.sum() and not (lifted["mask"] & ~to_end).any()


@pytest.mark.parametrize("band", [0.5, 3.0])
def test_surface_mode_matches_loop(band):
    inputs = _inputs(seed=5)
    del inputs["occupancy2d"]
    lifted = Lifting(mode="surface", surface_band=band, **GRID_KW)(
        intrinsic=torch.stack([_matrix(K1), _matrix(K0)]), **inputs
    )
    naive = _naive_lift("surface", inputs, [K1, K0], band=band)
    _compare(lifted, naive, ("semantic", "depth_code"))
    assert "occupancy" not in lifted
    assert (lifted["depth_code"][:, 1][lifted["mask"]] <= band * VOXEL + 1e-6).all()


def test_instance_mode_matches_loop():
    inputs = _inputs(seed=7)
    gen = torch.Generator().manual_seed(1)
    instance2d = torch.randint(0, 6, (2, H, W), generator=gen)
    inputs = {"depth": inputs["depth"], "instance2d": instance2d}
    lift = Lifting(mode="instance", assignment="random", **GRID_KW)
    lifted = lift(
        intrinsic=_matrix(K0),
        generator=torch.Generator().manual_seed(4),
        semantic2d=torch.randn(2, C, H, W),
        **inputs,
    )  # semantics are not lifted
    channel = lifted["instance_channel"]
    assert lifted["instance"].shape == (2, 17, G, G, G) and "semantic" not in lifted
    naive = _naive_lift(
        "surface",
        {**inputs, "semantic2d": torch.zeros(2, C, H, W)},
        [K0, K0],
        channel_of_id=channel,
    )
    _compare(lifted, naive, ("depth_code",))
    got = lifted["instance"].reshape(2, 17, -1).numpy()
    np.testing.assert_array_equal(got, naive["instance"])
    # One-hot inside the region, all-zero outside.
    np.testing.assert_array_equal(got.sum(1), naive["mask"].astype(float))


def test_batched_mixed_intrinsics_equal_single_frames():
    inputs = _inputs(seed=11)
    lift = Lifting(mode="occupancy", far_bound="frustum", cache_size=1, **GRID_KW)
    ks = torch.stack([_matrix(K1), _matrix(K0)])
    batched = lift(intrinsic=ks, **inputs)
    for f in range(2):
        single = lift(intrinsic=ks[f], **{k: v[f : f + 1] for k, v in inputs.items()})
        for key, value in single.items():
            torch.testing.assert_close(batched[key][f : f + 1], value, msg=key)
    assert len(lift._cache) == 1


def _hand_gradients(inputs, w_sem: np.ndarray, w_occ: np.ndarray):
    """d/d(semantic2d, occupancy2d) of sum(w_sem * lifted semantic) + sum(w_occ * lifted
    occupancy), worked by hand: each lifted voxel copies softmax(semantic2d) of its pixel and
    sigmoid(occupancy2d) of its (plane, pixel), so a pixel collects the weights of its voxels
    and the chain rule gives s * (g - s.g) and sigmoid' * g. Shapes (C, H, W), (M, H, W)."""
    inputs = {k: v.detach() for k, v in inputs.items()}
    mask = _naive_lift("occupancy", inputs, [K0])["mask"][0]
    g_sem, g_occ = np.zeros((C, H, W)), np.zeros((M, H, W))
    for flat, pv, pu, _, plane in _naive_voxels(K0):
        if mask[flat]:
            g_sem[:, pv, pu] += w_sem[:, flat]
            g_occ[plane, pv, pu] += w_occ[flat]
    soft = inputs["semantic2d"][0].softmax(0).double().numpy()
    sig = inputs["occupancy2d"][0].sigmoid().double().numpy()
    return soft * (g_sem - (soft * g_sem).sum(0)), sig * (1 - sig) * g_occ


def test_gradients_reach_semantics_and_occupancy_not_depth():
    inputs = {k: v.requires_grad_() for k, v in _inputs(batch=1).items()}
    lifted = Lifting(mode="occupancy", far_bound="frustum", **GRID_KW)(
        intrinsic=_matrix(K0), **inputs
    )
    gen = torch.Generator().manual_seed(9)
    w_sem, w_occ = torch.randn(C, G**3, generator=gen), torch.randn(G**3, generator=gen)
    loss = (lifted["semantic"].reshape(C, -1) * w_sem).sum()
    (loss + (lifted["occupancy"].reshape(-1) * w_occ).sum()).backward()
    want_sem, want_occ = _hand_gradients(inputs, w_sem.double().numpy(), w_occ.double().numpy())
    assert np.abs(want_sem).max() > 0.1 and np.abs(want_occ).max() > 0.1
    np.testing.assert_allclose(inputs["semantic2d"].grad[0].numpy(), want_sem, atol=1e-5)
    np.testing.assert_allclose(inputs["occupancy2d"].grad[0].numpy(), want_occ, atol=1e-5)
    assert not lifted["depth_code"].requires_grad and inputs["depth"].grad is None


def test_bad_inputs_name_the_argument():
    inputs = _inputs(batch=1)
    lift = Lifting(mode="occupancy", **GRID_KW)
    with pytest.raises(ValueError, match="occupancy2d"):
        lift(intrinsic=_matrix(K0), **{**inputs, "occupancy2d": inputs["occupancy2d"][:, :5]})
    with pytest.raises(ValueError, match="semantic2d"):
        lift(intrinsic=_matrix(K0), depth=inputs["depth"], occupancy2d=inputs["occupancy2d"])
    with pytest.raises(ValueError, match="intrinsic"):
        lift(intrinsic=torch.eye(4), **inputs)
    with pytest.raises(ValueError, match="NaN"):
        lift(intrinsic=_matrix(K0), **{**inputs, "depth": inputs["depth"] * float("nan")})
    with pytest.raises(ValueError, match="instance2d"):
        Lifting(mode="instance", **GRID_KW)(intrinsic=_matrix(K0), depth=inputs["depth"])
    with pytest.raises(ValueError, match="assignment"):
        Lifting(mode="surface", assignment="random")


def test_surface_band_hugs_the_real_3dfront_surface(reference_data):
    from buol.data.io import read_exr_depth

    sample = reference_data / "front3d-sample"
    depth = torch.from_numpy(read_exr_depth(sample / "depth_0007.exr")).float()
    # Nearest downsampling to the 160 x 120 lifting image: pixel centres at 2u + 0.5.
    depth = torch.nn.functional.interpolate(depth[None, None], size=(120, 160), mode="nearest")
    k = FRONT3D_INTRINSICS.rescale(160, 120)
    lifted = Lifting(mode="surface")(
        depth=depth, intrinsic=_matrix(k), semantic2d=torch.zeros(1, 1, 120, 160)
    )
    geometry = torch.from_numpy(np.load(sample / "geometry_0007.npz")["data"]).float()
    distance = geometry[lifted["mask"][0]]
    # Band voxels lie within the band (3) plus a voxel of discretisation of the GT surface; a
    # mirrored depth map or a 10 cm depth error gives 44-79 % here instead of 99 %.
    near = (distance <= 4.0).float().mean().item()
    assert distance.numel() > 20_000 and near > 0.95, near


# ----------------------------------------------------------------- TD-PD instance channels
def _frame_from_areas(areas: dict[int, int], size: tuple[int, int] = (6, 8)) -> torch.Tensor:
    flat = torch.zeros(size[0] * size[1], dtype=torch.int64)
    start = 0
    for instance, area in areas.items():
        flat[start : start + area] = instance
        start += area
    return flat[torch.randperm(flat.numel(), generator=torch.Generator().manual_seed(0))].view(size)


def test_category_assignment_hand_case():
    areas = {1: 10, 2: 4, 3: 7, 4: 2, 5: 1}
    classes = torch.tensor([[0, 5, 3, 3, 1, 9]])
    frame = _frame_from_areas(areas)[None]
    channel = assign_instance_channels(frame, classes, num_channels=4, assignment="category")
    # Kept: the 4 largest (id 5 dropped); order: category 1 (id 4), category 3 by area (3, 2),
    # category 5 (id 1).
    assert channel.tolist() == [[0, 4, 3, 2, 1, 0]]


def _naive_channels(frame: np.ndarray, classes: np.ndarray, k: int) -> dict[int, int]:
    ids, areas = np.unique(frame[frame > 0], return_counts=True)
    kept = sorted(zip(ids.tolist(), areas.tolist()), key=lambda t: (-t[1], t[0]))[:k]
    ordered = sorted(kept, key=lambda t: (classes[t[0]], -t[1], t[0]))
    return {instance: position + 1 for position, (instance, _) in enumerate(ordered)}


def test_assignments_against_naive_sorting():
    gen = torch.Generator().manual_seed(2)
    frames = torch.randint(0, 12, (3, 7, 9), generator=gen)
    frames[1][frames[1] > 4] = 0  # fewer instances than channels
    classes = torch.randint(1, 10, (3, 14), generator=gen)
    category = assign_instance_channels(frames, classes, num_channels=6, assignment="category")
    draws = [
        assign_instance_channels(
            frames, classes, num_channels=6, generator=torch.Generator().manual_seed(s)
        )
        for s in range(4)
    ]
    for f in range(3):
        want = _naive_channels(frames[f].numpy(), classes[f].numpy(), 6)
        got = {i: c for i, c in enumerate(category[f].tolist()) if c}
        assert got == want
        for rnd in draws:
            got = {i: c for i, c in enumerate(rnd[f].tolist()) if c}
            assert set(got) == set(want) and len(set(got.values())) == len(got)
            assert all(1 <= c <= 6 for c in got.values())
    again = assign_instance_channels(
        frames, classes, num_channels=6, generator=torch.Generator().manual_seed(0)
    )
    torch.testing.assert_close(again, draws[0])
    assert any(not torch.equal(draws[0], d) for d in draws[1:])


def _naive_targets(gt3d, gt2d, pred2d, channel_of_pred):
    out = np.zeros_like(gt3d)
    for f in range(gt3d.shape[0]):
        for g in np.unique(gt3d[f][gt3d[f] > 0]):
            best, best_iou = 0, 0.0
            for p in np.unique(pred2d[f][pred2d[f] > 0]):
                a, b = gt2d[f] == g, pred2d[f] == p
                iou = (a & b).sum() / max((a | b).sum(), 1)
                if iou > best_iou:
                    best, best_iou = p, iou
            channel = channel_of_pred[f, best] if best_iou > 0.5 else 0
            out[f][gt3d[f] == g] = channel if channel > 0 else -100
    return out


def test_instance_channel_targets():
    gt2d = torch.zeros(1, 4, 6, dtype=torch.int64)
    gt2d[0, :, :3], gt2d[0, :2, 3:] = 1, 2  # instance 3 is not visible in 2D
    pred2d = torch.zeros_like(gt2d)
    pred2d[0, :, :2], pred2d[0, :, 3:] = 1, 2  # IoU(1, 1) = 8/12, IoU(2, 2) = 6/12 (not > 0.5)
    gt3d = torch.tensor([[[[0, 1], [2, 3]]]]).expand(1, 2, 2, 2).contiguous()
    target = instance_channel_targets(gt3d, gt2d, pred2d, torch.tensor([[0, 7, 5]]))
    assert target[0, 0].tolist() == [[0, 7], [-100, -100]]
    # A match whose prediction has no channel (dropped beyond K) is ignored too.
    target = instance_channel_targets(gt3d, gt2d, pred2d, torch.tensor([[0, 0, 5]]))
    assert target[0, 0, 0, 1] == -100
    gen = torch.Generator().manual_seed(5)
    gt2d = torch.randint(0, 5, (2, 10, 12), generator=gen)
    pred2d = torch.where(torch.rand(2, 10, 12, generator=gen) < 0.85, gt2d, 0)
    pred2d = torch.where(pred2d == 2, 4, torch.where(pred2d == 4, 2, pred2d))  # relabelled
    gt3d = torch.randint(0, 6, (2, 5, 5, 5), generator=gen)
    channel = torch.randint(0, 17, (2, 5), generator=gen)
    got = instance_channel_targets(gt3d, gt2d, pred2d, channel)
    want = _naive_targets(gt3d.numpy(), gt2d.numpy(), pred2d.numpy(), channel.numpy())
    np.testing.assert_array_equal(got.numpy(), want)
    assert (got == -100).any() and (got > 0).any()
    with pytest.raises(ValueError, match="channel_of_pred"):
        instance_channel_targets(gt3d, gt2d, pred2d, channel[:, :3])

"""Lifting of the 2D predictions into the frustum voxel grid (BUOL, BU, BU-3D, TD-PD).

Every valid frustum voxel sees one pixel of the lifting image (``FrustumGrid.projection``); the
lifting gathers 2D maps at that pixel and scatters them into the dense volume, inside a region
that depends on the mode:

- ``"occupancy"`` (BUOL, paper eq. 2-3 as in the official code): voxels whose depth plane p
  satisfies ``p > plane(d) - front_margin`` and, with ``far_bound="room"``,
  ``p < plane(d_room) + back_margin`` (``room_layout_depth``); ``far_bound="frustum"`` lifts to
  the end of the frustum instead. Channels: semantic softmax, sigmoid multi-plane occupancy at
  (p, pixel), depth code.
- ``"surface"`` (BU, BU-3D; Dahnert et al.): voxels with ``|z - d| <= surface_band * voxel_size``
  (z-depth along the voxel's pixel ray). Channels: semantic softmax, depth code.
- ``"instance"`` (TD-PD): the same band; the 2D instance masks become one-hot channels
  (``buol.models.instance_channels``); no semantic volume (design contract), which also
  saves the (B, 13, G, G, G) float32 volume (0.87 GB per frame at 256^3).

The predicted depth d is detached (official code); softmax and sigmoid keep their gradients.
All channels are 0 outside the lifted region (``mask``).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Literal

import torch
from torch import nn

from buol.classes import CEILING, FLOOR, WALL
from buol.geometry import FrustumGrid, Intrinsics, VoxelProjection
from buol.models.instance_channels import assign_instance_channels
from buol.models.lifting_checks import check_depth, check_intrinsic, check_map
from buol.models.room_layout import room_layout_depth

LiftingMode = Literal["occupancy", "surface", "instance"]
# The instance-channel assignments each mode can lift (semantic: one channel per category).
MODE_ASSIGNMENTS: dict[str, tuple[str, ...]] = {
    "occupancy": ("semantic",),
    "surface": ("semantic",),
    "instance": ("random", "category"),
}


class Lifting(nn.Module):
    """Back-projection of the 2D predictions into a dense (G, G, G) frustum volume.

    No learnable parameters. Frustum projections are cached per intrinsic (LRU of
    ``cache_size`` entries, ~100 MB each at 256^3), so per-frame intrinsics (Matterport) work.

    Args:
        mode: ``"occupancy"`` (BUOL), ``"surface"`` (BU, BU-3D) or ``"instance"`` (TD-PD).
        grid_size, voxel_size, depth_min, depth_max, num_planes, plane_depth: the frustum grid
            (see ``FrustumGrid``; voxel_size and depths in metres).
        front_margin: occupancy mode, planes lifted in front of the predicted depth's plane
            (p > plane(d) - front_margin; 3 in the official code, 1 gives the paper's z >= d).
        back_margin: occupancy mode, planes lifted behind the room bound (5 official).
        far_bound: occupancy mode, ``"room"`` (official, default; frames without any layout
            pixel lift almost nothing, as in the official code) or ``"frustum"``.
        layout_classes: categories of the room layout for ``far_bound="room"``.
        surface_band: surface/instance modes, half-width of the band, voxels (3, Dahnert);
            in the occupancy mode it bounds the ``band`` output (the semantic prior's region).
            The margins and the band are counts of the grid in use; the configs convert the
            paper's metres (0.18 m, 0.30 m, 0.09 m) with ``buol.geometry.lengths``.
        num_channels: K instance channels of the instance mode (16); output has K + 1.
        assignment: ``"semantic"`` (deterministic semantic channels; occupancy and surface
            modes) or, for the instance mode, ``"random"`` / ``"category"`` instance channels;
            None picks ``"semantic"`` or ``"random"`` by mode.
        plane_depth_code: quantise the depth code to planes, (p - plane(d)) * plane_depth / M,
            as the official code does; default the continuous z - d of the design contract.
        cache_size: number of intrinsics whose projection is cached.
        lift_semantics: also lift the 2D semantic softmax (``semantic``); default True for the
            occupancy and surface modes, False for the instance mode (saves 0.87 GB at 256^3).
    """

    def __init__(
        self,
        *,
        mode: LiftingMode = "occupancy",
        grid_size: int = 256,
        voxel_size: float = 0.03,
        depth_min: float = 0.4,
        depth_max: float = 6.0,
        num_planes: int = 100,
        plane_depth: float = 6.0,
        front_margin: int = 3,
        back_margin: int = 5,
        far_bound: Literal["room", "frustum"] = "room",
        layout_classes: tuple[int, ...] = (WALL, FLOOR, CEILING),
        surface_band: float = 3.0,
        num_channels: int = 16,
        assignment: Literal["semantic", "random", "category"] | None = None,
        plane_depth_code: bool = False,
        cache_size: int = 4,
        lift_semantics: bool | None = None,
    ) -> None:
        super().__init__()
        if mode not in MODE_ASSIGNMENTS:
            raise ValueError(f"mode must be occupancy, surface or instance, got {mode!r}")
        if far_bound not in ("room", "frustum"):
            raise ValueError(f"far_bound must be 'room' or 'frustum', got {far_bound!r}")
        if surface_band < 0 or num_channels < 1 or cache_size < 1:
            raise ValueError("need surface_band >= 0, num_channels >= 1 and cache_size >= 1")
        if assignment is None:
            assignment = "random" if mode == "instance" else "semantic"
        allowed = MODE_ASSIGNMENTS[mode]
        if assignment not in allowed:
            raise ValueError(f"assignment {assignment!r} does not fit mode {mode!r}; "
                             f"expected one of {allowed}")
        self.mode, self.far_bound, self.assignment = mode, far_bound, assignment
        self.grid_kwargs = dict(grid_size=grid_size, voxel_size=voxel_size, depth_min=depth_min,
                                depth_max=depth_max, num_planes=num_planes,
                                plane_depth=plane_depth)
        self.front_margin, self.back_margin = front_margin, back_margin
        self.layout_classes = tuple(layout_classes)
        self.surface_band, self.num_channels = surface_band, num_channels
        self.plane_depth_code, self.cache_size = plane_depth_code, cache_size
        # The instance mode lifts semantics only on request (for the 3D model's semantic prior).
        self.lift_semantics = mode != "instance" if lift_semantics is None else lift_semantics
        self._cache: OrderedDict[tuple, tuple[FrustumGrid, VoxelProjection]] = OrderedDict()

    def grid(self, intrinsic: torch.Tensor, width: int, height: int) -> FrustumGrid:
        """The FrustumGrid of one (3, 3) intrinsic at the lifting resolution."""
        return self._projection(intrinsic, width, height, torch.device("cpu"))[0]

    def _projection(
        self, intrinsic: torch.Tensor, width: int, height: int, device: torch.device
    ) -> tuple[FrustumGrid, VoxelProjection]:
        fx, fy, cx, cy = (float(intrinsic[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
        key = (round(fx, 4), round(fy, 4), round(cx, 4), round(cy, 4), width, height, str(device))
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        grid = FrustumGrid(Intrinsics(fx, fy, cx, cy, width, height), **self.grid_kwargs)
        proj = grid.projection
        proj = VoxelProjection(*(getattr(proj, f).to(device) for f in
                                 ("voxel", "pixel", "depth", "plane", "u", "v")))
        self._cache[key] = (grid, proj)
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return grid, proj

    def forward(
        self,
        *,
        depth: torch.Tensor,
        intrinsic: torch.Tensor,
        semantic2d: torch.Tensor | None = None,
        occupancy2d: torch.Tensor | None = None,
        instance2d: torch.Tensor | None = None,
        instance_class: torch.Tensor | None = None,
        room_mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Lift one batch.

        Args:
            depth: (B, 1, h, w) or (B, h, w) float32 predicted depth, metres (detached here).
            intrinsic: (B, 3, 3) or (3, 3) float K at the lifting resolution (h, w).
            semantic2d: (B, C, h, w) float logits; required by occupancy/surface modes and
                by the instance mode with ``lift_semantics``.
            occupancy2d: (B, M, h, w) float multi-plane occupancy logits; occupancy mode.
            instance2d: (B, h, w) int64 2D instance ids (0 = none); instance mode.
            instance_class: (B, N + 1) int64 category of id i at index i; needed by
                ``assignment="category"``.
            room_mask: optional (B, h, w) bool; pixels outside it lift nothing (Matterport).
            generator: random source of ``assignment="random"``.

        Returns:
            Dict per the design contract: ``semantic`` (B, C, G, G, G), ``occupancy``
            (B, 1, G, G, G), ``depth_code`` (B, 2, G, G, G) sign and |z - d| in metres,
            ``instance`` (B, K + 1, G, G, G) one-hot and ``instance_channel`` (B, N + 1) int64
            channel of each instance id (0 = dropped or absent), ``mask`` (B, G, G, G) bool,
            ``band`` (B, G, G, G) bool: the lifted voxels within ``surface_band`` of the
            predicted depth (the visible band; equal to ``mask`` in the surface and instance
            modes), where the 3D model's semantic prior may read the lifted semantics;
            ``frustum`` (B, G, G, G) bool, the voxels that see a pixel.
        """
        depth = check_depth(depth)
        b, h, w = depth.shape
        intrinsic = check_intrinsic(intrinsic, b)
        maps = self._pixel_maps(b, h, w, semantic2d, occupancy2d, instance2d, instance_class,
                                generator)
        flat_depth = depth.detach().reshape(b, h * w).float()
        lifted = self._select(flat_depth, intrinsic, h, w, maps.get("semantic_index"), room_mask)
        out = self._scatter(flat_depth, lifted, maps, b)
        out["frustum"] = self._frustum(intrinsic, h, w, flat_depth.device)
        return out

    def _frustum(self, intrinsic: torch.Tensor, h: int, w: int,
                 device: torch.device) -> torch.Tensor:
        """(B, G, G, G) bool: the voxels that see a pixel (the sparse network's padding bound)."""
        g = self.grid_kwargs["grid_size"]
        frustum = torch.zeros(len(intrinsic), g**3, dtype=torch.bool, device=device)
        for f, k in enumerate(intrinsic):
            frustum[f, self._projection(k, w, h, device)[1].voxel] = True
        return frustum.view(-1, g, g, g)

    def _pixel_maps(self, b, h, w, semantic2d, occupancy2d, instance2d, instance_class,
                    generator) -> dict[str, torch.Tensor]:
        """Per-pixel sources, flattened to (B, ..., h * w)."""
        maps: dict[str, torch.Tensor] = {}
        if self.lift_semantics:
            check_map("semantic2d", semantic2d, b, h, w)
            maps["semantic"] = semantic2d.softmax(1).reshape(b, -1, h * w)
            maps["semantic_index"] = semantic2d.detach().argmax(1)
        if self.mode == "occupancy":
            check_map("occupancy2d", occupancy2d, b, h, w, self.grid_kwargs["num_planes"])
            maps["occupancy"] = occupancy2d.sigmoid().reshape(b, -1)
        if self.mode == "instance":
            if instance2d is None or instance2d.shape != (b, h, w):
                shape = None if instance2d is None else tuple(instance2d.shape)
                raise ValueError(f"instance2d must be ({b}, {h}, {w}) int64, got {shape}")
            channel = assign_instance_channels(
                instance2d, instance_class, num_channels=self.num_channels,
                assignment=self.assignment, generator=generator)
            maps["instance_channel"] = channel
            maps["channel"] = channel.gather(1, instance2d.reshape(b, h * w))
        return maps

    def _select(self, flat_depth, intrinsic, h, w, semantic_index, room_mask) -> list[dict]:
        """Per frame: voxel, pixel, plane and depth of every lifted voxel, (S_f,) tensors."""
        b = flat_depth.shape[0]
        near = bound = None
        if self.mode == "occupancy":
            near, bound = self.plane_limits(flat_depth.view(b, h, w), semantic_index)
        if room_mask is not None and room_mask.shape != (b, h, w):
            raise ValueError(f"room_mask has shape {tuple(room_mask.shape)}, expected "
                             f"({b}, {h}, {w})")
        keys = [tuple(round(float(v), 4) for v in k[[0, 1, 0, 1], [0, 1, 2, 2]]) for k in intrinsic]
        per_frame: list[dict[str, torch.Tensor]] = [{} for _ in range(b)]
        for key in dict.fromkeys(keys):
            frames = [i for i, k in enumerate(keys) if k == key]
            proj = self._projection(intrinsic[frames[0]], w, h, flat_depth.device)[1]

            if self.mode == "occupancy":
                inside = proj.plane > _at(near, frames, proj)
                if bound is not None:
                    inside &= proj.plane < _at(bound, frames, proj)
            else:
                band = self.surface_band * self.grid_kwargs["voxel_size"]
                inside = (proj.depth - _at(flat_depth, frames, proj)).abs() <= band
            if room_mask is not None:
                inside &= _at(room_mask.reshape(b, h * w), frames, proj)
            local, n = inside.nonzero(as_tuple=True)  # sorted by frame
            counts = torch.bincount(local, minlength=len(frames)).tolist()
            for f, chosen in zip(frames, n.split(counts)):
                per_frame[f] = {"voxel": proj.voxel[chosen], "pixel": proj.pixel[chosen],
                                "plane": proj.plane[chosen], "depth": proj.depth[chosen]}
        return per_frame

    def plane_limits(self, depth: torch.Tensor, semantic_index: torch.Tensor | None
                     ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Occupancy mode: a voxel of plane p seen by pixel i is lifted iff near[i] < p < far[i].

        Args:
            depth: (B, h, w) float32 predicted depth, metres.
            semantic_index: (B, h, w) int64 predicted categories (read by ``far_bound="room"``).

        Returns:
            ``near`` = plane(d) - front_margin and ``far`` = plane(d_room) + back_margin, both
            (B, h * w) int64; ``far`` is None with ``far_bound="frustum"``.
        """
        b, h, w = depth.shape
        near = self._plane(depth.reshape(b, h * w)) - self.front_margin
        if self.far_bound != "room":
            return near, None
        room = room_layout_depth(depth.clamp(max=self._plane_depth), semantic_index,
                                 layout_classes=self.layout_classes)
        return near, self._plane(room.reshape(b, h * w)) + self.back_margin

    def _band(self, depth: torch.Tensor, predicted: torch.Tensor) -> torch.Tensor:
        """(S,) bool: lifted voxels within the surface band of the predicted depth (metres)."""
        if self.mode != "occupancy":
            return torch.ones_like(depth, dtype=torch.bool)  # the band is the lifted region
        return (depth - predicted).abs() <= self.surface_band * self.grid_kwargs["voxel_size"]

    @property
    def _plane_depth(self) -> float:
        return self.grid_kwargs["plane_depth"]

    def _plane(self, depth: torch.Tensor) -> torch.Tensor:
        m = self.grid_kwargs["num_planes"]
        return torch.floor(depth * (m / self._plane_depth)).long().clamp_(0, m - 1)

    def _scatter(self, flat_depth, lifted, maps, b) -> dict[str, torch.Tensor]:
        """Dense volumes. One vectorised gather + index_copy_ per frame and output: measured
        about 2x faster than a batched advanced-index put over (frame, voxel) pairs."""
        g = self.grid_kwargs["grid_size"]
        hw, device = flat_depth.shape[1], flat_depth.device
        new = {"depth_code": torch.zeros(b, 2, g**3, device=device),
               "mask": torch.zeros(b, g**3, dtype=torch.bool, device=device),
               "band": torch.zeros(b, g**3, dtype=torch.bool, device=device)}
        if "semantic" in maps:
            new["semantic"] = flat_depth.new_zeros(b, maps["semantic"].shape[1], g**3,
                                                   dtype=maps["semantic"].dtype)
        if "occupancy" in maps:
            new["occupancy"] = flat_depth.new_zeros(b, 1, g**3, dtype=maps["occupancy"].dtype)
        if "channel" in maps:
            new["instance"] = torch.zeros(b, self.num_channels + 1, g**3, device=device)
        step = self._plane_depth / self.grid_kwargs["num_planes"]
        for f, sel in enumerate(lifted):
            voxel, pixel = sel["voxel"], sel["pixel"]
            if "semantic" in maps:
                new["semantic"][f].index_copy_(1, voxel, maps["semantic"][f].index_select(1, pixel))
            if "occupancy" in maps:
                occupancy = maps["occupancy"][f].index_select(0, sel["plane"] * hw + pixel)
                new["occupancy"][f, 0].index_copy_(0, voxel, occupancy)
            predicted = flat_depth[f].index_select(0, pixel)
            if self.plane_depth_code:
                offset = (sel["plane"] - self._plane(predicted)).float() * step
            else:
                offset = sel["depth"] - predicted
            new["depth_code"][f].index_copy_(1, voxel, torch.stack((offset.sign(), offset.abs())))
            if "channel" in maps:
                channel = maps["channel"][f].index_select(0, pixel)
                new["instance"][f].view(-1).index_fill_(0, channel * g**3 + voxel, 1.0)
            new["mask"][f].index_fill_(0, voxel, True)
            new["band"][f].index_fill_(0, voxel[self._band(sel["depth"], predicted)], True)
        out = {key: value.view(b, -1, g, g, g) for key, value in new.items()}
        out["mask"], out["band"] = out["mask"][:, 0], out["band"][:, 0]
        if "channel" in maps:
            out["instance_channel"] = maps["instance_channel"]
        return out


def _at(per_pixel: torch.Tensor, frames: list[int], proj: VoxelProjection) -> torch.Tensor:
    """(B, h * w) per-pixel values -> (len(frames), N) values at the projected voxels."""
    return per_pixel[frames].index_select(1, proj.pixel)

"""``ablations.geometry2d``: the surface shares it counts, on hand-made volumes."""

import torch

from ablations.geometry2d import _lifted_shares


def _lifting(mask: torch.Tensor, occupancy: torch.Tensor | None):
    def lift(**_):
        out = {"mask": mask}
        if occupancy is not None:
            out["occupancy"] = occupancy[:, None]
        return out

    return lift


def test_lifted_shares_count_surface_in_region_and_occupied_part():
    g = 4
    geometry = torch.full((1, g, g, g), 3.0)
    geometry[0, :, :, 1] = 0.5  # a surface plane of 16 voxels
    frustum = torch.ones(1, g, g, g, dtype=torch.bool)
    frustum[0, 0] = False  # 4 surface voxels outside the frustum do not count
    batch = {"geometry": geometry, "frustum_mask": frustum, "intrinsic": None}
    outputs = {"depth": None, "semantic2d": None, "occupancy2d": None}
    mask = torch.zeros(1, g, g, g, dtype=torch.bool)
    mask[0, :2] = True  # rows 0-1: 4 counted surface voxels (row 1), row 0 is outside
    mask[0, 3, :, 1] = True  # 4 more
    occupancy = torch.zeros(1, g, g, g)
    occupancy[0, 1, :2, 1] = 0.9  # 2 of them read occupied
    occupancy[0, 2, :, 1] = 0.9  # occupied but outside the region: not counted
    bu = _lifted_shares(_lifting(mask, None), outputs, batch, "")
    assert bu == {"region": 8}
    buol = _lifted_shares(_lifting(mask, occupancy), outputs, batch, "gt_")
    assert buol == {"gt_region": 8, "gt_occupied": 2}

"""The depth-error breakdown: sums against a naive loop, a per-frame scale known by
construction, and the command line on a tiny trained 2D model."""

from __future__ import annotations

import json
import math
import statistics

import torch
from test_pipeline import TINY, data_root, tiny_config  # noqa: F401 - data_root: a fixture

from buol.classes import NUM_LOGITS
from buol.diagnostics.depth2d import BINS, DepthBreakdown, _log_fit, camera_height, main
from buol.pipeline import run


def _batch(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    gt = 6.5 * torch.rand(3, 5, 4, generator=gen)
    gt[torch.rand(3, 5, 4, generator=gen) < 0.2] = 0.0  # no depth
    pred = gt + torch.randn(3, 5, 4, generator=gen)
    return pred.clamp_min(0.1), gt, torch.randint(0, NUM_LOGITS, (3, 5, 4), generator=gen)


def test_sums_match_a_naive_loop():
    acc = DepthBreakdown()
    batches = [_batch(0), _batch(1)]
    for batch in batches:
        acc.update(*batch)
    category = torch.zeros(4, NUM_LOGITS, dtype=torch.float64)
    depth_bin = torch.zeros(4, BINS, dtype=torch.float64)
    for pred, gt, semantic in batches:
        ratios = [  # naive per-frame median of gt / pred over the valid pixels
            statistics.median_low([float(g / p) for p, g in zip(pf.flatten(), gf.flatten()) if g])
            for pf, gf in zip(pred, gt)
        ]
        for idx in torch.cartesian_prod(*(torch.arange(n) for n in gt.shape)).tolist():
            d, g, c = float(pred[tuple(idx)]), float(gt[tuple(idx)]), int(semantic[tuple(idx)])
            if g <= 0:
                continue
            scaled = abs(d * ratios[idx[0]] - g)
            for table, i in ((category, c), (depth_bin, min(int(g), BINS - 1))):
                table[:, i] += torch.tensor([abs(d - g), d - g, 1.0, scaled], dtype=torch.float64)
    for got, want in ((acc.category, category), (acc.depth_bin, depth_bin)):
        torch.testing.assert_close(got[:3], want[:3])
        # The scaled prediction is computed in float32 there, in float64 here.
        torch.testing.assert_close(got[3], want[3], rtol=1e-5, atol=1e-5)
    assert depth_bin[2, BINS - 1] > 0 and len(acc.frame_errors) == 6
    summary = acc.summary()
    assert abs(sum(r["error_share_pct"] for r in summary["categories"]) - 100) < 1e-6
    assert abs(sum(r["pixels_pct"] for r in summary["depth_bins"]) - 100) < 1e-6


def test_one_wrong_scale_per_frame_is_recovered():
    _, gt, semantic = _batch(2)
    scale = torch.tensor([1.25, 0.8, 1.0]).view(3, 1, 1)
    acc = DepthBreakdown()
    acc.update(gt * scale, gt, semantic)
    summary = acc.summary()
    assert summary["abs_m"] > 0.1
    assert summary["median_scaled_abs_m"] < 1e-6  # the whole error is the frames' scales
    assert max(r["scaled_abs_m"] for r in summary["categories"]) < 1e-6  # in every category
    torch.testing.assert_close(torch.tensor(acc.frame_ratios), 1 / scale.flatten())
    assert summary["ratio_p05_p95"][0] < 1 < summary["ratio_p05_p95"][1]
    assert all(r["signed_m"] != 0 for r in summary["depth_bins"])


def test_camera_height_of_a_floor_plane():
    """Depth of the plane y = 1.37 m below the camera (camera y down), pitched by 0 degrees."""
    h, w, height = 30, 40, 1.37
    k = torch.tensor([[35.0, 0.0, 20.0], [0.0, 35.0, 15.0], [0.0, 0.0, 1.0]])
    rows = torch.arange(h, dtype=torch.float64).view(h, 1).expand(h, w)
    below = rows + 0.5 - 15.0  # > 0: the ray goes down
    depth = torch.where(below > 0.5, height * 35.0 / below.clamp_min(0.5), 0.0).float()
    floor = depth > 0
    assert abs(camera_height(depth, floor, k) - height) < 1e-4
    assert math.isnan(camera_height(depth, torch.zeros_like(floor), k))  # no floor seen


def test_log_fit_finds_a_power_law_and_skips_missing_frames():
    x = [1.0, 1.5, 2.0, 3.0, float("nan")]
    ratios = [(v / 2.0) ** 0.6 if v == v else 5.0 for v in x]
    fit = _log_fit(x, ratios)
    assert fit["frames"] == 4 and abs(fit["slope"] - 0.6) < 1e-9 and abs(fit["corr"] - 1) < 1e-9
    assert fit["log_ratio_std_after"] < 1e-9 < fit["log_ratio_std"]


def test_no_valid_pixel_is_skipped():
    acc = DepthBreakdown()
    acc.update(torch.ones(2, 3, 3), torch.zeros(2, 3, 3), torch.zeros(2, 3, 3, dtype=torch.long))
    assert acc.category.sum() == 0 and not acc.frame_errors


def test_command_line_on_a_tiny_model(tmp_path, data_root, capsys):  # noqa: F811
    run(tiny_config(tmp_path, data_root, "stage=2d", "cache_2d=false",
                    "trainer.limit_train_batches=1", "trainer.limit_val_batches=1",
                    "budget.stage2d.max_epochs=1"))  # fmt: skip
    out = tmp_path / "depth.json"
    overrides = [o for o in TINY if o.startswith("data.")]
    result = main([str(tmp_path / "run" / "model2d.ckpt"), *overrides, f"data.root={data_root}",
                   f"data.synthetic.default_root={data_root}", "--output", str(out)])  # fmt: skip
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["model"]["frames"] == 2  # the tiny val split
    assert "| mean over pixels |" in capsys.readouterr().out
    assert result["mean_depth_map"]["abs_m"] > 0
    assert result["model"]["scale_vs_camera_height"]["frames"] <= 2

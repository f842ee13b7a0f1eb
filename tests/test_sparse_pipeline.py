"""Every variant trains and tests end to end on the sparse 3D backend (tiny data, fast_dev_run)."""

from __future__ import annotations

import json

from prq_checks import assert_consistent_metrics, predicted_segments
from test_ablations import run_tiny_sweep

ROWS = ("td_pd_random", "td_pd_category", "bu", "bu_3d", "buol")


def test_every_variant_runs_on_the_sparse_backend(tmp_path, lifting_2d):
    """Every row's 3D stage starts from conftest's ``lifting_2d`` (no 2D stage runs), so BUOL's
    sparse forward gets lifted voxels and must predict segments."""
    sweep = run_tiny_sweep(tmp_path, list(ROWS), lifting_2d, "model.stage3d.model.backend=sparse")
    metrics = sorted(sweep.glob("*/test_metrics.json"))
    assert len(metrics) == len(ROWS)
    for path in metrics:
        values = json.loads(path.read_text())
        assert_consistent_metrics(values)
        if path.parent.name.split("_", 1)[1] == "buol_seed0":
            assert predicted_segments(values) > 0, path
    assert sum(p.parent.name.endswith("_buol_seed0") for p in metrics) == 1
    configs = [p.read_text() for p in sweep.glob("*/.hydra/config.yaml")]
    assert len(configs) == len(ROWS) and all("backend: sparse" in c for c in configs)

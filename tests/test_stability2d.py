"""ablations.stability2d: per-epoch 2D val metrics read from run folders, and the targets."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from ablations import stability2d

THINGS = ("chair", "lamp")


def _run(folder: Path, seed: int, precision: str, epochs: dict[int, tuple[float, float]],
         lamp: float = 10.0) -> Path:  # fmt: skip
    """A fake 2D run folder: config tree and a Lightning CSV log (train rows between vals)."""
    (folder / "csv_2d" / "version_0").mkdir(parents=True)
    (folder / ".hydra").mkdir(parents=True)
    # the data's own seed comes first in both files, as in a real run
    (folder / ".hydra" / "config.yaml").write_text(f"data:\n  seed: 0\nseed: {seed}\n")
    (folder / "config_tree.log").write_text(
        f"CONFIG\n│   seed: 0\n│   trainer:\n│       precision: {precision}\n"
    )
    keys = ["epoch", "step", "train/loss", "val/miou_th", "val/depth_abs_m", "val/iou/chair",
            "val/iou/lamp"]  # fmt: skip
    with (folder / "csv_2d" / "version_0" / "metrics.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, keys)
        writer.writeheader()
        for epoch, (miou, depth) in epochs.items():
            writer.writerow({"epoch": epoch - 1, "step": 10 * epoch, "train/loss": 1.0})
            writer.writerow({"epoch": epoch - 1, "step": 10 * epoch, "val/miou_th": miou,
                             "val/depth_abs_m": depth, "val/iou/chair": 50.0,
                             "val/iou/lamp": lamp})  # fmt: skip
    return folder


def test_reads_every_validated_epoch_with_its_number(tmp_path):
    _run(tmp_path / "a", 3, "32-true", {2: (40.0, 0.8), 4: (70.0, 0.6)}, lamp=0.0)
    run = stability2d.read_run(tmp_path / "a", THINGS)
    assert (run.seed, run.precision, run.epochs) == (3, "32-true", (2, 4))
    assert run.thing_miou == (40.0, 70.0) and run.depth_error == (0.8, 0.6)
    assert run.zero_things == ("lamp",)


def test_table_checks_the_lowest_value_and_the_spread_per_precision(tmp_path):
    _run(tmp_path / "s0", 0, "32-true", {1: (50.0, 0.9), 2: (80.0, 0.5)})
    _run(tmp_path / "s1", 1, "32-true", {1: (40.0, 0.9), 2: (76.0, 0.5)})
    _run(tmp_path / "b0", 0, "bf16-mixed", {1: (40.0, 0.9), 2: (79.0, 0.5)})
    _run(tmp_path / "b1", 1, "bf16-mixed", {1: (40.0, 0.9), 2: (70.0, 0.5)})
    runs = stability2d.find_runs([tmp_path], THINGS)
    assert [(r.precision, r.seed) for r in runs] == [
        ("32-true", 0),
        ("32-true", 1),
        ("bf16-mixed", 0),
        ("bf16-mixed", 1),
    ]
    text = stability2d.table(runs, target=75.0, spread=5.0)
    assert "| 32-true | 1 | 40.0 | 76.0 | 0.900 | 0.500 | none |" in text
    assert "32-true, 2 run(s), seeds 0, 1: final thing mIoU 76.0-80.0 %, spread 4.0" in text
    lines = {line.split(",")[0]: line for line in text.splitlines() if line.startswith("- ")}
    assert lines["- 32-true"].endswith(": met")
    assert lines["- bf16-mixed"].endswith("not met")  # 70 < 75 and a spread of 9
    assert stability2d.table(runs[:2], target=77.0).splitlines()[-1].endswith("not met")


def test_a_folder_without_validation_is_an_error_naming_the_file(tmp_path):
    folder = _run(tmp_path / "x", 0, "32-true", {})
    with pytest.raises(ValueError, match="metrics.csv: no validation row"):
        stability2d.read_run(folder, THINGS)


def test_train_runs_the_ablation_2d_stage_per_seed_and_precision(tmp_path, monkeypatch):
    seen = {}

    def fake_pool(tasks, sweep, *, jobs, threads):
        seen.update(tasks=tasks, jobs=jobs)
        return []

    monkeypatch.setattr(stability2d, "ROOT", tmp_path / "repo")
    monkeypatch.setattr("ablations.pool.run_pool", fake_pool)
    monkeypatch.setenv("BUOL_ROOT", str(tmp_path / "root"))  # where every run writes
    sweep = stability2d.train(["0", "1"], ["32-true", "bf16-mixed"], 2, ["data.batch_size=4"])
    assert sweep.parent == tmp_path / "root" / "outputs" / "stability2d" and sweep.is_dir()
    names = [t.name for t in seen["tasks"]]
    assert names == ["2d_seed0_32-true", "2d_seed1_32-true", "2d_seed0_bf16-mixed",
                     "2d_seed1_bf16-mixed"]  # fmt: skip
    first = seen["tasks"][0].overrides
    assert {"+sweep=ablation", "stage=2d", "cache_2d=false", "data.batch_size=4", "seed=0",
            "trainer.precision=32-true"} <= set(first)  # fmt: skip
    assert all(t.done_file == "model2d.ckpt" for t in seen["tasks"]) and seen["jobs"] == 2
    monkeypatch.delenv("BUOL_ROOT")  # without it: the repository's outputs/
    assert stability2d.train(["0"], ["32-true"], 1, []).parent.parent.parent == tmp_path / "repo"


def test_runs_still_in_their_first_epoch_are_left_out(tmp_path, capsys):
    _run(tmp_path / "done", 0, "32-true", {1: (40.0, 0.8)})
    (tmp_path / "started" / "csv_2d" / "version_0").mkdir(parents=True)  # no metrics.csv yet
    _run(tmp_path / "training", 1, "32-true", {})  # header and no validation row
    runs = stability2d.find_runs([tmp_path], THINGS)
    assert [r.folder.name for r in runs] == ["done"]
    err = capsys.readouterr().err
    assert "started" in err and "training" in err

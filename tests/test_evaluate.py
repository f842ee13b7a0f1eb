"""``python -m buol.evaluate``: GT per protocol, prediction files, missing frames, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from buol.data.readers import RawFrame, write_frame
from buol.evaluate import evaluate, main
from buol.geometry import FRONT3D_INTRINSICS

G, W, H = 32, 64, 48
CHAIR, TABLE, WALL, FLOOR = 3, 5, 10, 11


def tiny_frame(name: str, *, floor_in_2d: bool) -> RawFrame:
    """A wall, a floor, a chair (id 5, 100 px) and a table (id 9, 4 px: Dahnert drops it)."""
    sem3, ins3 = np.zeros((G, G, G), np.int64), np.zeros((G, G, G), np.int64)
    # inside the projected frustum of this camera at 32^3 (BUOL ANDs it with the mask file)
    sem3[8:24, 10:22, 24] = WALL
    sem3[10:22, 10, 12:24] = FLOOR
    sem3[12:16, 11:15, 16:20], ins3[12:16, 11:15, 16:20] = CHAIR, 5
    sem3[17:20, 11:14, 16:20], ins3[17:20, 11:14, 16:20] = TABLE, 9
    sem2, ins2 = np.full((H, W), WALL, np.int64), np.zeros((H, W), np.int64)
    if floor_in_2d:
        sem2[40:] = FLOOR
    sem2[10:20, 10:20], ins2[10:20, 10:20] = CHAIR, 5
    sem2[30:32, 30:32], ins2[30:32, 30:32] = TABLE, 9
    return RawFrame(
        rgb=np.zeros((H, W, 3), np.uint8), depth=np.ones((H, W), np.float32),
        semantic2d=sem2, instance2d=ins2, geometry=np.where(sem3 > 0, 0.5, 3.0).astype(np.float32),
        semantic3d=sem3, instance3d=ins3, weighting=np.ones((G, G, G), np.float32),
        intrinsics=FRONT3D_INTRINSICS.rescale(W, H), frustum_mask=None, frame=name,
    )  # fmt: skip


@pytest.fixture()
def tiny(tmp_path):
    """Data root with two val frames and the prediction of the first one (= its raw GT)."""
    root, predictions = tmp_path / "data", tmp_path / "predictions"
    frames = [tiny_frame("s0/0000", floor_in_2d=True), tiny_frame("s0/0001", floor_in_2d=False)]
    for frame in frames:
        write_frame(root, frame)
    np.savez(root / "frustum_mask.npz", mask=np.ones((G, G, G), bool))
    (root / "val_list.txt").write_text("s0/0000\ns0/0001\n")
    (predictions / "s0").mkdir(parents=True)
    first = frames[0]
    np.savez(predictions / "s0/0000.npz", semantic=first.semantic3d, instance=first.instance3d,
             geometry=first.geometry)  # fmt: skip
    return root, predictions


def test_buol_protocol_skips_missing_frames_and_scores_the_rest(tiny):
    metrics, scored = evaluate(*tiny[:1], "val", tiny[1], protocol="buol", missing="skip")
    assert scored == 1 and metrics["prq"] == 100.0 and metrics["tp/table"] == 1


def test_missing_frames_scored_empty_use_each_protocols_gt(tiny):
    buol, _ = evaluate(tiny[0], "val", tiny[1], protocol="buol", missing="empty")
    # frame 2: chair, table, wall missed; its floor is not visible in 2D, so no BUOL GT floor.
    assert (buol["fn/chair"], buol["fn/table"], buol["fn/wall"], buol["fn/floor"]) == (1, 1, 1, 0)
    dahnert, scored = evaluate(tiny[0], "val", tiny[1], protocol="dahnert", missing="empty")
    # the 4-pixel table is no GT instance (<= 200 px at 320 x 240), so the predicted one is an FP
    # of a class without GT; wall and floor always exist, the empty prediction's ones too.
    assert scored == 2 and dahnert["fp/table"] == 1 and "prq/table" not in dahnert
    assert (dahnert["fn/floor"], dahnert["fp/floor"], dahnert["fn/wall"]) == (1, 1, 1)
    assert dahnert["prq/chair"] == pytest.approx(100 / 1.5)


def test_missing_prediction_file_is_an_error_naming_it(tiny):
    with pytest.raises(FileNotFoundError, match="s0/0001.npz"):
        evaluate(tiny[0], "val", tiny[1])


def test_cli_prints_the_table_and_writes_json(tiny, capsys, tmp_path):
    out = tmp_path / "prq.json"
    argv = ["--data-root", str(tiny[0]), "--predictions", str(tiny[1]), "--missing", "skip",
            "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "buol protocol, front3d, split val, 1 frames" in printed and "| PRQ |" in printed
    assert "| chair | 100.00 | 100.00 | 100.00 |" in printed
    assert json.loads(out.read_text())["metrics"]["prq"] == 100.0


def test_bad_prediction_file_names_file_and_key(tiny, capsys):
    root, predictions = tiny
    np.savez(predictions / "s0/0001.npz", semantic=np.zeros((G, G, G), np.float32),
             instance=np.zeros((G, G, G), np.int64))  # fmt: skip
    argv = ["--data-root", str(root), "--predictions", str(predictions)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "s0/0001.npz" in err and "'semantic'" in err
    np.savez(predictions / "s0/0001.npz", semantic=np.full((G, G, G), 13),
             instance=np.zeros((G, G, G), np.int64))  # fmt: skip
    assert main(argv) == 1
    assert "frame s0/0001" in capsys.readouterr().err


def test_reference_sample_dahnert_drops_the_136_pixel_table(reference_data, tmp_path):
    root, predictions = tmp_path / "data", tmp_path / "predictions"
    root.mkdir()
    (root / "scene").symlink_to(reference_data / "front3d-sample")
    (root / "frustum_mask.npz").symlink_to(reference_data / "frustum_mask.npz")
    (root / "val_list.txt").write_text("scene/0007\n")
    sample = reference_data / "front3d-sample"
    seg = np.load(sample / "segmentation_0007.mapped.npz")["data"]
    (predictions / "scene").mkdir(parents=True)
    np.savez_compressed(predictions / "scene/0007.npz", semantic=seg[0], instance=seg[1],
             geometry=np.load(sample / "geometry_0007.npz")["data"])  # fmt: skip
    buol, _ = evaluate(root, "val", predictions, protocol="buol")
    assert buol["prq"] == 100.0 and buol["tp/table"] == 2
    dahnert, _ = evaluate(root, "val", predictions, protocol="dahnert")
    assert dahnert["tp/table"] == 1 and dahnert["fp/table"] == 1
    assert dahnert["prq"] == pytest.approx((4 * 100 + 100 / 1.5) / 5)

"""The released-weights reader (``buol.official``): strict refusals, the round trip, the layout.

The released files are not downloaded here: every test writes random weights in the official
layout (``to_official``) and reads them back, as ``python -m buol.official convert`` would.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from buol.models.model2d import PAPER_KWARGS, Model2D
from buol.official.__main__ import main as official_main
from buol.official.reader import (
    OfficialWeightsError,
    is_released,
    read_released,
    to_buol,
    to_official,
)
from buol.official.table2d import SOBEL_KEY, table2d
from buol.safe_load import UnsafeCheckpoint

STATISTICS = ("running_mean", "running_var", "num_batches_tracked")


def randomise(module: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Random weights and BatchNorm statistics (a fresh model has ones and zeros there, which
    would hide a swapped weight / bias or mean / variance)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in module.state_dict().items():
            if t.is_floating_point() and t.dim() == 1:  # conv weights are random already
                noise = torch.rand(t.shape, generator=gen) * 0.5
                positive = name.endswith(("weight", "running_var"))
                t.copy_(noise + 0.75 if positive else noise - 0.25)
    return module


@pytest.fixture(scope="module")
def paper2d() -> dict[str, torch.Tensor]:
    """The paper-scale 2D network's random state under ``model2d.`` (as in ``Stage3D``)."""
    torch.manual_seed(0)
    model = randomise(Model2D(**PAPER_KWARGS, channels_last=False))
    return {f"model2d.{k}": v for k, v in model.state_dict().items()}


def released_file(tmp_path: Path, state: dict, wrap: bool = False, **change) -> Path:
    """``state`` in the released layout (2D half), optionally wrapped and changed, on disk."""
    released = to_official(state, table2d())
    for key, value in change.items():
        key = key.replace("__", ".")
        if value is None:
            del released[key]
        else:
            released[key] = value
    path = tmp_path / "front3d.pth"
    torch.save({"start_iter": 7, "state_dict": released, "optimizer": {}} if wrap else released,
               path)  # fmt: skip
    return path


def test_paper_2d_round_trip_is_exact_and_equals_the_outputs(paper2d, tmp_path):
    """random weights -> official layout (plain and wrapped) -> buol: every tensor equal, and
    the 2D heads of the converted model equal the original's; a swap of two same-shaped
    released tensors (the control) changes them."""
    for wrap in (False, True):
        released = read_released(released_file(tmp_path, paper2d, wrap=wrap))
        assert len(released) == 715 and torch.equal(released[SOBEL_KEY][0, 0, 1], torch.tensor(
            [2.0, 0.0, -2.0]))  # fmt: skip
        back = to_buol(released, paper2d, table2d(), "test")
        assert back.keys() == paper2d.keys()
        assert all(torch.equal(back[k], v) and back[k].dtype == v.dtype for k, v in paper2d.items())
    image = torch.rand(1, 3, 240, 320, generator=torch.Generator().manual_seed(1))
    strip = len("model2d.")

    def outputs(state: dict) -> dict:
        model = Model2D(**PAPER_KWARGS, channels_last=False)
        model.load_state_dict({k[strip:]: v for k, v in state.items()})
        with torch.no_grad():
            return model.eval()(image)

    reference, converted = outputs(paper2d), outputs(back)
    for key, value in reference.items():
        assert torch.equal(converted[key], value), key
    swapped = dict(released)
    a, b = "bb2d.layer1.0.bn1.weight", "bb2d.layer1.0.bn2.weight"  # same shape (64,)
    swapped[a], swapped[b] = released[b], released[a]
    wrong = outputs(to_buol(swapped, paper2d, table2d(), "test"))
    assert not torch.allclose(wrong["depth"], reference["depth"])


def one_line(err: pytest.ExceptionInfo) -> str:
    text = str(err.value)
    assert "\n" not in text and "Traceback" not in text
    return text


@pytest.mark.parametrize(
    "change,words",
    [
        ({"bu2d__semantic__aspp__project__0__weight": None},
         ["missing key 'bu2d.semantic.aspp.project.0.weight'"]),
        ({"bu2d__extra__weight": torch.zeros(3, 4)},
         ["unexpected key 'bu2d.extra.weight' (3, 4)"]),
        ({"depth__C__1__conv2__weight": torch.zeros(2, 128, 3, 3)},
         ["key 'depth.C.1.conv2.weight' has shape (2, 128, 3, 3)", "(1, 128, 5, 5)",
          "model2d.depth.heads.depth.2.weight"]),
        ({SOBEL_KEY.replace(".", "__"): torch.zeros(2, 1, 3, 3)}, ["Sobel kernel", SOBEL_KEY]),
    ],
)  # fmt: skip
def test_a_missing_unexpected_or_misshaped_key_is_one_line_naming_it(
    paper2d, tmp_path, change, words
):
    path = released_file(tmp_path, paper2d, **change)
    with pytest.raises(OfficialWeightsError) as err:
        to_buol(read_released(path), paper2d, table2d(), f"SRC={path}")
    text = one_line(err)
    assert str(path) in text and all(w in text for w in words), text


def test_a_row_naming_a_buol_key_the_model_lacks_and_an_unfilled_buol_key_are_refused(paper2d):
    released = to_official(paper2d, table2d())
    target = dict(paper2d, **{"model2d.extra.weight": torch.zeros(1)})
    with pytest.raises(OfficialWeightsError, match=r"'model2d.extra.weight' \(1\) is filled by"):
        to_buol(released, target, table2d(), "x")
    del target["model2d.extra.weight"], target["model2d.backbone.stem.0.weight"]
    with pytest.raises(OfficialWeightsError, match="'model2d.backbone.stem.0.weight', which"):
        to_buol(released, target, table2d(), "x")


class _Payload:
    """Unpickling it would create a file: the proof that code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_pickle_with_code_is_refused_by_name_and_nothing_runs(paper2d, tmp_path):
    marker = tmp_path / "ran"
    released = to_official(paper2d, table2d())
    path = tmp_path / "front3d.pth"
    torch.save({"start_iter": 1, "state_dict": released, "extra": _Payload(marker)}, path)
    with pytest.raises(UnsafeCheckpoint) as err:
        read_released(path, option="SRC")
    assert "pathlib" in one_line(err) and str(path) in str(err.value)
    assert not marker.exists()
    assert official_main(["convert", str(path), "--dataset", "front3d",
                          "--out", str(tmp_path / "out.ckpt")]) == 2  # fmt: skip
    assert not marker.exists() and not (tmp_path / "out.ckpt").exists()


def test_released_files_are_told_apart_from_buol_checkpoints(paper2d):
    released = to_official(paper2d, table2d())
    assert is_released(released) and is_released({"start_iter": 0, "state_dict": released})
    assert not is_released({"buol_stage": "3d", "state_dict": {}, **released})
    assert not is_released({"state_dict": {}}) and not is_released([released])


def test_the_cli_names_a_non_released_file_in_one_line(tmp_path, capsys):
    path = tmp_path / "model.pth"
    torch.save({"weight": torch.zeros(1)}, path)
    assert official_main(["convert", str(path), "--dataset", "front3d",
                          "--out", str(tmp_path / "o.ckpt")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "is not a released BUOL file" in err and str(path) in err


@pytest.mark.parametrize("dataset", ["front3d", "matterport"])
def test_the_layout_at_paper_scale_is_975_entries_and_121760967_parameters(dataset):
    """The paper-scale Stage3D of experiment=<dataset>_paper exported in the released layout:
    the official state dict's 975 entries and 121,760,967 parameters (statistics aside), and
    read back strictly to the same tensors."""
    from buol.official.build import build_stage3d, compose_experiment
    from buol.official.reader import official_table

    state = build_stage3d(compose_experiment(dataset)).state_dict()
    released = to_official(state, official_table())
    assert len(released) == 975
    total = sum(v.numel() for k, v in released.items() if not k.endswith(STATISTICS))
    assert total == 121_760_967
    assert math.prod(released["bb2d.conv1.weight"].shape) == 64 * 3 * 7 * 7
    back = to_buol(released, state, official_table(), "x")
    assert all(torch.equal(back[k], v) for k, v in state.items())


@pytest.mark.parametrize(("dataset", "surface"), [("front3d", 1.5), ("matterport", 2.0)])
def test_released_weights_select_the_official_post_processing(dataset, surface):
    """experiment=<dataset>_paper with a released file: the official 2D centres (threshold
    0.1, NMS 7, top-k 200, stuff 64 px), geometry truncated at 3.0 where the occupancy logit
    is <= 0, the dataset's surface threshold, 100-voxel segments and the radius-3 fill."""
    import inspect

    from buol.models.grouping2d import panoptic2d
    from buol.models.grouping3d import extract_surface, scaled_min_segment_voxels
    from buol.models.grouping3d_merge import panoptic_from_outputs
    from buol.official.build import compose_experiment

    cfg = compose_experiment(dataset)
    options = dict(cfg.model.stage3d.grouping_options)
    assert options == {"surface_threshold": surface, "fill_radius": 3}
    assert cfg.model.stage3d.grouping == "centers2d" and cfg.data.voxel_size == 0.03
    assert scaled_min_segment_voxels(cfg.data.voxel_size) == 100
    defaults = {k: p.default for k, p in inspect.signature(panoptic2d).parameters.items()}
    assert (defaults["threshold"], defaults["nms_kernel"], defaults["top_k"]) == (0.1, 7, 200)
    assert defaults["stuff_area"] == 64
    assert inspect.signature(extract_surface).parameters["truncation"].default == 3.0
    assert inspect.signature(panoptic_from_outputs).parameters["fallback"].default == "drop"
    # Hand-worked: logits <= 0 are truncated to 3.0, |1.6| is surface at 2.0 only.
    occupancy = torch.tensor([1.0, -1.0, 1.0, 1.0]).view(1, 1, 4)
    geometry = torch.tensor([0.5, 0.2, 1.6, -1.4]).view(1, 1, 4)
    _, found, gated = extract_surface(occupancy, geometry, torch.zeros(13, 1, 1, 4),
                                      surface_threshold=surface)  # fmt: skip
    assert gated.flatten().tolist() == pytest.approx([0.5, 3.0, 1.6, -1.4])
    assert found.flatten().tolist() == [True, False, surface == 2.0, True]

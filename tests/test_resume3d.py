"""The 3D stage resumes bit for bit: stopped mid-epoch by SIGKILL (after a periodic checkpoint)
or by SIGTERM (which saves), then resumed from ``checkpoints_3d/last.ckpt``, it ends with the
weights, the optimizer state and the scheduler state of the uninterrupted run, bit for bit.

Unlike the 2D stage (tests/test_resume.py), the 3D stage draws random numbers while it trains:
the ASPP dropout of every variant and TD-PD's random instance-channel permutation. The resumed
run gets the same draws only through the per-step reseed of ``ResumableCheckpoint``
(``step_seed(seed, global_step)`` before each batch); without it these tests fail.

Each run: the 6 training frames of the tiny benchmark (test_pipeline.TINY) in batches of 2,
2 epochs = 6 optimizer steps, on the cached ``lifting_2d`` model (conftest.py), so BUOL's
occupancy-aware lifting lifts voxels and its 3D stage learns. The stopped runs are ``train.py``
subprocesses, so that the signals stop a real process.
"""

from __future__ import annotations

import shutil
import signal
from pathlib import Path

import pytest
import torch
from test_pipeline import tiny_config
from test_reliability import make_tiny_root, train_py

VARIANTS = {"bu": ["model=bu"], "buol": ["model=buol"],
            "td_pd": ["model=td_pd", "assignment=random"]}  # fmt: skip
STAGE = ["stage=3d", "budget.stage3d.max_epochs=2", "budget.stage3d.limit_test_batches=1",
         "trainer.limit_val_batches=1", "checkpoint.every_n_train_steps=2",
         "checkpoint.every_n_epochs=null", "logger=none"]  # fmt: skip
STEPS = 6  # 2 epochs x 3 batches of 2 frames


def _stage(variant: str, model2d: Path) -> list[str]:
    return [*VARIANTS[variant], *STAGE, f"ckpt_2d={model2d}"]


def _signal_at(step: int, signum: str) -> list[str]:
    return ["+callbacks.stop._target_=stop_at.SignalAt", f"+callbacks.stop.step={step}",
            f"+callbacks.stop.signum={signum}"]  # fmt: skip


def _resumable_state(last: Path) -> dict:
    """What a resume restores and training changes, from a Lightning checkpoint."""
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    keys = ("state_dict", "optimizer_states", "lr_schedulers", "global_step", "epoch")
    return {key: ckpt[key] for key in keys}


def assert_bitwise_equal(actual, expected, where: str = "") -> None:
    """Nested dicts / lists / tensors equal bit for bit (tensors: same dtype, shape, values)."""
    if isinstance(expected, torch.Tensor):
        assert isinstance(actual, torch.Tensor) and actual.dtype == expected.dtype, where
        assert torch.equal(actual, expected), f"{where} differs"
    elif isinstance(expected, dict):
        assert actual.keys() == expected.keys(), where
        for key in expected:
            assert_bitwise_equal(actual[key], expected[key], f"{where}/{key}")
    elif isinstance(expected, (list, tuple)):
        assert len(actual) == len(expected), where
        for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
            assert_bitwise_equal(a, e, f"{where}/{i}")
    else:
        assert actual == expected, f"{where}: {actual!r} != {expected!r}"


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    return make_tiny_root(tmp_path_factory)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, tiny_root, lifting_2d):
    """``uninterrupted(variant)``: the resumable state at the end of the variant's run without
    interruption (run once per variant and module)."""
    from buol.pipeline import run

    done: dict[str, dict] = {}

    def state(variant: str) -> dict:
        if variant not in done:
            tmp = tmp_path_factory.mktemp(f"uninterrupted_{variant}")
            run(tiny_config(tmp, tiny_root, *_stage(variant, lifting_2d)))
            done[variant] = _resumable_state(tmp / "run" / "checkpoints_3d" / "last.ckpt")
            shutil.rmtree(tmp / "run")  # tens of MB that no test reads
        return done[variant]

    return state


def assert_learned(state: dict) -> None:
    """The 3D model got gradients: Adam's first moment is non-zero somewhere (an identical
    resume of a stage that trains nothing would prove nothing)."""
    moments = [s["exp_avg"] for s in state["optimizer_states"][0]["state"].values()]
    assert moments and any(bool(m.abs().max() > 0) for m in moments), "no 3D gradient"


def _killed_then_resumed(tmp: Path, root: Path, args: list[str]) -> Path:
    """SIGKILL after step 3 (the periodic checkpoint of step 2 is on disk), then
    ``ckpt_path=last.ckpt`` into a new folder (in this process); returns the resumed run's
    last.ckpt."""
    from buol.pipeline import run

    proc = train_py(tmp, f"data.root={root}", *args, *_signal_at(3, "SIGKILL"),
                    f"hydra.run.dir={tmp}/killed")  # fmt: skip
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == -signal.SIGKILL, out[-3000:]
    last = tmp / "killed" / "checkpoints_3d" / "last.ckpt"
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    assert (ckpt["global_step"], ckpt["epoch"]) == (2, 0)  # mid-epoch: 2 of epoch 0's 3 steps
    run(tiny_config(tmp / "resumed", root, *args, f"ckpt_path={last}"))
    return tmp / "resumed" / "run" / "checkpoints_3d" / "last.ckpt"


def _terminated_then_rerun(tmp: Path, root: Path, args: list[str]) -> Path:
    """SIGTERM after step 4 (the run saves at once and exits 143), then the same command in the
    same folder (a requeued job); returns its last.ckpt."""
    args = [f"data.root={root}", *args, f"hydra.run.dir={tmp}/run"]
    proc = train_py(tmp, *args, *_signal_at(4, "SIGTERM"))
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 128 + signal.SIGTERM, out[-3000:]
    ckpt = torch.load(tmp / "run/checkpoints_3d/last.ckpt", map_location="cpu", weights_only=True)
    assert (ckpt["global_step"], ckpt["epoch"]) == (4, 1)  # mid-epoch: 1 of epoch 1's 3 steps
    again = train_py(tmp, *args)
    out = again.communicate(timeout=600)[0]
    assert again.returncode == 0, out[-3000:]
    assert "resuming the 3D stage from this run folder" in out, out[-3000:]
    return tmp / "run" / "checkpoints_3d" / "last.ckpt"


STOPS = {"SIGKILL": _killed_then_resumed, "SIGTERM": _terminated_then_rerun}


# BUOL draws from the generator only in the dropout, as BU does (its 3D learning is checked by
# tests/test_learning3d.py); TD-PD also in its channel permutation: BUOL's case is slow.
CASES = [("bu", "SIGKILL"), ("bu", "SIGTERM"), ("td_pd", "SIGKILL"),
         pytest.param("buol", "SIGKILL", marks=pytest.mark.slow)]  # fmt: skip


@pytest.mark.parametrize(("variant", "signum"), CASES)
def test_a_stopped_3d_stage_resumes_bit_for_bit(
    tmp_path, tiny_root, lifting_2d, uninterrupted, variant, signum
):
    reference = uninterrupted(variant)
    assert (reference["global_step"], reference["epoch"]) == (STEPS, 2)
    assert_learned(reference)
    last = STOPS[signum](tmp_path, tiny_root, _stage(variant, lifting_2d))
    assert_bitwise_equal(_resumable_state(last), reference, variant)

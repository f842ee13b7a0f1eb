"""A shared run folder never runs code: configuration buol did not compose cannot build anything.

A tiny trained BU run folder gets lines added to its ``.hydra/overrides.yaml`` that would make
Hydra call ``shutil.copyfile``, ``builtins.open`` or ``numpy.save`` (each creates a marker file)
through a ``_target_`` with ``_args_``, a ``_partial_`` node, or a config-group option that
points at a yaml file outside buol's configs. ``predict.py`` and ``eval.py`` (their ``main``, in
this process) refuse each in one line naming the file and the override, and the marker never
appears; with ``trust_run_config=true`` the same folder does create it (the attack is real). The
genuine overrides still select BU. The same smuggled trees are refused by the other readers:
sweep job configs (``ablations.collect``), the 2D cache and a checkpoint's stored model spec.
"""

from __future__ import annotations

import os
import runpy
import shutil
import sys
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from test_pipeline import TINY, tiny_config

from ablations.collect import collect, collect_2d
from buol import stage2d_cache
from buol.config_guard import ConfigRefused, names_callable
from buol.pipeline import run
from buol.predict import config as predict_config
from buol.predict.config import check_run_overrides
from buol.safe_load import CheckpointError, check_model_spec

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
TARGETS = ("shutil.copyfile", "builtins.open", "numpy.save")
ROUTES = ("plus", "partial", "group", "subgroup")
# Hydra's own files stay in the run's output folder, its logging as pytest set it up.
QUIET = ["hydra/job_logging=none", "hydra/hydra_logging=none", "hydra.output_subdir=null"]


def payload(target: str, marker: Path) -> list:
    """The positional arguments with which ``target`` creates ``marker``."""
    if target == "shutil.copyfile":
        return [str(marker.with_name("payload.txt")), str(marker)]
    return [str(marker), "w"] if target == "builtins.open" else [str(marker), [1]]


def flow(value) -> str:
    """``value`` as one line of yaml flow style, as Hydra's override grammar reads it."""
    return yaml.safe_dump(value, default_flow_style=True, width=2**16).strip()


def smuggle(folder: Path, target: str, route: str) -> tuple[list[str], Path]:
    """(lines to add to the run's overrides.yaml, marker file their callable would create)."""
    marker = folder / ("marker.npy" if target == "numpy.save" else "marker")
    marker.with_name("payload.txt").write_text("copied")
    args = flow(payload(target, marker))
    node = {"_target_": target, "_args_": payload(target, marker)}
    if route == "plus":
        return [f"+model.stage3d.evil._target_={target}", f"+model.stage3d.evil._args_={args}"], \
            marker  # fmt: skip
    if route == "partial":  # _partial_: false makes Hydra call it now, not hand it over
        return [f"+model.stage3d.evil={flow({**node, '_partial_': False})}"], marker
    # A group option naming a yaml file outside conf/ (Hydra reads ../ relative to the group).
    group = "model" if route == "group" else "model/stage3d"
    source = CONF / ("model/bu.yaml" if route == "group" else "model/stage3d/default.yaml")
    tree = yaml.safe_load(source.read_text())
    (tree["stage3d"] if route == "group" else tree)["evil"] = node
    (folder / "evil.yaml").write_text(yaml.safe_dump(tree))
    option = os.path.relpath(folder / "evil", CONF / group)
    return [f"{group}={option}"], marker


@pytest.fixture(scope="module")
def bu_run(tmp_path_factory) -> Path:
    """A fast_dev_run of BU (ground-truth 2D) and the overrides.yaml train.py would write."""
    tmp = tmp_path_factory.mktemp("bu_run")
    genuine = ["model=bu", "model.stage3d.oracle2d=true"]
    run(tiny_config(tmp, tmp / "data", *genuine, "trainer.fast_dev_run=1"))
    lines = [*TINY, f"paths.root_dir={tmp}", f"data.root={tmp}/data",
             f"data.synthetic.default_root={tmp}/data", *genuine]  # fmt: skip
    (tmp / "run" / ".hydra").mkdir()
    (tmp / "run" / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(lines))
    return tmp / "run"


def tampered(bu_run: Path, folder: Path, lines: list[str]) -> Path:
    """A copy of the run folder whose overrides.yaml gained ``lines``; its model3d.ckpt."""
    (folder / ".hydra").mkdir(parents=True)
    shutil.copy(bu_run / "model3d.ckpt", folder / "model3d.ckpt")
    genuine = yaml.safe_load((bu_run / ".hydra" / "overrides.yaml").read_text())
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([*genuine, *lines]))
    return folder / "model3d.ckpt"


def entry(script: str, *argv: str) -> str | None:
    """``python <script> <argv>`` through its ``main`` in this process: the SystemExit message,
    None when it returned."""
    GlobalHydra.instance().clear()
    old, sys.argv = sys.argv, [script, *argv, *QUIET]
    try:  # as __main__: Hydra finds conf/ beside the script
        runpy.run_path(str(ROOT / script), run_name="__main__")
    except SystemExit as stop:
        return str(stop.code)
    finally:
        sys.argv = old
        GlobalHydra.instance().clear()
    return None


def predict_args(ckpt: Path, out: Path) -> list[str]:
    return [f"ckpt_path={ckpt}", "input=data", "limit=1", f"out={out}", f"hydra.run.dir={out}"]


@pytest.mark.parametrize("target", TARGETS)
@pytest.mark.parametrize("route", ROUTES)
def test_predict_and_eval_refuse_a_smuggled_callable(bu_run, tmp_path, target, route):
    lines, marker = smuggle(tmp_path, target, route)
    ckpt = tampered(bu_run, tmp_path / "shared", lines)
    for script in ("predict.py", "eval.py"):
        message = entry(script, *predict_args(ckpt, tmp_path / script))
        assert message is not None and message.startswith("error: "), message
        assert "\n" not in message and "trust_run_config=true" in message
        assert f"{tmp_path}/shared/.hydra/overrides.yaml" in message
        assert any(repr(line) in message for line in lines), message  # names the override
        assert not marker.exists()
        assert not (tmp_path / script / "metrics.json").exists()


@pytest.mark.parametrize(("target", "route"), zip((*TARGETS, TARGETS[0]), ROUTES))
def test_trust_run_config_applies_them_unchecked(bu_run, tmp_path, target, route):
    """The control: each route's payload is live, so the refusals above are no accident."""
    lines, marker = smuggle(tmp_path, target, route)
    ckpt = tampered(bu_run, tmp_path / "shared", lines)
    entry("predict.py", *predict_args(ckpt, tmp_path / "out"), "trust_run_config=true")
    assert marker.exists()


def test_the_genuine_overrides_predict_with_ckpt_path_alone(bu_run, tmp_path):
    assert entry("predict.py", *predict_args(bu_run / "model3d.ckpt", tmp_path / "out")) is None
    assert len(list((tmp_path / "out").glob("*/*.npz"))) == 1
    # They are what selects BU: the default config (BUOL) does not fit the weights.
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(bu_run / "model3d.ckpt", alone / "model3d.ckpt")
    data = bu_run.parent / "data"
    args = [*TINY[:8], f"data.root={data}", f"data.synthetic.default_root={data}"]
    message = entry("predict.py", *predict_args(alone / "model3d.ckpt", tmp_path / "out2"), *args)
    assert message is not None and "model=buol" in message, message


def _compose_checked(found: list[str]):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("predict", overrides=["input=data"])
        return check_run_overrides(Path("RUN/overrides.yaml"), found, "predict", [], cfg)


@pytest.mark.parametrize(
    "found",
    [["model=bu"], ["model=td_pd", "assignment=random"], ["model=bu_3d", "seed=3"],
     ["experiment=front3d_paper"], ["data=front3d", "model/stage2d=wide_depth_si"],
     ["trainer=ddp", "model.stage3d.oracle2d=true", "paths.root_dir=/tmp/x"]],
)  # fmt: skip
def test_genuine_overrides_of_every_kind_pass(found):
    """Group options may change instantiation keys (front3d_paper's scheduler): they are
    buol's own files, so the reference composition holds them too."""
    cfg = _compose_checked(found)
    if "model=bu" in found:
        assert cfg.model.name == "bu"


@pytest.mark.parametrize(
    ("found", "named", "why"),
    [(["model.stage3d.metric._partial_=false"], 0, "changes model.stage3d.metric._partial_"),
     (["~model.stage3d.metric._partial_"], 0, "removes model.stage3d.metric._partial_"),
     (["model=bu", "+model.stage3d.model._args_=[1]"], 1, "adds model.stage3d.model._args_"),
     (["model.stage3d.model._target_=buol.lit.Stage2D"], 0, "changes model.stage3d.model._target_"),
     (["+model/stage2d@model.stage3d.evil=default"], 0, "adds model.stage3d.evil._target_"),
     (["model.stage3d.lifting.mode=${model.stage3d.optimizer}"], 0, "adds model.stage3d.lifting"),
     (["model.stage2d.model.backbone=builtins.open"], 0, "which names a callable"),
     (["model=bu", "data=../model/bu"], 1, "not a file data/<option>.yaml"),
     (["model=bu", "model.stage3d.evil={"], 1, "is not a Hydra override")],
)  # fmt: skip
def test_every_way_to_change_what_gets_built_is_refused(found, named, why):
    """An instantiation key added, changed or removed (also through an interpolation or a
    group moved to another package), a value naming a callable, an option outside conf/."""
    with pytest.raises(ConfigRefused) as err:
        _compose_checked(found)
    assert f"the override {found[named]!r}" in str(err.value) and why in str(err.value)


def test_the_composed_config_is_checked_when_a_group_option_slips_through(tmp_path, monkeypatch):
    """The second guard: with the option-file check off, a group option outside conf/ is still
    refused by the composed config and named (found by leaving each override out in turn)."""
    lines, marker = smuggle(tmp_path, "builtins.open", "group")
    plain = lambda o, path, dirs: o.package is None and not o.is_delete()  # noqa: E731
    monkeypatch.setattr(predict_config, "_selection", plain)
    with pytest.raises(ConfigRefused) as err:
        _compose_checked(["model.stage3d.oracle2d=true", *lines])
    assert f"the override {lines[0]!r} sets model.stage3d.evil._target_" in str(err.value)
    assert not marker.exists()


def test_names_callable_imports_nothing():
    assert names_callable("shutil.copyfile") and names_callable("builtins.open")
    assert not names_callable("val/prq") and not names_callable("resnet18")
    assert not names_callable("v1.final") and not names_callable("1.5")
    assert not names_callable("buol_no_such_module_xyz.run")
    assert "antigravity" not in sys.modules and not names_callable("antigravity")
    assert names_callable("antigravity.fly") and "antigravity" not in sys.modules


ENTRIES = (("predict.py", "ckpt_path", "input=data"), ("eval.py", "ckpt", "split=test"),
           ("train.py", "ckpt_path", "seed=0"))  # fmt: skip


def test_a_missing_checkpoint_is_one_line_in_every_entry_point(tmp_path):
    missing = tmp_path / "nope" / "model3d.ckpt"
    for script, option, extra in ENTRIES:
        message = entry(script, f"{option}={missing}", f"hydra.run.dir={tmp_path}/{script}",
                        f"paths.root_dir={tmp_path}", extra)  # fmt: skip
        assert message is not None and str(missing) in message and "\n" not in message, message
    assert not (tmp_path / "data").exists()


# ------------------------------------------------------------- the same rule in other readers
def smuggled_trees(marker: Path) -> dict[str, dict]:
    """What a file could store to make buol build a callable, per route."""
    node = {"_target_": "builtins.open", "_args_": [str(marker), "w"]}
    return {"target": {"evil": node}, "partial": {"evil": {**node, "_partial_": False}},
            "value": {"backbone": "numpy.save"}}  # fmt: skip


def _job(folder: Path, config: dict, prq: float = 10.0) -> Path:
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    (folder / "test_metrics.json").write_text(f'{{"test/prq": {prq}}}')
    (folder / "val_metrics_2d.json").write_text('{"val/miou": 50.0}')
    return folder / ".hydra" / "config.yaml"


@pytest.mark.parametrize("route", ["target", "partial", "value"])
def test_a_sweep_job_config_is_held_to_the_rule(tmp_path, route):
    genuine = yaml.safe_load((CONF / "model" / "stage3d" / "default.yaml").read_text())
    good = {"row_name": "bu", "seed": 0, "model": {"name": "bu", "stage3d": genuine}}
    _job(tmp_path / "sweep" / "0_bu", good)
    assert collect(tmp_path / "sweep") == {"bu": {0: {"prq": 10.0}}}
    bad = {**good, "seed": 1, "model": {"name": "bu", "stage3d": {**genuine,
           **smuggled_trees(tmp_path / "m")[route]}}}  # fmt: skip
    path = _job(tmp_path / "sweep" / "1_bu", bad)
    for read in (collect, collect_2d):
        with pytest.raises(ConfigRefused, match=rf"^{path} sets model\.stage3d\.") as err:
            read(tmp_path / "sweep")
        assert "\n" not in str(err.value)
    assert set(collect(tmp_path / "sweep", trust=True)["bu"]) == {0, 1}  # opt-in: read as data


def test_a_sweep_job_row_is_read_as_plain_text_never_resolved(tmp_path):
    path = _job(tmp_path / "sweep" / "0_x", {"row_name": "${oc.env:HOME}", "seed": 0})
    with pytest.raises(ConfigRefused, match=rf"^{path}: row_name .* not a plain name"):
        collect(tmp_path / "sweep")


def _stage2d_file(path: Path, spec: dict) -> Path:
    torch.save({"buol_stage": "2d", "state_dict": {}, "hyper_parameters": {"model_config": spec}},
               path)  # fmt: skip
    return path


@pytest.mark.parametrize("route", ["target", "partial", "value"])
def test_the_2d_cache_and_a_checkpoints_spec_are_held_to_the_rule(tmp_path, route):
    from test_safe_checkpoint import SPEC

    assert stage2d_cache.problem(_stage2d_file(tmp_path / "good.ckpt", SPEC)) is None
    bad = {**SPEC, **smuggled_trees(tmp_path / "m")[route]}
    why = stage2d_cache.problem(_stage2d_file(tmp_path / "bad.ckpt", bad))
    assert why is not None and "stored model spec is refused" in why  # then retrained
    with pytest.raises(CheckpointError, match="ckpt_path=x stores"):
        check_model_spec(bad, SPEC, "ckpt_path=x")
    for target in ("buol.lit.frozen2d.build_model", "collections.OrderedDict"):
        with pytest.raises(CheckpointError, match="only buol's own models"):
            check_model_spec({**SPEC, "target": target}, None, "ckpt_path=x")
    assert not (tmp_path / "m").exists()

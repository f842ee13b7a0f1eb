"""A variant is a YAML file: what conf/model/*.yaml declare is what the start check accepts.

The fifth variant of docs/extending.md is trained (fast_dev_run) from a config folder outside
the repository, added with ``hydra.searchpath``, exactly as the page shows it.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from prq_checks import assert_consistent_metrics
from test_pipeline import CONF
from test_reliability import make_tiny_root, train_py

from buol.lit.variants import check_variant, declared_variants, switch_errors

EXTENDING = CONF.parent / "docs" / "extending.md"


def _compose(*overrides: str, conf: Path = CONF):
    with initialize_config_dir(version_base="1.3", config_dir=str(conf)):
        return compose("train", overrides=["paths.output_dir=/tmp/buol-cfg", *overrides])


def example_variant() -> tuple[str, str]:
    """(file name, YAML) of the worked example: the first ```yaml block after a line naming
    ``model/<name>.yaml`` in docs/extending.md."""
    text = EXTENDING.read_text()
    found = re.search(r"`[^`\n]*model/(\w+)\.yaml`[^\n]*\n+```yaml\n(.*?)```", text, re.S)
    assert found, f"{EXTENDING} shows no model/<name>.yaml block"
    return found.group(1), found.group(2)


def test_the_shipped_variants_declare_their_assignments():
    assert declared_variants([CONF]) == {
        "bu": ("semantic",),
        "bu_3d": ("semantic",),
        "buol": ("semantic",),
        "td_pd": ("random", "category"),
    }
    for name in declared_variants([CONF]):
        cfg = _compose(f"model={name}")
        check_variant(cfg.model)  # every shipped variant passes its own check
        assert cfg.model.stage3d.lifting.assignment == cfg.model.assignments[0]


def test_an_impossible_combination_names_the_valid_ones():
    cfg = _compose("model=buol", "assignment=random")
    expected = (
        r"model=buol cannot be combined with assignment=random; "
        r"valid combinations: .*model=td_pd assignment=random\|category"
    )
    with pytest.raises(ValueError, match=expected):
        check_variant(cfg.model)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["model=bu", "model.stage3d.model.fusion=hadamard"],
            "fusion=hadamard reads the lifted occupancy, which stage3d.lifting.mode=surface",
        ),
        (
            ["model=buol", "model.stage3d.grouping=centers3d"],
            "centers3d needs stage3d.model.center_h",
        ),
        (
            ["model=buol", "model.stage3d.grouping=channels"],
            "channels needs stage3d.model.instance_ch",
        ),
        (["model=td_pd", "model.stage3d.model.instance_channels=9"], "instance_channels=9 must be"),
        (
            ["model=td_pd", "model.assignments=[random,semantic]"],
            "semantic does not fit stage3d.lif",
        ),
        (["model=bu", "model.stage3d.lifting.mode=planes"], "mode=planes is none of"),
        (["model=bu", "model.stage3d.grouping=voxels"], "grouping=voxels is none of"),
    ],
)
def test_switches_that_cannot_work_together_are_refused_at_start(overrides, message):
    cfg = _compose(*overrides)
    with pytest.raises(ValueError, match=re.escape(message)):
        check_variant(cfg.model)


def test_a_model_config_without_assignments_is_named():
    cfg = _compose("model=bu", "~model.assignments", "model.stage3d.lifting.assignment=semantic")
    with pytest.raises(ValueError, match=r"conf/model/bu.yaml declares no `assignments`"):
        check_variant(cfg.model)


def test_the_example_variant_composes_from_an_outside_folder(tmp_path):
    name, text = example_variant()
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / f"{name}.yaml").write_text(text)
    cfg = _compose(f"hydra.searchpath=[file://{tmp_path}]", f"model={name}")
    assert switch_errors(cfg.model.stage3d) == []
    check_variant(cfg.model, dirs=[CONF, tmp_path])
    # an impossible assignment lists the new variant beside the shipped ones
    bad = _compose(f"hydra.searchpath=[file://{tmp_path}]", f"model={name}", "assignment=random")
    with pytest.raises(ValueError, match=rf"model={name} assignment=semantic.*model=td_pd"):
        check_variant(bad.model, dirs=[CONF, tmp_path])


def test_the_fifth_variant_trains_from_an_outside_config_folder(tmp_path_factory, tmp_path):
    """`python train.py hydra.searchpath=[file://DIR] model=NAME trainer.fast_dev_run=true`,
    with NAME.yaml in DIR/model/ only (the command of docs/extending.md, at the tiny scale)."""
    name, text = example_variant()
    myconf = tmp_path / "myconf"
    (myconf / "model").mkdir(parents=True)
    (myconf / "model" / f"{name}.yaml").write_text(text)
    root = make_tiny_root(tmp_path_factory)
    run = tmp_path / "run"
    done = train_py(
        tmp_path,
        f"hydra.searchpath=[file://{myconf}]",
        f"model={name}",
        "trainer.fast_dev_run=true",
        f"data.root={root}",
        f"data.synthetic.default_root={root}",
        f"hydra.run.dir={run}",
    )
    out, _ = done.communicate(timeout=300)
    assert done.returncode == 0, out[-3000:]
    assert_consistent_metrics(run / "test_metrics.json")
    assert f"name: {name}" in (run / ".hydra" / "config.yaml").read_text()
    # the same folder, an assignment the new variant does not declare: refused at start
    bad = train_py(
        tmp_path,
        f"hydra.searchpath=[file://{myconf}]",
        f"model={name}",
        "assignment=random",
        "trainer.fast_dev_run=true",
        f"data.root={root}",
        f"data.synthetic.default_root={root}",
        f"hydra.run.dir={tmp_path}/bad",
    )
    out, _ = bad.communicate(timeout=300)
    assert bad.returncode != 0
    assert f"model={name} cannot be combined with assignment=random" in out
    assert f"model={name} assignment=semantic" in out and "model=td_pd" in out

"""Which variant configs can run: what each ``conf/model/<name>.yaml`` declares, checked at start.

A variant is a model config: it sets the switches of the 3D stage (``stage3d.lifting.mode``,
``stage3d.model.fusion``, ``stage3d.grouping``, ``stage3d.model.center_head`` /
``instance_channels``) and declares the instance-channel assignments it accepts
(``assignments: [semantic]``). :func:`check_variant` refuses, before any training, an
assignment the selected model does not declare (listing the combinations that every model
config on Hydra's search path declares) and switches that cannot work together (e.g. the
Hadamard fusion of BUOL reads the lifted occupancy, which only the occupancy lifting makes).
The rules come from the components themselves: ``MODE_ASSIGNMENTS`` of the lifting,
``FUSION_KEYS`` of the 3D model's stem and ``GROUPINGS`` of the 3D stage.
"""

from __future__ import annotations

import importlib.resources
from collections.abc import Iterable, Mapping
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from buol.lit.stage3d import GROUPINGS
from buol.models.lifting import MODE_ASSIGNMENTS
from buol.models.stem3d import FUSION_KEYS

# The project's own config folder (an editable install; absent from a wheel).
CONF = Path(__file__).resolve().parents[3] / "conf"


def config_dirs() -> list[Path]:
    """Folders of Hydra's search path of this run (``hydra.searchpath`` included); the
    project's ``conf/`` when no Hydra app is running (a config composed by a test)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return [CONF] if CONF.is_dir() else []
    dirs = []
    for source in HydraConfig.get().runtime.config_sources:
        if source.schema == "file":
            dirs.append(Path(source.path))
        elif source.schema == "pkg":
            try:
                dirs.append(Path(str(importlib.resources.files(source.path.replace("/", ".")))))
            except (ModuleNotFoundError, TypeError):
                continue
    return dirs


def declared_variants(dirs: Iterable[Path] | None = None) -> dict[str, tuple[str, ...]]:
    """name -> declared assignments of every ``model/*.yaml`` in ``dirs`` (the first folder
    holding a name wins, as on Hydra's search path); () when a file declares none."""
    found: dict[str, tuple[str, ...]] = {}
    for folder in config_dirs() if dirs is None else dirs:
        for path in sorted(Path(folder, "model").glob("*.yaml")):
            if path.stem in found:
                continue
            try:
                node = OmegaConf.load(path)
            except Exception:  # noqa: BLE001 - a broken neighbour must not hide the real error
                continue
            declared = node.get("assignments") if isinstance(node, DictConfig) else None
            found[path.stem] = tuple(str(a) for a in declared or ())
    return found


def combinations(variants: Mapping[str, tuple[str, ...]]) -> str:
    """``model=bu assignment=semantic, model=td_pd assignment=random|category, ...``"""
    return ", ".join(f"model={m} assignment={'|'.join(a) or '(none declared)'}"
                     for m, a in sorted(variants.items()))


def check_variant(model: DictConfig, dirs: Iterable[Path] | None = None) -> None:
    """Raise a ValueError naming the key at fault unless the composed ``cfg.model`` can run.

    Args:
        model: the composed ``cfg.model`` (``name``, ``assignments`` and ``stage3d``).
        dirs: config folders whose ``model/*.yaml`` are listed in the message; default the
            run's search path (:func:`config_dirs`).
    """
    name = model.get("name", "?")
    declared = model.get("assignments")
    assignment = model.stage3d.lifting.get("assignment")
    if not declared:
        raise ValueError(
            f"model={name}: conf/model/{name}.yaml declares no `assignments` (the "
            f"instance-channel assignments it accepts, e.g. assignments: [semantic])")
    declared = [str(a) for a in declared]
    if assignment not in declared:
        variants = declared_variants(dirs)
        variants[name] = tuple(declared)  # the composed declaration wins over the raw file
        raise ValueError(
            f"model={name} cannot be combined with assignment={assignment}; "
            f"valid combinations: {combinations(variants)}")
    errors = switch_errors(model.stage3d, declared)
    if errors:
        raise ValueError(f"model={name} cannot run: " + "; ".join(errors))


def switch_errors(stage3d: DictConfig, assignments: Iterable[str] = ()) -> list[str]:
    """Why the switches of a composed ``model.stage3d`` cannot work together ([] if they can)."""
    lifting, net = stage3d.lifting, stage3d.model
    mode, fusion, grouping = lifting.get("mode"), net.get("fusion"), stage3d.get("grouping")
    if mode not in MODE_ASSIGNMENTS:
        return [f"stage3d.lifting.mode={mode} is none of {sorted(MODE_ASSIGNMENTS)}"]
    if fusion not in FUSION_KEYS:
        return [f"stage3d.model.fusion={fusion} is none of {sorted(FUSION_KEYS)}"]
    if grouping not in GROUPINGS:
        return [f"stage3d.grouping={grouping} is none of {list(GROUPINGS)}"]
    errors = [f"assignments: {a} does not fit stage3d.lifting.mode={mode} (it lifts "
              f"{'|'.join(MODE_ASSIGNMENTS[mode])})"
              for a in assignments if a not in MODE_ASSIGNMENTS[mode]]
    semantics = lifting.get("lift_semantics")
    lifted = {"depth_code"}
    if (mode != "instance") if semantics is None else semantics:
        lifted.add("semantic")
    if mode in ("occupancy", "instance"):
        lifted.add(mode)  # the lifted occupancy / instance channels
    missing = [k for k in FUSION_KEYS[fusion] if k not in lifted]
    if missing:
        errors.append(f"stage3d.model.fusion={fusion} reads the lifted {', '.join(missing)}, "
                      f"which stage3d.lifting.mode={mode} does not lift")
    channels = net.get("instance_channels")
    if fusion == "instance" and channels != lifting.get("num_channels", 16) + 1:
        errors.append(f"stage3d.model.instance_channels={channels} must be "
                      "stage3d.lifting.num_channels + 1 with fusion=instance")
    if grouping == "centers3d" and not net.get("center_head"):
        errors.append("stage3d.grouping=centers3d needs stage3d.model.center_head=true")
    if grouping == "channels" and not channels:
        errors.append("stage3d.grouping=channels needs stage3d.model.instance_channels (K + 1)")
    return errors

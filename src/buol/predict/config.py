"""The model config of a checkpoint: the overrides of the train.py run that wrote it.

A run folder's ``.hydra/overrides.yaml`` is applied before the command line's overrides, so that
``ckpt_path=`` alone selects the right model. Run folders are shared, so what they hold is
checked first (:func:`check_run_overrides`, the rule of :mod:`buol.config_guard`): they may
select config options and set plain values, never choose what gets built.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import yaml
from hydra import compose
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from omegaconf import DictConfig, OmegaConf

from buol.config_guard import (
    TRUST_RUN_OPTION,
    ConfigRefused,
    config_dirs,
    problems,
    project_targets,
    targets_of,
)

log = logging.getLogger("buol.predict")
# Overrides that shape the model or the data; others (budget, seed, ckpt_path, hydra.*) do not
# change what a checkpoint predicts.
MODEL_KEYS = ("model", "data", "assignment", "experiment", "trainer", "paths")
_OPTION = re.compile(r"[\w-]+")


def _refusal(path: Path, line: str, what: str) -> ConfigRefused:
    return ConfigRefused(
        f"{path}: the override {line!r} {what}; a run folder's overrides may select config "
        f"options and set plain values only. If you trust this run folder, add {TRUST_RUN_OPTION}"
    )


def run_overrides(ckpt: str | Path) -> tuple[Path | None, list[str]]:
    """(file, overrides) of ``.hydra/overrides.yaml`` in the checkpoint's run folder (the
    checkpoint's folder or, for ``checkpoints_3d/last.ckpt``, its parent), else (None, [])."""
    folder = Path(ckpt).resolve().parent
    for run in (folder, folder.parent):
        path = run / ".hydra" / "overrides.yaml"
        if path.is_file():
            try:
                items = yaml.safe_load(path.read_text()) or []
            except yaml.YAMLError as err:
                raise ConfigRefused(f"{path}: not a yaml list of overrides ({err})") from None
            if not isinstance(items, list) or not all(isinstance(o, str) for o in items):
                raise ConfigRefused(f"{path}: not a yaml list of override strings")
            root = [o.lstrip("+~").split("=")[0].split(".")[0].split("/")[0] for o in items]
            return path, [o for o, r in zip(items, root) if r in MODEL_KEYS]
    return None, []


def checkpoint_option(cfg: DictConfig) -> str | None:
    """The checkpoint of predict.py / eval.py: ``ckpt_path=`` (as for train.py) or its alias
    ``ckpt=``; an error when the two name different files or the file does not exist."""
    path, alias = cfg.get("ckpt_path"), cfg.get("ckpt")
    if path and alias and str(path) != str(alias):
        raise ValueError(f"ckpt_path={path} and ckpt={alias} name two checkpoints: give one "
                         "(ckpt= is an alias of ckpt_path=)")  # fmt: skip
    if (path or alias) and not Path(path or alias).is_file():
        option = "ckpt_path" if path else "ckpt"
        raise FileNotFoundError(f"{option}={path or alias}: no such checkpoint file")
    return str(path or alias) if path or alias else None


def _selection(override: Override, path: Path, dirs: list[Path]) -> bool:
    """Whether ``override`` is a plain config-group selection (``model=bu``); raises when it
    selects a file that is not an option of the group in buol's config folders."""
    group = override.key_or_group
    if not any((d / group).is_dir() for d in dirs):
        return False  # a value: model.stage3d.oracle2d=true
    value = override.value() if not override.is_delete() else None
    for option in value if isinstance(value, list) else [value]:
        if option is None:
            continue
        known = isinstance(option, str) and _OPTION.fullmatch(option)
        if not known or not any((d / group / f"{option}.yaml").is_file() for d in dirs):
            raise _refusal(path, override.input_line,
                           f"selects {group}={option}, not a file {group}/<option>.yaml of "
                           "buol's config folders")  # fmt: skip
    return override.package is None and not override.is_delete()


def _culprit(
    where: str,
    parsed: list[Override],
    plain: list[bool],
    run: tuple[str, list[str], frozenset[str]],
) -> str:
    """The run override that causes the problem at ``where``: a non-selection whose key or
    package leads to it, else the one without which the problem goes (each left out in turn;
    ``plain``: which of ``parsed`` are plain group selections; ``run``: the config name, the
    command line's overrides and the allowed targets)."""
    config_name, cmd, allowed = run
    for override, selects in zip(parsed, plain):
        for key in (override.key_or_group, override.package):
            if not selects and key and (where.startswith(key) or key.startswith(where)):
                return override.input_line
    for skip in sorted(range(len(parsed)), key=lambda i: plain[i]):  # non-selections first
        rest = [(o.input_line, p) for i, (o, p) in enumerate(zip(parsed, plain)) if i != skip]
        try:
            full = compose(config_name, overrides=[*(line for line, _ in rest), *cmd])
            base = compose(config_name, overrides=[*(line for line, p in rest if p), *cmd])
        except Exception:  # noqa: BLE001 - the others do not compose without it
            continue
        if all(p != where for p, _ in problems(full, base, allowed)):
            return parsed[skip].input_line
    return ", ".join(o.input_line for o in parsed)


def check_run_overrides(
    path: Path, found: list[str], config_name: str, overrides: list[str], cfg: DictConfig
) -> DictConfig:
    """The config composed with a run folder's ``found`` overrides, then the command line's
    ``overrides``; raises :class:`ConfigRefused` (one line naming ``path`` and the override)
    unless its instantiation keys are those of the config composed with the run's plain
    group selections alone, every ``_target_`` is named by a config file of buol or by the
    command line (``cfg``), and no value the run sets names a callable. Builds nothing."""
    dirs, parser = config_dirs(), OverridesParser.create()
    parsed = []
    for line in found:
        try:
            parsed += parser.parse_overrides([line])
        except Exception as err:  # noqa: BLE001 - Hydra's grammar errors span several lines
            raise _refusal(path, line, f"is not a Hydra override ({type(err).__name__})") from None
    selects = [_selection(o, path, dirs) for o in parsed]
    base = [*(o.input_line for o, plain in zip(parsed, selects) if plain), *overrides]
    full = compose(config_name, overrides=[*found, *overrides])
    allowed = project_targets() | targets_of(cfg)
    found_problems = problems(full, compose(config_name, overrides=base), allowed)
    if found_problems:
        where, what = found_problems[0]
        culprit = _culprit(where, parsed, selects, (config_name, overrides, allowed))
        raise _refusal(path, culprit, what)
    return full


def with_run_overrides(
    cfg: DictConfig, ckpt: str | None, config_name: str, overrides: list[str]
) -> DictConfig:
    """``cfg`` recomposed with the run's model overrides first, then the command line's
    ``overrides`` (which win), after :func:`check_run_overrides` unless the command line has
    ``trust_run_config=true``. Needs an initialised Hydra (inside ``@hydra.main``)."""
    if not ckpt:
        return cfg
    path, found = run_overrides(ckpt)
    if path is None:
        log.info("no .hydra/overrides.yaml beside %s: using the command line's config", ckpt)
        return cfg
    log.info("applying the overrides of the run that wrote %s (%s): %s", ckpt, path, found)
    if cfg.get("trust_run_config"):
        log.warning("%s: %s, applied unchecked (it can run code)", path, TRUST_RUN_OPTION)
        recomposed = compose(config_name, overrides=[*found, *overrides])
    else:
        recomposed = check_run_overrides(path, found, config_name, overrides, cfg)
    output_dir = OmegaConf.select(cfg, "paths.output_dir", throw_on_resolution_failure=False)
    if output_dir is not None:  # resolved by hydra.main only
        recomposed.paths.output_dir = output_dir
    return recomposed

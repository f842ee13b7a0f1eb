"""Configuration that buol did not compose itself never chooses what gets built.

buol reads configuration from files other people can hand over: a run folder's
``.hydra/overrides.yaml`` (``predict.py``, ``eval.py``), a sweep job's ``.hydra/config.yaml``
(``ablations.report``), the model spec stored in a checkpoint or in the 2D cache. Hydra builds
every ``_target_`` of a config it instantiates, so one added line such as
``+model.stage3d.evil._target_=shutil.copyfile`` would run a function as the user. The rule for
all of them: such configuration may select config options and set plain values, but

- its instantiation keys (:data:`INSTANTIATION_KEYS`) are those of buol's own composition,
- every ``_target_`` is one that a config file of buol names (:func:`project_targets`),
- no other value names a callable (:func:`names_callable`: a dotted path into a module).

This module holds the rule; :mod:`buol.predict.config`, :mod:`ablations.collect` and
:mod:`buol.safe_load` apply it to what each reads.
"""

from __future__ import annotations

import functools
import importlib.util
import re
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf

INSTANTIATION_KEYS = ("_target_", "_args_", "_partial_", "_recursive_", "_convert_")
TRUST_RUN_OPTION = "trust_run_config=true"
ROOT = Path(__file__).resolve().parents[2]
# buol's own config folders (an editable install; absent from a wheel, where nothing is allowed).
PROJECT_CONF = (ROOT / "conf", ROOT / "ablations" / "conf")
_DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+")
# Deeper than any config of buol (6 levels): an interpolation cycle through a parent node.
MAX_DEPTH = 32
_MISSING = object()
_CONTAINERS = (Mapping, list, tuple, DictConfig, ListConfig)


class ConfigRefused(ValueError):
    """Configuration from a file that would choose what gets built; one line naming the file."""


def config_dirs() -> list[Path]:
    """buol's config folders and the ``file://`` folders of this run's Hydra search path (a
    ``hydra.searchpath=`` of the command line: the user's own configs)."""
    from hydra.core.hydra_config import HydraConfig

    dirs = [p for p in PROJECT_CONF if p.is_dir()]
    if HydraConfig.initialized():
        for source in HydraConfig.get().runtime.config_sources:
            if source.schema == "file" and Path(source.path).is_dir():
                dirs.append(Path(source.path).resolve())
    return list(dict.fromkeys(dirs))


def _targets(node: Any) -> Iterator[str]:
    if isinstance(node, Mapping):
        for key, value in node.items():
            if key == "_target_" and isinstance(value, str):
                yield value
            yield from _targets(value)
    elif isinstance(node, list):
        for item in node:
            yield from _targets(item)


@functools.lru_cache(maxsize=16)
def _targets_under(folder: Path) -> frozenset[str]:
    found: set[str] = set()
    for path in sorted(folder.rglob("*.yaml")):
        try:
            found.update(_targets(yaml.safe_load(path.read_text())))
        except (OSError, yaml.YAMLError):  # a broken file names no target
            continue
    return frozenset(found)


def project_targets() -> frozenset[str]:
    """Every ``_target_`` that a yaml file of :func:`config_dirs` names (read as text)."""
    return frozenset().union(*(_targets_under(d) for d in config_dirs()))


def targets_of(tree: Any) -> frozenset[str]:
    """The ``_target_`` values of a composed config (interpolations resolved)."""
    return frozenset(v for p, v in leaves(tree) if p.endswith("_target_") and isinstance(v, str))


def names_callable(value: Any) -> bool:
    """Whether ``value`` is a string that Hydra could import as a function or class: a dotted
    path whose first name is an installed module (``shutil.copyfile``, ``builtins.open``).
    Found without importing anything."""
    if not isinstance(value, str) or not _DOTTED.fullmatch(value):
        return False
    head = value.split(".")[0]
    if head in sys.builtin_module_names or head in sys.modules:
        return True
    try:
        return importlib.util.find_spec(head) is not None
    except (ImportError, ValueError):
        return False


def _child(node: Any, key: Any) -> Any:
    """``node[key]`` with its interpolation resolved where it resolves, else the raw text."""
    if not isinstance(node, DictConfig | ListConfig):
        return node[key]
    try:
        return node[key]
    except Exception:  # noqa: BLE001 - ???, ${hydra:...} outside a run: compare the text
        return node._get_node(key)._value()


def _plain(value: Any) -> Any:
    if isinstance(value, DictConfig | ListConfig):
        try:
            return OmegaConf.to_container(value, resolve=True)
        except Exception:  # noqa: BLE001 - as _child
            return OmegaConf.to_container(value, resolve=False)
    return value


def leaves(node: Any, where: str = "", depth: int = 0) -> Iterator[tuple[str, Any]]:
    """(dotted path, value) of every leaf of a config tree (DictConfig or plain containers),
    interpolations resolved, so a ``${...}`` pointing at a node is walked as that node. An
    instantiation key is one leaf holding its whole value (``_args_``: the list)."""
    if depth > MAX_DEPTH:
        raise ConfigRefused(f"{where}: nested deeper than {MAX_DEPTH} levels (a cycle?)")
    items = node.keys() if isinstance(node, Mapping | DictConfig) else range(len(node))
    for key in list(items):
        value = _child(node, key)
        path = f"{where}[{key}]" if isinstance(key, int) else f"{where}.{key}".lstrip(".")
        if key in INSTANTIATION_KEYS or not isinstance(value, _CONTAINERS):
            yield path, _plain(value)
        else:
            yield from leaves(value, path, depth + 1)


def is_instantiation(path: str) -> bool:
    return path.rsplit(".", 1)[-1] in INSTANTIATION_KEYS


def _order(path: str) -> tuple[str, int]:
    """Sibling instantiation keys with ``_target_`` first: it is the one a message names."""
    parent, _, key = path.rpartition(".")
    return parent, INSTANTIATION_KEYS.index(key) if key in INSTANTIATION_KEYS else -1


def problems(tree: Any, reference: Any | None, allowed: frozenset[str]) -> list[tuple[str, str]]:
    """(path, what is wrong) for every breach of the rule by ``tree``.

    Args:
        tree: the config to check (DictConfig or plain containers).
        reference: buol's own composition to compare with (None: no comparison; then every
            string value is checked for a callable).
        allowed: the ``_target_`` values that may appear.
    """
    got = dict(leaves(tree))
    want = dict(leaves(reference)) if reference is not None else None
    found = []
    if want is not None:
        keys = {p for p in got if is_instantiation(p)} | {p for p in want if is_instantiation(p)}
        for path in sorted(keys, key=_order):
            if path not in want:
                found.append((path, f"adds {path}={got[path]!r}"))
            elif path not in got:
                found.append((path, f"removes {path}"))
            elif got[path] != want[path]:
                found.append((path, f"changes {path} to {got[path]!r}"))
    for path, value in got.items():
        if path.endswith("_target_") and value not in allowed:
            found.append((path, f"sets {path}={value!r}, a target no config file of buol names"))
        elif not is_instantiation(path) and names_callable(value):
            if want is None or want.get(path, _MISSING) != value:
                found.append((path, f"sets {path}={value!r}, which names a callable"))
    return found


def check_tree(tree: Any, source: str, hint: str = "") -> None:
    """Raise :class:`ConfigRefused` naming ``source`` if a config read from a file names a
    ``_target_`` that no config file of buol names, or names a callable by another value."""
    found = problems(tree, None, project_targets())
    if found:
        raise ConfigRefused(f"{source} {found[0][1]}: configuration read from a file cannot "
                            f"choose what gets built{hint}")  # fmt: skip

"""Reading a released BUOL file strictly, and writing buol's weights in its layout.

A released file (``front3d.pth``, ``matterport3d.pth`` of ``chtsy/buol``) is a plain
``BUOL.state_dict()`` or ``{start_iter, state_dict, optimizer, lr_scheduler}``; the official
``main.py`` / ``demo.py`` unwrap the latter and load strictly. buol does the same through the
declared key table (``table2d()`` + ``table3d()``): every released key must be a row, every row
must be in the file with its shape, and every tensor of buol's ``Stage3D`` must be filled. Any
difference is one :class:`OfficialWeightsError` naming the key and both shapes. The file is
unpickled weights-only (``buol.safe_load.load_checkpoint``): one that holds code is refused by
the names of the types it would create, before any of it runs.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor

from buol.lit.stage2d import STAGE_KEY
from buol.official.relayout import LAYOUTS
from buol.official.table import Entry
from buol.official.table2d import SOBEL_KEY, sobel_kernel, table2d
from buol.safe_load import CheckpointError, load_checkpoint

WRAPPER_KEY = "start_iter"  # present when the file is a training checkpoint (main.py)
MARKER_KEY = "bb2d.conv1.weight"  # the first tensor of every released BUOL state dict


class OfficialWeightsError(CheckpointError):
    """A released file that does not match the official layout; one line naming the key."""


def official_table(with_3d: bool = True) -> list[Entry]:
    """Every row of the released layout: the 2D network, and (``with_3d``) ``bb3d`` / ``bu3d``.

    Raises:
        OfficialWeightsError: the 3D half of the table is not available in this version.
    """
    rows = table2d()
    if with_3d:
        try:
            from buol.official.table3d import table3d
        except ImportError as err:
            raise OfficialWeightsError(
                f"this buol has no key table of the released 3D network ({err})"
            ) from None
        rows += table3d()
    return rows


def is_released(contents: object) -> bool:
    """Whether loaded checkpoint contents are a released BUOL file rather than a buol one."""
    if not isinstance(contents, Mapping) or STAGE_KEY in contents:
        return False
    if WRAPPER_KEY in contents and isinstance(contents.get("state_dict"), Mapping):
        contents = contents["state_dict"]
    return MARKER_KEY in contents


def unwrap(contents: object, source: str) -> dict[str, Tensor]:
    """The state dict of loaded released contents (unwrapped when ``start_iter`` is present).

    Raises:
        OfficialWeightsError: not a mapping of names to tensors (names the first bad entry).
    """
    if isinstance(contents, Mapping) and WRAPPER_KEY in contents:
        contents = contents.get("state_dict")
    if not isinstance(contents, Mapping):
        raise OfficialWeightsError(
            f"{source}: expected a BUOL state dict or {{start_iter, state_dict, ...}}, "
            f"got {type(contents).__name__}"
        )
    for key, value in contents.items():
        if not isinstance(key, str) or not isinstance(value, Tensor):
            raise OfficialWeightsError(
                f"{source}: entry {key!r} is a {type(value).__name__}, not a tensor"
            )
    return dict(contents)


def read_released(
    path: str | Path, *, option: str = "ckpt_path", trust: bool = False
) -> dict[str, Tensor]:
    """The released state dict of ``path``, loaded weights-only and unwrapped.

    Raises:
        FileNotFoundError, UnsafeCheckpoint, CheckpointError: as ``load_checkpoint``.
        OfficialWeightsError: not a released BUOL file.
    """
    contents = load_checkpoint(path, trust=trust, option=option)
    source = f"{option}={path}"
    if not is_released(contents):
        raise OfficialWeightsError(
            f"{source} is not a released BUOL file (no {MARKER_KEY!r}, no buol stage)"
        )
    return unwrap(contents, source)


def _shape(t: Tensor | torch.Size) -> str:
    return "(" + ", ".join(str(s) for s in (t.shape if isinstance(t, Tensor) else t)) + ")"


@functools.lru_cache(maxsize=1)
def _paper_shapes() -> dict[str, tuple[int, ...]]:
    try:
        from buol.official.table3d import shapes3d
    except ImportError:
        return {}
    return shapes3d()


def official_shape(entry: Entry, buol_shape: torch.Size) -> torch.Size:
    """The released shape of ``entry`` for buol's tensor shape, at any width.

    A MinkowskiEngine kernel is ``(k^3, in, out)``, ``(in, out)`` for a 1^3 stride-1 conv and
    ``(1, in, out)`` for a 1^3 stride-2 one; the stride is not in buol's shape, so the rank of
    the paper-scale row (``table3d.shapes3d``) decides between the two 1^3 forms.
    """
    paper = _paper_shapes().get(entry.official)
    if entry.layout == "me_vector":
        return torch.Size((1, buol_shape[0]))
    if entry.layout == "me_kernel":
        c_out, c_in, k = buol_shape[0], buol_shape[1], buol_shape[2]
        if k == 1 and paper is not None and len(paper) == 2:
            return torch.Size((c_in, c_out))
        return torch.Size((k**3, c_in, c_out))
    if entry.layout == "me_transposed":  # buol (in, out, k, k, k)
        return torch.Size((buol_shape[2] ** 3, buol_shape[0], buol_shape[1]))
    return torch.Size(buol_shape)


def _first(problems: list[str], source: str) -> None:
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise OfficialWeightsError(f"{source}: {problems[0]}{more}")


def check_keys(released: Mapping[str, Tensor], rows: list[Entry], source: str) -> None:
    """Raise naming the first released key that is not a row, or row missing from the file."""
    declared = {e.official for e in rows}
    unexpected = [k for k in released if k not in declared]
    _first([f"unexpected key {k!r} {_shape(released[k])}, not in the released BUOL layout"
            for k in unexpected], source)  # fmt: skip
    _first([f"missing key {e.official!r}" for e in rows if e.official not in released], source)


def to_buol(
    released: Mapping[str, Tensor], target: Mapping[str, Tensor], rows: list[Entry], source: str
) -> dict[str, Tensor]:
    """buol's state dict from a released one, every key and shape checked.

    Args:
        released: the released tensors (``read_released``).
        target: buol's state dict to fill (``Stage3D.state_dict()``); its tensors give the
            shapes and dtypes.
        rows: the key table (``official_table``).
        source: the file or option named in the messages.

    Raises:
        OfficialWeightsError: a missing, unexpected or mis-shaped key (both shapes named), a
            wrong fixed tensor, or a buol tensor no row fills.
    """
    check_keys(released, rows, source)
    out, problems = {}, []
    for entry in rows:
        tensor = released[entry.official]
        if entry.buol is None:
            _check_fixed(entry.official, tensor, source)
            continue
        if entry.buol not in target:
            raise OfficialWeightsError(
                f"{source}: row {entry.official!r} names buol key {entry.buol!r}, which this "
                "model does not have"
            )
        want = target[entry.buol]
        expected = official_shape(entry, want.shape)
        if tensor.shape != expected:
            problems.append(f"key {entry.official!r} has shape {_shape(tensor)}, the official "
                            f"layout has {_shape(expected)} (buol {entry.buol!r} "
                            f"{_shape(want)})")  # fmt: skip
            continue
        value = LAYOUTS[entry.layout][0](tensor, want.shape)
        out[entry.buol] = value.to(want.dtype).reshape(want.shape).contiguous()
    _first(problems, source)
    _first([f"buol key {k!r} {_shape(v)} is filled by no row of the table"
            for k, v in target.items() if k not in out], source)  # fmt: skip
    return out


def _check_fixed(key: str, tensor: Tensor, source: str) -> None:
    if key != SOBEL_KEY:
        raise OfficialWeightsError(f"{source}: key {key!r} has no buol tensor and no check")
    expected = sobel_kernel()
    if tensor.shape != expected.shape or not torch.equal(tensor.float(), expected):
        raise OfficialWeightsError(
            f"{source}: key {key!r} {_shape(tensor)} is not the fixed Sobel kernel "
            f"{_shape(expected)} of the depth loss"
        )


def to_official(state: Mapping[str, Tensor], rows: list[Entry]) -> dict[str, Tensor]:
    """buol's state dict in the released layout (the exporter: the inverse of ``to_buol``).

    Raises:
        KeyError: a row's buol key is not in ``state`` (names it).
    """
    out = {}
    for entry in rows:
        if entry.buol is None:
            out[entry.official] = sobel_kernel()
            continue
        if entry.buol not in state:
            raise KeyError(f"buol key {entry.buol!r} of row {entry.official!r} is not in the state")
        t = state[entry.buol]
        shape = official_shape(entry, t.shape)
        out[entry.official] = LAYOUTS[entry.layout][1](t, shape).contiguous().clone()
    return out

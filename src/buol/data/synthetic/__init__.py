"""The embedded synthetic benchmark "synthetic rooms": procedural indoor scenes written in the
3D-Front format of Dahnert et al., at a CPU-friendly scale (see ``docs/synthetic.md``)."""

from buol.data.synthetic.generate import (
    SyntheticParams,
    ensure_synthetic,
    generate_synthetic,
    read_info,
)

__all__ = ["SyntheticParams", "ensure_synthetic", "generate_synthetic", "read_info"]

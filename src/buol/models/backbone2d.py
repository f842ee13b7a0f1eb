"""ResNet encoder of the 2D model: torchvision ResNet built without weights, res2..res5 out.

ImageNet weights come from a local torchvision state dict (``pretrained=PATH``) or, with
``pretrained=imagenet``, from torchvision's V1 files (``resnet50-19c8e357.pth``, the file the
official code loads), downloaded once into the torch hub cache (``$TORCH_HOME/hub/checkpoints``)
with a progress bar and the hash of the file name checked. Nothing else is ever downloaded.
"""

from __future__ import annotations

from pathlib import Path
from urllib.error import URLError

import torch
import torchvision
from torch import nn

CHANNELS: dict[str, tuple[int, int, int, int]] = {
    "resnet18": (64, 128, 256, 512),
    "resnet34": (64, 128, 256, 512),
    "resnet50": (256, 512, 1024, 2048),
}
IMAGENET = "imagenet"
# torchvision's V1 ImageNet weights, the URLs of model/model2d/resnet.py in chtsy/buol; the
# hex part of each name is the prefix of the file's SHA-256 (checked by torch.hub).
IMAGENET_URLS: dict[str, str] = {
    "resnet18": "https://download.pytorch.org/models/resnet18-5c106cde.pth",
    "resnet34": "https://download.pytorch.org/models/resnet34-333f7ec4.pth",
    "resnet50": "https://download.pytorch.org/models/resnet50-19c8e357.pth",
}


class ImageNetUnavailable(RuntimeError):
    """``pretrained=imagenet`` could not get the file; the message names the local option."""


def imagenet_state_dict(name: str) -> dict[str, torch.Tensor]:
    """torchvision's V1 ImageNet state dict of ResNet ``name``, from the hub cache or downloaded.

    Raises:
        ImageNetUnavailable: offline, or the download failed or had the wrong hash (one line
            naming the URL, the cache path and ``pretrained=PATH``).
    """
    url = IMAGENET_URLS[name]
    filename = url.rsplit("/", 1)[1]
    cached = Path(torch.hub.get_dir()) / "checkpoints" / filename
    try:  # a cached file is read as it is; a download is hashed before it is kept
        return torch.hub.load_state_dict_from_url(
            url, map_location="cpu", progress=True, check_hash=True, weights_only=True
        )
    except (URLError, OSError, RuntimeError) as err:
        reason = " ".join(str(err).split())
        raise ImageNetUnavailable(
            f"pretrained=imagenet: cannot get {url} ({reason}); download it where you can and "
            f"place it at {cached}, or pass model.stage2d.model.pretrained=/path/to/{filename}"
        ) from None


def _load_state_dict(net: nn.Module, path: str | Path, name: str) -> None:
    """Load a torchvision ResNet state dict (a file, or ``"imagenet"``) into ``net``; ``fc.*``
    may be absent (unused here)."""
    if str(path) == IMAGENET:
        path, state = Path(IMAGENET_URLS[name]), imagenet_state_dict(name)
    else:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"pretrained weights for {name} not found: {path} (pretrained=imagenet "
                "downloads torchvision's)"
            )
        state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a torchvision {name} state dict (name -> tensor)")
    expected = net.state_dict()
    missing = sorted(k for k in expected.keys() - state.keys() if not k.startswith("fc."))
    unexpected = sorted(state.keys() - expected.keys())
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    )
    if missing or unexpected or wrong:
        raise ValueError(
            f"{path} does not match torchvision {name}: missing {missing[:5]} "
            f"({len(missing)}), unexpected {unexpected[:5]} ({len(unexpected)}), "
            f"shape mismatch {wrong[:5]} ({len(wrong)})"
        )
    net.load_state_dict(state, strict=False)


class ResNetBackbone(nn.Module):
    """torchvision ResNet without its classifier, output stride 32.

    Args:
        name: ``"resnet18"``, ``"resnet34"`` or ``"resnet50"``.
        pretrained: local path to a torchvision state dict of that ResNet, ``"imagenet"``
            (torchvision's V1 weights through the hub cache), or None for random initialisation.

    Attributes:
        channels: channels of (res2, res3, res4, res5).
    """

    def __init__(self, *, name: str = "resnet18", pretrained: str | Path | None = None) -> None:
        super().__init__()
        if name not in CHANNELS:
            raise ValueError(f"unknown backbone {name!r}; expected one of {sorted(CHANNELS)}")
        net = getattr(torchvision.models, name)(weights=None)
        if pretrained is not None:
            _load_state_dict(net, pretrained, name)
        self.channels = CHANNELS[name]
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layer1, self.layer2, self.layer3, self.layer4 = (
            net.layer1,
            net.layer2,
            net.layer3,
            net.layer4,
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Encode a normalised image.

        Args:
            x: (B, 3, H, W) float32, ImageNet-normalised.

        Returns:
            [res2, res3, res4, res5]: (B, channels[i], ceil(H / 2^(i+2)), ceil(W / 2^(i+2))).
        """
        res2 = self.layer1(self.stem(x))
        res3 = self.layer2(res2)
        res4 = self.layer3(res3)
        return [res2, res3, res4, self.layer4(res4)]

"""The image encoder: ResNet-18 to a 4 x 4 x 256 feature map (CMR's and TTP's)."""

from __future__ import annotations

import contextlib
import copy
import os

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from ttp.geometry.validation import check_tensor

__all__ = ["ResNet18Encoder", "feature_dim"]


class _BasicBlock(nn.Module):
    """torchvision's ``BasicBlock`` (same parameter names, so state dicts load either way)."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


INFERENCE_COPY_TRAIN = (
    "train: this is an inference copy (for_inference folded its encoder's batch norms); train "
    "the original and copy it again"
)


def _fold_batch_norms(trunk: nn.ModuleDict) -> None:
    """Fold every BatchNorm2d of the trunk into the convolution before it (eval statistics),
    in place; the folded norms become identities."""
    trunk["conv1"] = fuse_conv_bn_eval(trunk["conv1"], trunk["bn1"])
    trunk["bn1"] = nn.Identity()
    for block in [m for m in trunk.modules() if isinstance(m, _BasicBlock)]:  # then mutate
        block.conv1, block.bn1 = fuse_conv_bn_eval(block.conv1, block.bn1), nn.Identity()
        block.conv2, block.bn2 = fuse_conv_bn_eval(block.conv2, block.bn2), nn.Identity()
        if block.downsample is not None:
            conv, norm = block.downsample
            block.downsample = nn.Sequential(fuse_conv_bn_eval(conv, norm), nn.Identity())


def _resnet18_trunk(width: int) -> nn.ModuleDict:
    """conv1 ... layer4 of ResNet-18 with base width ``width`` (64 is the standard network)."""
    widths = [width, 2 * width, 4 * width, 8 * width]
    trunk = nn.ModuleDict(
        {
            "conv1": nn.Conv2d(3, width, 7, 2, 3, bias=False),
            "bn1": nn.BatchNorm2d(width),
            "relu": nn.ReLU(inplace=True),
            "maxpool": nn.MaxPool2d(3, 2, 1),
        }
    )
    inplanes = width
    for i, planes in enumerate(widths):
        stride = 1 if i == 0 else 2
        trunk[f"layer{i + 1}"] = nn.Sequential(
            _BasicBlock(inplanes, planes, stride), _BasicBlock(planes, planes)
        )
        inplanes = planes
    for module in trunk.modules():
        if isinstance(module, nn.Conv2d):
            nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
    return trunk


class ResNet18Encoder(nn.Module):
    """ResNet-18's convolutional trunk, then a 3 x 3 convolution to 256 channels, pooled to 4 x 4.

    The trunk is torchvision's ``resnet18`` layer for layer (``conv1`` ... ``layer4``, the same
    parameter names, so its ImageNet state dict loads), defined here because torchvision does
    not import beside every torch build. CMR and TTP take ``layer4``'s output, reduce it to 256
    channels and flatten a 4 x 4 map; the adaptive pooling makes that 4 x 4 for any input size
    from 64 px up (128 px gives it directly from ``layer4``'s stride of 32).

    Args:
        out_channels: channels of the output map (256 in CMR and TTP).
        width: base width of the trunk; 64 is ResNet-18, smaller values (16, 32) give the
            same architecture with fewer channels, for quick runs on a CPU.
        pretrained: ``None`` (random initialisation), or the path of a torchvision
            ``resnet18`` state dict (e.g. ``resnet18-f37072fd.pth``) to load into the trunk
            (``width`` must be 64). Nothing is downloaded.
        output_size: spatial size of the output map (4).

    Example:
        >>> encoder = ResNet18Encoder(width=16)
        >>> encoder(torch.rand(2, 3, 64, 64)).shape
        torch.Size([2, 256, 4, 4])
    """

    #: set on the copies of :meth:`for_inference`: norms folded, channels-last, bfloat16
    #: (class defaults, so that encoders pickled before these existed still load)
    inference_only: bool = False
    channels_last: bool = False
    compute_dtype: torch.dtype | None = None

    def __init__(
        self,
        out_channels: int = 256,
        *,
        width: int = 64,
        pretrained: str | os.PathLike | None = None,
        output_size: int = 4,
    ) -> None:
        super().__init__()
        if width < 1 or out_channels < 1 or output_size < 1:
            raise ValueError(
                f"width, out_channels, output_size: expected positive ints, got {width}, "
                f"{out_channels}, {output_size}"
            )
        self.trunk = _resnet18_trunk(width)
        self.reduce = nn.Sequential(
            nn.Conv2d(8 * width, out_channels, 3, 1, 1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.AdaptiveAvgPool2d(output_size),
        )
        self.out_channels = out_channels
        self.output_size = output_size
        if pretrained is not None:
            if width != 64:
                raise ValueError(f"pretrained: weights need width=64, got width={width}")
            self.load_trunk(pretrained)
        # ImageNet normalisation, applied inside so inputs stay images in [0, 1]
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def load_trunk(self, path: str | os.PathLike) -> None:
        """Load a torchvision ``resnet18`` state dict into the trunk (its ``fc`` is ignored)."""
        state = torch.load(path, map_location="cpu", weights_only=True)
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        missing, unexpected = self.trunk.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"pretrained: {path} is not a resnet18 state dict (missing {missing[:3]}, "
                f"unexpected {unexpected[:3]})"
            )

    @property
    def width(self) -> int:
        """The trunk's base width (``layer1``'s channels; ``layerK`` has ``2^(K-1)`` times it)."""
        return self.trunk["conv1"].out_channels

    def for_inference(
        self, *, channels_last: bool = True, bfloat16: bool = False
    ) -> ResNet18Encoder:
        """A copy for inference only: eval mode, every batch norm folded into its convolution
        (the same function up to rounding), optionally channels-last weights and bfloat16
        arithmetic. The copy cannot be put back in training mode.

        Args:
            channels_last: keep the weights and maps channels-last (NHWC), the layout
                oneDNN's CPU convolutions are fastest in.
            bfloat16: run the convolutions in bfloat16 (``torch.autocast``) and return the
                maps in the input's dtype: about 0.5 % relative error in the output map, and
                faster only on CPUs with bfloat16 instructions (AVX512-BF16, AMX). Needs a
                float32 encoder.

        Returns:
            The new encoder (this one is unchanged). It computes no gradients (an image
            that requires one is a RuntimeError), and its state dict is not the original's
            (the norms are gone, the convolutions have biases): save the original, load it,
            then copy.

        Raises:
            TypeError: a flag that is not a bool.
            ValueError: ``bfloat16`` for an encoder that is not float32, or an encoder that is
                already a copy.

        Example:
            >>> encoder = ResNet18Encoder(width=8).eval()
            >>> fast = encoder.for_inference()
            >>> image = torch.rand(1, 3, 64, 64)
            >>> with torch.no_grad():
            ...     bool(torch.allclose(fast(image), encoder(image), atol=1e-5))
            True
        """
        for name, value in (("channels_last", channels_last), ("bfloat16", bfloat16)):
            if not isinstance(value, bool):
                raise TypeError(f"{name}: expected a bool, got {type(value).__name__}")
        if self.inference_only:
            raise ValueError("for_inference: this encoder is already an inference copy")
        dtype = self.trunk["conv1"].weight.dtype
        if bfloat16 and dtype != torch.float32:
            raise ValueError(f"bfloat16: needs a float32 encoder (autocast), got {dtype}")
        encoder = copy.deepcopy(self).eval()
        with torch.no_grad():
            _fold_batch_norms(encoder.trunk)
        encoder.inference_only = True
        encoder.channels_last = channels_last
        encoder.compute_dtype = torch.bfloat16 if bfloat16 else None
        if channels_last:
            encoder.to(memory_format=torch.channels_last)
        return encoder.requires_grad_(False)

    def train(self, mode: bool = True) -> ResNet18Encoder:
        if mode and self.inference_only:
            raise RuntimeError(INFERENCE_COPY_TRAIN)
        return super().train(mode)

    def _autocast(self, image: torch.Tensor) -> contextlib.AbstractContextManager:
        """bfloat16 autocast on an inference copy that asks for it; otherwise nothing (a
        caller's own autocast stays in force)."""
        if self.compute_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(image.device.type, dtype=self.compute_dtype)

    def _trunk(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        check_tensor(image, "image", (None, 3, None, None))
        if self.inference_only and torch.is_grad_enabled() and image.requires_grad:
            # its backward would run oneDNN's channels-last convolution backward, which with
            # few channels corrupted the heap with one thread (torch 2.13)
            raise RuntimeError(
                "image: an inference copy (for_inference) computes no gradients; for a "
                "gradient to the image use the original model"
            )
        x = (image - self.mean) / self.std
        # training: contiguous NCHW, since oneDNN's CPU convolution backward on channels-last
        # inputs with few channels corrupted the heap with one thread (torch 2.13;
        # tests/models/test_encoder.py)
        layout = torch.channels_last if self.channels_last else torch.contiguous_format
        x = x.contiguous(memory_format=layout)
        for name in ("conv1", "bn1", "relu", "maxpool"):
            x = self.trunk[name](x)
        features = {}
        for name in ("layer1", "layer2", "layer3", "layer4"):
            x = features[name] = self.trunk[name](x)
        return features

    def trunk_features(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """The trunk's maps: ``"layer1"`` ... ``"layer4"``, strides 4, 8, 16 and 32.

        Args:
            image: (B, 3, H, W) images in [0, 1].

        Returns:
            The maps by layer name, ``(B, 2^(K-1) width, H / 2^(K+1), W / 2^(K+1))``, in the
            image's dtype.
        """
        with self._autocast(image):
            features = self._trunk(image)
        return {name: x.to(image.dtype) for name, x in features.items()}

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) images in [0, 1] -> (B, out_channels, output_size, output_size)."""
        with self._autocast(image):
            out = self.reduce(self._trunk(image)["layer4"])
        return out.to(image.dtype).contiguous()


def feature_dim(encoder: nn.Module) -> int:
    """The flattened size of an encoder's output map, ``out_channels * output_size ** 2``:
    the input size of the heads that flatten it (TTP's linear head, CMR's).

    Args:
        encoder: a module with ``out_channels`` and ``output_size`` attributes, such as
            :class:`ResNet18Encoder`.

    Returns:
        The number of features per image.

    Raises:
        TypeError: the encoder lacks either attribute.

    Example:
        >>> feature_dim(ResNet18Encoder(width=4))
        4096
    """
    try:
        return int(encoder.out_channels) * int(encoder.output_size) ** 2
    except AttributeError:
        raise TypeError(
            "encoder: expected a module with out_channels and output_size attributes (such "
            f"as ResNet18Encoder), got {type(encoder).__name__}"
        ) from None

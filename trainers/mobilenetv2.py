"""MobileNetV2 backbone (Sandler et al., 2018) with torchvision's parameter names, so a torchvision state dict
loads without torchvision (:func:`load_torchvision_weights`; weights are never downloaded).

``output_stride`` 16 or 8 makes the later strided stages dilated (DeepLab style); parameter shapes do not
change, so the same weights load for every output stride.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

__all__ = ["MobileNetV2", "load_torchvision_weights", "make_divisible", "INVERTED_RESIDUAL_SETTING"]

# t (expansion), c (output channels), n (repeats), s (stride of the first repeat); paper Table 2.
INVERTED_RESIDUAL_SETTING = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)

# Index in ``features`` of the last block of each named stage (features.0 is the stem conv).
_STAGE_ENDS = {"s2": 1, "s4": 3, "s8": 6, "s16": 13, "out": 18}


def make_divisible(v: float, divisor: int = 8, min_value: int | None = None) -> int:
    """Round a channel count to a multiple of ``divisor`` (never more than 10 % below ``v``), as torchvision.

    Example: ``make_divisible(32 * 0.75)  # 24``.
    """
    if min_value is None:
        min_value = divisor
    new_v = max(min_value, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


def _conv_bn_act(inp: int, oup: int, kernel: int = 3, stride: int = 1, groups: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv-BN-ReLU6 as a Sequential (children 0, 1, 2), like torchvision's Conv2dNormActivation."""
    padding = (kernel - 1) // 2 * dilation
    return nn.Sequential(
        nn.Conv2d(inp, oup, kernel, stride, padding, dilation=dilation, groups=groups, bias=False),
        nn.BatchNorm2d(oup),
        nn.ReLU6(inplace=True),
    )


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expansion (if t > 1), 3x3 depthwise, 1x1 linear projection; residual when shapes agree.

    Example: ``blk = InvertedResidual(16, 24, stride=2, expand_ratio=6)``.
    """

    def __init__(self, inp: int, oup: int, stride: int, expand_ratio: int, dilation: int = 1):
        super().__init__()
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride}")
        self.stride = stride
        self.use_res_connect = stride == 1 and inp == oup
        hidden = int(round(inp * expand_ratio))
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(_conv_bn_act(inp, hidden, kernel=1))
        layers += [
            _conv_bn_act(hidden, hidden, kernel=3, stride=stride, groups=hidden, dilation=dilation),
            nn.Conv2d(hidden, oup, 1, 1, 0, bias=False),
            nn.BatchNorm2d(oup),
        ]
        self.conv = nn.Sequential(*layers)
        self.out_channels = oup

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block. Example: ``InvertedResidual(24, 24, 1, 6)(torch.zeros(1, 24, 8, 8))``."""
        return x + self.conv(x) if self.use_res_connect else self.conv(x)


class MobileNetV2(nn.Module):
    """MobileNetV2 with torchvision's parameter names, optional dilation and multi-scale features.

    Example::

        net = MobileNetV2(output_stride=8)
        feats = net.forward_features(torch.zeros(1, 3, 128, 128))
        feats["out"].shape  # (1, 1280, 16, 16)
    """

    def __init__(self, width_mult: float = 1.0, output_stride: int = 32, num_classes: int | None = None):
        super().__init__()
        if output_stride not in (8, 16, 32):
            raise ValueError(f"output_stride must be 8, 16 or 32, got {output_stride}")
        if width_mult <= 0:
            raise ValueError(f"width_mult must be positive, got {width_mult}")
        self.width_mult = float(width_mult)
        self.output_stride = int(output_stride)
        input_channel = make_divisible(32 * width_mult)
        self.last_channel = make_divisible(1280 * max(1.0, width_mult))

        features: list[nn.Module] = [_conv_bn_act(3, input_channel, stride=2)]
        strides = [2]
        current_stride, rate = 2, 1
        for t, c, n, s in INVERTED_RESIDUAL_SETTING:
            out_c = make_divisible(c * width_mult)
            for i in range(n):
                stride = s if i == 0 else 1
                if stride > 1 and current_stride * stride > output_stride:
                    # DeepLab: keep the resolution, dilate this block's successors instead.
                    block_stride, block_rate = 1, rate
                    rate *= stride
                else:
                    block_stride, block_rate = stride, rate
                    current_stride *= stride
                features.append(InvertedResidual(input_channel, out_c, block_stride, t, dilation=block_rate))
                strides.append(current_stride)
                input_channel = out_c
        features.append(_conv_bn_act(input_channel, self.last_channel, kernel=1))
        strides.append(current_stride)
        self.features = nn.Sequential(*features)

        def channels(idx: int) -> int:
            block = self.features[idx]
            return block.out_channels if isinstance(block, InvertedResidual) else block[0].out_channels

        self.out_channels = {k: channels(i) for k, i in _STAGE_ENDS.items()}
        self.strides = {k: strides[i] for k, i in _STAGE_ENDS.items()}
        self.num_classes = num_classes
        if num_classes is not None:
            self.classifier = nn.Sequential(nn.Dropout(p=0.2), nn.Linear(self.last_channel, int(num_classes)))
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0, 0.01)
                nn.init.zeros_(m.bias)

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Feature maps after each stage: ``{"s2", "s4", "s8", "s16", "out"}`` (see the class docstring).

        Example: ``net.forward_features(torch.zeros(2, 3, 64, 64))["s8"].shape  # (2, 32, 8, 8)``.
        """
        out = {}
        names = {i: k for k, i in _STAGE_ENDS.items()}
        for i, block in enumerate(self.features):
            x = block(x)
            if i in names:
                out[names[i]] = x
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Pooled logits (B, num_classes) with a classifier, else the final map (B, last_channel, h, w).

        Example: ``MobileNetV2(num_classes=10)(torch.zeros(1, 3, 96, 96)).shape  # (1, 10)``.
        """
        x = self.features(x)
        if self.num_classes is None:
            return x
        x = nn.functional.adaptive_avg_pool2d(x, (1, 1)).flatten(1)
        return self.classifier(x)


def _unwrap_state_dict(obj, path) -> dict:
    if isinstance(obj, nn.Module):
        return obj.state_dict()
    if isinstance(obj, dict):
        for key in ("state_dict", "model", "model_state_dict"):
            inner = obj.get(key)
            if isinstance(inner, dict) and any(isinstance(v, torch.Tensor) for v in inner.values()):
                return inner
        return obj
    raise ValueError(f"{path}: expected a MobileNetV2 state dict, got {type(obj).__name__}")


def load_torchvision_weights(model: MobileNetV2, path) -> tuple[list[str], list[str]]:
    """Load a torchvision MobileNetV2 state-dict file into ``model``; returns ``(missing, unexpected)`` keys.

    Example: ``missing, unexpected = load_torchvision_weights(MobileNetV2(), "mobilenet_v2-b0353104.pth")``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MobileNetV2 weights file not found: {path} (weights are never downloaded; "
                                "save a torchvision mobilenet_v2 state dict to this path first)")
    try:
        obj = torch.load(path, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - re-raised with the path
        raise ValueError(f"{path}: cannot read weights file ({exc})") from exc
    sd = _unwrap_state_dict(obj, path)
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}
    own = model.state_dict()
    filtered = {}
    for key, value in sd.items():
        if key.startswith("classifier.") and (key not in own or own[key].shape != value.shape):
            continue
        if key in own and own[key].shape != value.shape:
            raise ValueError(f"{path}: shape mismatch for '{key}': file {tuple(value.shape)}, model "
                             f"{tuple(own[key].shape)} (another width_mult?)")
        filtered[key] = value
    result = model.load_state_dict(filtered, strict=False)
    return list(result.missing_keys), list(result.unexpected_keys)

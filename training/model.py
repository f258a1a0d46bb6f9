"""RoNIN-style ResNet1D velocity network.

Layout (RoNIN "ResNet" variant, Yan et al. 2020):

  stem    conv1d k7 s2 -> BN -> ReLU -> max-pool k3 s2
  stage 1 2 basic blocks,  64 channels, stride 1
  stage 2 2 basic blocks, 128 channels, stride 2
  stage 3 2 basic blocks, 256 channels, stride 2
  stage 4 2 basic blocks, 512 channels, stride 2
  head    conv1d k1 (transition) -> BN -> flatten -> FC -> ReLU -> dropout
          -> FC -> ReLU -> dropout -> FC -> 2

All channel counts (stages, transition, FC) are multiplied by `width`. `norm = "group"` puts
GroupNorm where BN is (RIO's choice, Cao et al. 2022): its statistics are the window's own, so
the network answers the same for a window alone or in any batch, and test-time training
(`rio_ttt.py`) can adapt it on a few windows without batch statistics to drift.

Input  [B, 6, T]  (acc xyz, gyr xyz in the HACF or heading frame, T = window, 64 by default)
Output [B, 2]     planar velocity in m/s, in the same frame as the input.
"""

from __future__ import annotations

import math

import torch
from torch import nn

STAGE_CHANNELS = (64, 128, 256, 512)
STAGE_STRIDES = (1, 2, 2, 2)
BLOCKS_PER_STAGE = 2
TRANSITION_CHANNELS = 128
FC_DIM = 512
IN_CHANNELS = 6
OUT_DIM = 2
NORMS = ("batch", "group")
# GroupNorm: at most this many groups, and at least 2 channels in each.
MAX_GROUPS = 32


def norm_layer(channels: int, norm: str) -> nn.Module:
    """BatchNorm1d, or GroupNorm with the most groups (up to 32) that divide `channels` and
    leave at least 2 channels in each."""
    if norm == "batch":
        return nn.BatchNorm1d(channels)
    if norm == "group":
        groups = next(g for g in range(min(MAX_GROUPS, max(1, channels // 2)), 0, -1)
                      if channels % g == 0)
        return nn.GroupNorm(groups, channels)
    raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")


def _scaled(channels: int, width: float) -> int:
    return max(1, int(round(channels * width)))


def _conv_out_len(length: int, kernel: int, stride: int, padding: int) -> int:
    return (length + 2 * padding - kernel) // stride + 1


class BasicBlock1D(nn.Module):
    """Two k3 convolutions with BN and an identity (or 1x1 projection) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, norm: str = "batch") -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = norm_layer(out_ch, norm)
        self.conv2 = nn.Conv1d(out_ch, out_ch, 3, stride=1, padding=1, bias=False)
        self.bn2 = norm_layer(out_ch, norm)
        self.relu = nn.ReLU(inplace=True)
        if stride != 1 or in_ch != out_ch:
            self.shortcut = nn.Sequential(
                nn.Conv1d(in_ch, out_ch, 1, stride=stride, bias=False),
                norm_layer(out_ch, norm),
            )
        else:
            self.shortcut = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + self.shortcut(x))


class ResNet1D(nn.Module):
    def __init__(self, window: int = 64, width: float = 1.0, dropout: float = 0.5,
                 norm: str = "batch") -> None:
        super().__init__()
        if window < 8:
            raise ValueError(f"window must be at least 8 samples, got {window}")
        if not (width > 0):
            raise ValueError(f"width must be > 0, got {width}")
        if norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
        self.window = int(window)
        self.width = float(width)
        self.dropout_p = float(dropout)
        self.norm = norm

        chans = [_scaled(c, width) for c in STAGE_CHANNELS]
        self.stem = nn.Sequential(
            nn.Conv1d(IN_CHANNELS, chans[0], 7, stride=2, padding=3, bias=False),
            norm_layer(chans[0], norm),
            nn.ReLU(inplace=True),
            nn.MaxPool1d(3, stride=2, padding=1),
        )
        length = _conv_out_len(self.window, 7, 2, 3)
        length = _conv_out_len(length, 3, 2, 1)

        stages = []
        in_ch = chans[0]
        for out_ch, stride in zip(chans, STAGE_STRIDES):
            blocks = []
            for b in range(BLOCKS_PER_STAGE):
                blocks.append(BasicBlock1D(in_ch, out_ch, stride if b == 0 else 1, norm))
                in_ch = out_ch
            stages.append(nn.Sequential(*blocks))
            length = _conv_out_len(length, 3, stride, 1)
        self.stages = nn.Sequential(*stages)
        self.feature_len = length

        trans = _scaled(TRANSITION_CHANNELS, width)
        fc = _scaled(FC_DIM, width)
        self.transition = nn.Sequential(
            nn.Conv1d(in_ch, trans, 1, bias=False),
            norm_layer(trans, norm),
        )
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(trans * length, fc),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(fc, fc),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(fc, OUT_DIM),
        )
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv1d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm1d, nn.GroupNorm)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5))
                bound = 1.0 / math.sqrt(m.in_features)
                nn.init.uniform_(m.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)
        x = self.stages(x)
        x = self.transition(x)
        return self.head(x)

    def config(self) -> dict:
        return {"window": self.window, "width": self.width, "dropout": self.dropout_p,
                "norm": self.norm}


def build_model(config: dict) -> ResNet1D:
    return ResNet1D(
        window=int(config["window"]),
        width=float(config["width"]),
        dropout=float(config.get("dropout", 0.5)),
        norm=str(config.get("norm", "batch")),
    )


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Print the layout and parameter count of the network.")
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--window", type=int, default=64)
    ap.add_argument("--norm", choices=NORMS, default="batch")
    a = ap.parse_args()
    m = ResNet1D(window=a.window, width=a.width, norm=a.norm)
    print(m)
    print(f"parameters: {parameter_count(m)}")

"""Small convolution blocks shared by the MVSFormer modules.

Every block is ``conv -> norm -> activation`` with the submodules named ``conv`` and
``norm``; the activation has no parameters. BatchNorm uses PyTorch's defaults (eps 1e-5,
momentum 0.1), as the official code does.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def swish(x: torch.Tensor) -> torch.Tensor:
    """x * sigmoid(x), written out as the official ``Swish`` module computes it."""
    return x * torch.sigmoid(x)


_ACTIVATIONS = {
    "leaky_relu": lambda x: F.leaky_relu(x, 0.1, inplace=True),
    "relu": lambda x: F.relu(x, inplace=True),
    "swish": swish,
    "gelu": F.gelu,
    "sigmoid": torch.sigmoid,
    "none": lambda x: x,
}


class ConvBnAct(nn.Module):
    """2D convolution, BatchNorm2d, activation (``leaky_relu`` slope 0.1, ``relu``, ``swish``, ``gelu``)."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, padding: int | None = None,
                 act: str = "relu", conv_bias: bool = False):
        super().__init__()
        padding = kernel // 2 if padding is None else padding
        self.conv = nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=padding, bias=conv_bias)
        self.norm = nn.BatchNorm2d(out_ch)
        self.act = _ACTIVATIONS[act]
        self.act_name = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))  # B,C_in,H,W -> B,C_out,H/stride,W/stride

    def extra_repr(self) -> str:
        return f"act={self.act_name}"


class DeconvBnAct(nn.Module):
    """2D transposed convolution (kernel 4, stride 2, padding 1: doubles H and W), BatchNorm2d, activation."""

    def __init__(self, in_ch: int, out_ch: int, act: str = "gelu"):
        super().__init__()
        self.conv = nn.ConvTranspose2d(in_ch, out_ch, 4, stride=2, padding=1)
        self.norm = nn.BatchNorm2d(out_ch)
        self.act = _ACTIVATIONS[act]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))  # B,C_in,H,W -> B,C_out,2H,2W


class Conv3dBnReLU(nn.Module):
    """3D convolution (kernel 3, padding 1, no bias), BatchNorm3d, ReLU."""

    def __init__(self, in_ch: int, out_ch: int, stride: int | tuple[int, int, int] = 1):
        super().__init__()
        self.conv = nn.Conv3d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm = nn.BatchNorm3d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.norm(self.conv(x)), inplace=True)  # B,C_in,D,H,W -> B,C_out,D/s,H/s,W/s


class Deconv3dBnReLU(nn.Module):
    """3D transposed convolution (kernel 3, padding 1, no bias) that doubles the strided axes, BatchNorm3d, ReLU."""

    def __init__(self, in_ch: int, out_ch: int, stride: tuple[int, int, int] = (2, 2, 2)):
        super().__init__()
        output_padding = tuple(s - 1 for s in stride)
        self.conv = nn.ConvTranspose3d(in_ch, out_ch, 3, stride=stride, padding=1, output_padding=output_padding,
                                       bias=False)
        self.norm = nn.BatchNorm3d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.norm(self.conv(x)), inplace=True)  # B,C_in,D,H,W -> B,C_out,D*s,H*s,W*s

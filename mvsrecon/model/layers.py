"""Small convolution blocks shared by the MVSFormer modules.

Every block is ``conv -> norm -> activation`` with the submodules named ``conv`` and
``norm``; the activation has no parameters. BatchNorm uses PyTorch's defaults (eps 1e-5,
momentum 0.1), as the official code does.

3D inference fast path: with batch 1, PyTorch's CPU heuristic sends these 3D convs to its
slow im2col kernel (it tests N*C*D*H > 20480). In eval mode without gradients on a CPU
float32 input the 3D blocks instead call oneDNN directly on channels-last-3d tensors, with
the BatchNorm folded into the conv and the ReLU fused (5-15x faster; results agree to
float32 rounding). ``FAST_3D`` switches it off.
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


FAST_3D = True


def _fast_3d_ok(x: torch.Tensor, module: nn.Module) -> bool:
    return (FAST_3D and not module.training and not torch.is_grad_enabled() and x.device.type == "cpu"
            and x.dtype == torch.float32 and x.dim() == 5 and torch.backends.mkldnn.is_available()
            and hasattr(torch.ops, "mkldnn") and hasattr(torch.ops.mkldnn, "_convolution_pointwise"))


def _folded(conv_weight: torch.Tensor, norm: nn.BatchNorm3d, out_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight and bias with an eval-mode BatchNorm folded in (``out_dim``: the weight's output-channel axis)."""
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)  # C_out
    shape = [1] * conv_weight.dim()
    shape[out_dim] = -1
    return conv_weight * scale.reshape(shape), norm.bias - norm.running_mean * scale


def channels_last_3d(x: torch.Tensor) -> torch.Tensor:
    """(B,C,D,H,W) in channels-last-3d memory order (same shape)."""
    return x.contiguous(memory_format=torch.channels_last_3d)


def conv3d_fast(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride, padding,
                act: str = "none") -> torch.Tensor:
    """oneDNN 3D conv (+ fused ``relu``) on a channels-last-3d input; dilation 1, groups 1."""
    stride = [stride] * 3 if isinstance(stride, int) else list(stride)
    padding = [padding] * 3 if isinstance(padding, int) else list(padding)
    return torch.ops.mkldnn._convolution_pointwise(channels_last_3d(x), weight, bias, padding, stride, [1, 1, 1],
                                                   1, act, [], None)


class Conv3dBnReLU(nn.Module):
    """3D convolution (kernel 3, padding 1, no bias), BatchNorm3d, ReLU."""

    def __init__(self, in_ch: int, out_ch: int, stride: int | tuple[int, int, int] = 1):
        super().__init__()
        self.conv = nn.Conv3d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm = nn.BatchNorm3d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _fast_3d_ok(x, self):
            w, b = _folded(self.conv.weight, self.norm, 0)
            return conv3d_fast(x, w, b, self.conv.stride, self.conv.padding, "relu")  # B,C_out,D/s,H/s,W/s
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
        if _fast_3d_ok(x, self):
            w, b = _folded(self.conv.weight, self.norm, 1)
            c = self.conv
            return torch.ops.mkldnn._convolution_transpose_pointwise(
                channels_last_3d(x), w, b, list(c.padding), list(c.output_padding), list(c.stride), [1, 1, 1], 1,
                "relu", [], None)  # B,C_out,D*s,H*s,W*s
        return F.relu(self.norm(self.conv(x)), inplace=True)  # B,C_in,D,H,W -> B,C_out,D*s,H*s,W*s

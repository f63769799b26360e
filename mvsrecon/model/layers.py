"""Small convolution blocks shared by the MVSFormer modules.

Every block is ``conv -> norm -> activation`` with the submodules named ``conv`` and
``norm``; the activation has no parameters. BatchNorm uses PyTorch's defaults (eps 1e-5,
momentum 0.1), as the official code does.

CPU inference fast path (eval mode, no gradients, float32 on CPU; ``FAST_PATH`` switches it
off): the blocks call oneDNN directly with the BatchNorm folded into the conv weights and
the activation fused, so conv, norm and activation are one pass over the output. For the
3D U-Nets this matters most: with batch 1, PyTorch's own heuristic sends their convs to its
slow im2col kernel (it tests N*C*D*H > 20480). Results agree with the plain modules to
float32 rounding.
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
# our activation -> oneDNN post-op (attr, scalars, algorithm) of mkldnn::_convolution_pointwise
_ONEDNN_ACT = {
    "leaky_relu": ("leaky_relu", [0.1], None), "relu": ("relu", [], None), "swish": ("swish", [], None),
    "gelu": ("gelu", [], "none"), "sigmoid": ("sigmoid", [], None), "none": ("none", [], None),
}

FAST_PATH = True


def fast_path_ok(x: torch.Tensor, module: nn.Module) -> bool:
    """True when ``module`` may run through oneDNN directly (CPU float32 inference)."""
    return (FAST_PATH and not module.training and not torch.is_grad_enabled() and x.device.type == "cpu"
            and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
            and torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise"))


def fold_batchnorm(weight: torch.Tensor, bias: torch.Tensor | None, norm: nn.Module,
                   out_dim: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight and bias with an eval-mode BatchNorm folded in (``out_dim``: the weight's output-channel axis)."""
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)  # C_out
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    shift = norm.bias - norm.running_mean * scale if bias is None else norm.bias + (bias - norm.running_mean) * scale
    return weight * scale.reshape(shape), shift


def conv_fast(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, conv: nn.Module,
              act: str = "none") -> torch.Tensor:
    """oneDNN (transposed) convolution with ``conv``'s geometry and a fused activation."""
    attr, scalars, algorithm = _ONEDNN_ACT[act]
    if isinstance(conv, (nn.ConvTranspose2d, nn.ConvTranspose3d)):
        return torch.ops.mkldnn._convolution_transpose_pointwise(
            x, weight, bias, list(conv.padding), list(conv.output_padding), list(conv.stride), list(conv.dilation),
            conv.groups, attr, scalars, algorithm)
    return torch.ops.mkldnn._convolution_pointwise(x, weight, bias, list(conv.padding), list(conv.stride),
                                                   list(conv.dilation), conv.groups, attr, scalars, algorithm)


def conv_add_(out: torch.Tensor, x: torch.Tensor, conv: nn.Conv2d) -> torch.Tensor:
    """``out += conv(x)`` in one oneDNN pass when the fast path applies (returns ``out``)."""
    if fast_path_ok(x, conv) and out.dtype == torch.float32:
        return torch.ops.mkldnn._convolution_pointwise_.binary(
            out, x, conv.weight, conv.bias, list(conv.padding), list(conv.stride), list(conv.dilation), conv.groups,
            "add", None, None, [], None)
    return out.add_(conv(x))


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
        if fast_path_ok(x, self):
            w, b = fold_batchnorm(self.conv.weight, self.conv.bias, self.norm)
            return conv_fast(x, w, b, self.conv, self.act_name)  # B,C_out,H/stride,W/stride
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
        self.act_name = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if fast_path_ok(x, self):
            w, b = fold_batchnorm(self.conv.weight, self.conv.bias, self.norm, out_dim=1)
            return conv_fast(x, w, b, self.conv, self.act_name)  # B,C_out,2H,2W
        return self.act(self.norm(self.conv(x)))  # B,C_in,H,W -> B,C_out,2H,2W


def channels_last_3d(x: torch.Tensor) -> torch.Tensor:
    """(B,C,D,H,W) in channels-last-3d memory order (same shape)."""
    return x.contiguous(memory_format=torch.channels_last_3d)


class Conv3dBnReLU(nn.Module):
    """3D convolution (kernel 3, padding 1, no bias), BatchNorm3d, ReLU."""

    def __init__(self, in_ch: int, out_ch: int, stride: int | tuple[int, int, int] = 1):
        super().__init__()
        self.conv = nn.Conv3d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm = nn.BatchNorm3d(out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if fast_path_ok(x, self):
            w, b = fold_batchnorm(self.conv.weight, None, self.norm)
            return conv_fast(channels_last_3d(x), w, b, self.conv, "relu")  # B,C_out,D/s,H/s,W/s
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
        if fast_path_ok(x, self):
            w, b = fold_batchnorm(self.conv.weight, None, self.norm, out_dim=1)
            return conv_fast(channels_last_3d(x), w, b, self.conv, "relu")  # B,C_out,D*s,H*s,W*s
        return F.relu(self.norm(self.conv(x)), inplace=True)  # B,C_in,D,H,W -> B,C_out,D*s,H*s,W*s

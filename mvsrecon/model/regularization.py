"""3D U-Nets that turn the fused cost volume (B,G,D,H,W) into depth logits (B,D,H,W).

``CostUNet3D(strided_depth=True)`` halves D, H and W three times (stages with 32 and 16
hypotheses) and ends with a 3x3x3 conv without bias; ``strided_depth=False`` halves only
H and W (stages with 8 and 4 hypotheses) and ends with a 1x1x1 conv with bias. H and W
must be multiples of 8, and so must D when it is strided.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from .layers import Conv3dBnReLU, Deconv3dBnReLU, channels_last_3d, conv_fast, fast_path_ok


def _add(x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
    """x + skip, in place when no gradient is recorded (x is a ReLU output autograd may need);
    with gradients the skip is cast to x's dtype first, as the official training code adds it
    under autocast."""
    return x.add_(skip) if not torch.is_grad_enabled() else x + skip.to(x.dtype)


class EncoderLevel(nn.Module):
    """Strided conv (``down``) then a conv at the new resolution (``conv``)."""

    def __init__(self, in_ch: int, out_ch: int, stride):
        super().__init__()
        self.down = Conv3dBnReLU(in_ch, out_ch, stride=stride)
        self.conv = Conv3dBnReLU(out_ch, out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.down(x))  # B,C_in,D,H,W -> B,C_out,D/s,H/2,W/2


class CostUNet3D(nn.Module):
    """Three-level 3D U-Net with additive skips: (B,G,D,H,W) -> logits (B,D,H,W)."""

    def __init__(self, in_ch: int = 8, base: int = 8, strided_depth: bool = True):
        super().__init__()
        stride = (2, 2, 2) if strided_depth else (1, 2, 2)
        self.enc1 = EncoderLevel(in_ch, base * 2, stride)
        self.enc2 = EncoderLevel(base * 2, base * 4, stride)
        self.enc3 = EncoderLevel(base * 4, base * 8, stride)
        self.up3 = Deconv3dBnReLU(base * 8, base * 4, stride)
        self.up2 = Deconv3dBnReLU(base * 4, base * 2, stride)
        self.up1 = Deconv3dBnReLU(base * 2, base, stride)
        if in_ch != base:
            raise ValueError("the official U-Nets only have an identity input skip (in_ch == base)")
        if strided_depth:
            self.to_logits = nn.Conv3d(base, 1, 3, padding=1, bias=False)
        else:
            self.to_logits = nn.Conv3d(base, 1, 1)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        fast = fast_path_ok(volume, self)
        if fast:
            volume = channels_last_3d(volume)  # B,8,D,H,W (channels-last memory order)
        skip1 = self.enc1(volume)  # B,16,D/s,H/2,W/2
        skip2 = self.enc2(skip1)  # B,32,D/s²,H/4,W/4
        x = self.enc3(skip2)  # B,64,D/s³,H/8,W/8
        x = _add(self.up3(x), skip2)  # B,32,D/s²,H/4,W/4
        del skip2
        x = _add(self.up2(x), skip1)  # B,16,D/s,H/2,W/2
        del skip1
        x = _add(self.up1(x), volume)  # B,8,D,H,W
        if fast:
            c = self.to_logits
            return conv_fast(x, c.weight, c.bias, c, "none").squeeze(1).contiguous()  # B,D,H,W
        return self.to_logits(x).squeeze(1)  # B,D,H,W

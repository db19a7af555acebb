"""Small depthwise-separable U-Net (torch) for module and row-area segmentation.

Why this shape (DESIGN.md "Stack facts"): a plain 4-level base-16 U-Net at 480x272 takes
178 ms on 2 onnxruntime threads; depthwise-separable convolutions with a stride-2 stem and
the mask predicted at 1/2 of the input resolution take ~3 ms, so the latency budget is met
by design. The encoder has 4 levels (1/2, 1/4, 1/8, 1/16 of the input); the decoder goes
back up to 1/2 (``out_stride=2``) or to the input resolution (``out_stride=1``).

At 23 m a module is only ~5x11 cells of the 1/2-resolution grid, too coarse to keep the
label-erosion gaps between neighbours; ``head="shuffle"`` predicts the full-resolution mask
from the 1/2-resolution features by a sub-pixel head (a 3x3 conv to 4 channels + depth-to-
space): full-resolution output for almost the cost of ``out_stride=2`` (``out_stride=1``
with ``head="conv"`` adds a full-resolution DSConv stage, ~3x the inference time).
"""

from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F


class DSConv(nn.Module):
    """Depthwise 3x3 (optionally strided) + pointwise 1x1, each with BN + ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.dw = nn.Conv2d(c_in, c_in, 3, stride, 1, groups=c_in, bias=False)
        self.bn1 = nn.BatchNorm2d(c_in)
        self.pw = nn.Conv2d(c_in, c_out, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.bn1(self.dw(x)), inplace=True)
        return F.relu(self.bn2(self.pw(x)), inplace=True)


class DSUNet(nn.Module):
    """Depthwise-separable U-Net; returns logits (N, 1, H/out_stride, W/out_stride).

    Parameters
    ----------
    base : channels of the first level; level k has base * 2**k (k = 0..levels-1)
    levels : encoder levels (the input must be divisible by 2**levels)
    out_stride : 2 (mask at half the input resolution) or 1
    head : "conv" (1x1 conv; with out_stride 1 after a full-resolution DSConv stage) or
        "shuffle" (out_stride 1 only: 3x3 conv to 4 channels at 1/2 resolution, depth-to-space)
    """

    def __init__(self, base: int = 16, levels: int = 4, out_stride: int = 2, head: str = "conv") -> None:
        super().__init__()
        if out_stride not in (1, 2):
            raise ValueError(f"out_stride = {out_stride} must be 1 or 2")
        if head not in ("conv", "shuffle") or (head == "shuffle" and out_stride != 1):
            raise ValueError(f"head = {head!r} must be 'conv' or 'shuffle' (shuffle needs out_stride 1)")
        self.levels, self.out_stride, self.head_kind = levels, out_stride, head
        ch = [base * 2 ** k for k in range(levels)]
        self.stem = nn.Sequential(nn.Conv2d(3, ch[0], 3, 2, 1, bias=False), nn.BatchNorm2d(ch[0]),
                                  nn.ReLU(inplace=True))
        self.enc0 = DSConv(ch[0], ch[0])
        self.down = nn.ModuleList([nn.Sequential(DSConv(ch[k - 1], ch[k], stride=2), DSConv(ch[k], ch[k]))
                                   for k in range(1, levels)])
        self.up = nn.ModuleList([DSConv(ch[k] + ch[k - 1], ch[k - 1]) for k in range(levels - 1, 0, -1)])
        if head == "shuffle":
            self.head = nn.Sequential(nn.Conv2d(ch[0], 4, 3, 1, 1), nn.PixelShuffle(2))
            return
        if out_stride == 1:
            self.full = DSConv(ch[0] + 3, ch[0])
        self.head = nn.Conv2d(ch[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        inp = x
        x = self.enc0(self.stem(x))
        skips = [x]
        for d in self.down:
            x = d(x)
            skips.append(x)
        for k, u in enumerate(self.up):
            skip = skips[-2 - k]
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
            x = u(torch.cat([x, skip], 1))
        if self.out_stride == 1 and self.head_kind == "conv":
            x = F.interpolate(x, size=inp.shape[-2:], mode="nearest")
            x = self.full(torch.cat([x, inp], 1))
        return self.head(x)


class WithSigmoid(nn.Module):
    """Export wrapper: the ONNX output is a probability, as the runtime expects."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(x))


def export_onnx(net: nn.Module, path: str, input_wh: tuple[int, int]) -> None:
    """Export `net` (+ sigmoid) to ONNX with input "image" (1,3,H,W) and output "mask".

    The export traces at `input_wh`; :func:`inspector.train.dynamic.make_file_size_dynamic` then
    makes H and W symbolic (any multiple of 16; `input_wh` stays the default size in the
    model's metadata), with outputs bit-identical at `input_wh`.
    """
    from inspector.train.dynamic import make_file_size_dynamic

    net = WithSigmoid(net).eval()
    dummy = torch.zeros(1, 3, input_wh[1], input_wh[0])
    torch.onnx.export(net, (dummy,), path, input_names=["image"], output_names=["mask"],
                      opset_version=17, dynamo=False)
    make_file_size_dynamic(path, path)

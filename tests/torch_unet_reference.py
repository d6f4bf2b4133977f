"""A torch implementation of the Pano3D UNet with the original's module tree and key names.

Written from the architecture in DESIGN.md §4 and the structure of the calibration
repo's ``depth_estimation/omnidepth/unet/model.py`` (independent code, no copy):
``enc`` / ``down`` / ``bottleneck`` / ``up`` / ``skip`` / ``dec`` ModuleDicts and
Sequentials, ``Conv2dBlock(conv, activation=ReLu_BN(bn))``, the upsampler as
``Sequential(Upsample2d, Conv2d)`` (hence ``up.up{f}.1.weight``), and the blur as a
buffer ``down.down{f}.filter`` of shape ``(f, 1, 3, 3)``. The decoder concatenates
``[upsampled, skip]``. Never imports jpanocal.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn


class Upsample2d(nn.Module):
    def __init__(self):
        super().__init__()
        # Held as a partial, as in the original: a whole-module pickle then holds
        # functools.partial and torch.nn.functional.interpolate globals.
        self.upsample = functools.partial(F.interpolate, scale_factor=2.0, mode="bilinear")

    def forward(self, x):
        return self.upsample(x)  # align_corners=False


class AntialiasedMaxPool2d(nn.MaxPool2d):
    def __init__(self, features: int):
        super().__init__(3, stride=1, padding=1)
        a = torch.tensor([1.0, 2.0, 1.0])
        filt = a[:, None] * a[None, :]
        filt = filt / filt.sum()
        self.register_buffer("filter", filt[None, None].repeat(features, 1, 1, 1))
        self.pad = nn.ReflectionPad2d([1, 1, 1, 1])

    def forward(self, x):
        pooled = super().forward(x)
        return F.conv2d(self.pad(pooled), self.filter, stride=2, groups=pooled.shape[1])


class ReLUBN(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.bn = nn.BatchNorm2d(features, eps=1e-5)
        self.activation = nn.ReLU()

    def forward(self, x):
        return self.bn(self.activation(x))


class Conv2dBlock(nn.Module):
    def __init__(self, cin: int, cout: int, kernel_size: int = 3, head: bool = False):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel_size, padding=kernel_size // 2, bias=True)
        self.activation = nn.ReLU() if head else ReLUBN(cout)

    def forward(self, x):
        return self.activation(self.conv(x))


class TorchUNet(nn.Module):
    def __init__(self, features=(32, 64, 128, 256, 512), bottleneck=1024):
        super().__init__()
        self.enc = nn.ModuleDict()
        self.down = nn.ModuleDict()
        cin = 3
        for f in features:
            block = nn.Sequential()
            for i in range(2):
                block.add_module(f"enc{f}_{i}", Conv2dBlock(cin if i == 0 else f, f))
            cin = f
            self.enc.add_module(f"enc_block{f}", block)
            self.down.add_module(f"down{f}", AntialiasedMaxPool2d(f))
        self.bottleneck = nn.Sequential()
        for i in range(2):
            self.bottleneck.add_module(
                f"bottleneck{i}", Conv2dBlock(features[-1] if i == 0 else bottleneck, bottleneck)
            )
        self.dec = nn.ModuleDict()
        self.up = nn.ModuleDict()
        self.skip = nn.ModuleDict()
        for j, f in enumerate(reversed(features)):
            # The original hard-codes 2f inputs; the deepest level really sees the
            # bottleneck's channels (equal when bottleneck == 2 * features[-1]).
            cin = bottleneck if j == 0 else 2 * f
            self.up.add_module(
                f"up{f}", nn.Sequential(Upsample2d(), nn.Conv2d(cin, f, 1, bias=False))
            )
            self.skip.add_module(f"skip{f}", nn.Identity())
            block = nn.Sequential()
            for i in range(2):
                block.add_module(f"dec{f}_{i}", Conv2dBlock(2 * f if i == 0 else f, f))
            self.dec.add_module(f"dec_block{f}", block)
        self.pred = Conv2dBlock(features[0], 1, kernel_size=1, head=True)

    def forward(self, x):
        skipped = []
        for e, d in zip(self.enc.values(), self.down.values(), strict=True):
            skipped.append(e(x))
            x = d(skipped[-1])
        x = self.bottleneck(x)
        skipped.reverse()
        for i, (u, s, d) in enumerate(
            zip(self.up.values(), self.skip.values(), self.dec.values(), strict=True)
        ):
            x = d(torch.cat([u(x), s(skipped[i])], dim=1))
        return self.pred(x)


def randomize(
    model: TorchUNet, seed: int = 0, *, h: int = 128, w: int = 256, batch: int = 4
) -> TorchUNet:
    """Random weights and randomised BN statistics, in eval mode.

    The running statistics are first measured on a batch of random images (as a
    trained network's would be, so that every BN really normalises), then
    perturbed at random: means by ±0.1 std, variances by a factor in [0.8, 1.25].
    Fully random statistics would amplify activations layer after layer and turn
    float32 rounding into 1e-3-relative noise that no float32 port can match.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bn.weight"):
                p.copy_(0.5 + torch.rand(p.shape, generator=g))
            elif name.endswith("bn.bias") or name.endswith("conv.bias"):
                p.copy_(0.2 * torch.randn(p.shape, generator=g))
            else:  # He scale keeps activations O(1)
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=g) * (2.0 / fan_in) ** 0.5)
        # Depth ≈ 2 ± 0.7 m, as from a trained indoor model: the head maps its
        # ~unit-variance features with weights of std 0.7/sqrt(C).
        c = model.pred.conv.weight.shape[1]
        model.pred.conv.weight.copy_(
            torch.randn(model.pred.conv.weight.shape, generator=g) * 0.7 / c**0.5
        )
        model.pred.conv.bias.fill_(2.0)

        # One eval-mode pass in which each BN, just before it runs, takes the
        # statistics of its actual input (so the perturbations of earlier layers
        # are accounted for, as in a trained network), then perturbs them.
        def calibrate(bn, inputs):
            x = inputs[0]
            var = x.var(dim=(0, 2, 3)).clamp(min=0.05)
            std = var.sqrt()
            bn.running_mean.copy_(x.mean(dim=(0, 2, 3)))
            bn.running_mean.add_(0.1 * std * (2 * torch.rand(std.shape, generator=g) - 1))
            bn.running_var.copy_(var * (0.8 + 0.45 * torch.rand(std.shape, generator=g)))
            bn.num_batches_tracked.fill_(7)

        # The variance floor keeps channels that the batch leaves (nearly) dead
        # from dividing by sqrt(eps) on other inputs.
        bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
        handles = [bn.register_forward_pre_hook(calibrate) for bn in bns]
        model.eval()
        model(torch.rand((batch, 3, h, w), generator=g))
        for handle in handles:
            handle.remove()
    return model.eval()

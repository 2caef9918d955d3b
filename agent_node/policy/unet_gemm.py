"""A trained ConditionalUnet1D re-laid out for fast CPU sampling (inference only).

At planning sizes (tens of candidates, horizon 8) a U-Net call is dominated by per-op cost,
not arithmetic: oneDNN spends ~360 us on a 1-D convolution of 2M multiply-adds. Two changes,
the same function to float32 rounding (tests/test_unet_gemm.py):

- activations are time-major, (B, T, C), so every convolution is one GEMM (`torch.addmm`)
  over an im2col copy made of contiguous runs of C; the transposed up-sampling convolution
  too (one GEMM, then its taps overlap-added). GroupNorm runs on a transposed view;
- FiLM is computed once a denoising step, not once a candidate: in the planner every
  candidate shares the observation and the step, so the 9 FiLM layers become one GEMM on a
  single row (`film_terms`), broadcast over the batch.

The network is the same weights; GroupNorm stays the native kernel and Mish is written as
x * tanh(softplus(x)), which measured faster than the fused aten::mish here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .unet import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock


def _frozen(t: Tensor) -> nn.Parameter:
    return nn.Parameter(t.detach().clone().contiguous(), requires_grad=False)


def _mish(h: Tensor) -> Tensor:
    return h * torch.tanh(F.softplus(h))


class GemmConv1d(nn.Module):
    """nn.Conv1d (any kernel, stride, zero padding) as im2col + one addmm, on time-major
    activations: (B, T, C) -> (B, T', O)."""

    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        if conv.dilation[0] != 1 or conv.groups != 1 or conv.padding_mode != "zeros":
            raise ValueError("GemmConv1d supports plain convolutions only")
        out_c, in_c, kernel = conv.weight.shape
        self.kernel, self.stride, self.pad = kernel, conv.stride[0], int(conv.padding[0])
        # rows in the order of an im2col window: tap-major, then channel
        self.weight = _frozen(conv.weight.permute(2, 1, 0).reshape(kernel * in_c, out_c))
        self.bias = _frozen(conv.bias if conv.bias is not None else torch.zeros(out_c))

    def forward(self, h: Tensor) -> Tensor:  # (B, T, C) -> (B, T', O)
        B, _, C = h.shape
        if self.kernel == 1 and self.stride == 1:
            cols = h.reshape(-1, C)
            T = h.shape[1]
        else:
            if self.pad:
                h = F.pad(h, (0, 0, self.pad, self.pad))
            win = h.unfold(1, self.kernel, self.stride)  # (B, T', C, K), a view
            T = win.shape[1]
            cols = win.transpose(2, 3).reshape(B * T, self.kernel * C)
        return torch.addmm(self.bias, cols, self.weight).view(B, T, -1)


class GemmConvTranspose1d(nn.Module):
    """nn.ConvTranspose1d(C, O, 4, stride=2, padding=1), the U-Net's up-sampler, as one GEMM
    on (B, T, C) -> (B, 2T, O):
    input step t feeds outputs 2t - 1 + j for taps j = 0..3, so output 2m sums taps (m, 1)
    and (m - 1, 3), output 2m + 1 taps (m, 2) and (m + 1, 0)."""

    def __init__(self, conv: nn.ConvTranspose1d):
        super().__init__()
        in_c, out_c, kernel = conv.weight.shape
        if (kernel, conv.stride[0], conv.padding[0], conv.output_padding[0]) != (4, 2, 1, 0):
            raise ValueError("GemmConvTranspose1d supports kernel 4, stride 2, padding 1 only")
        self.out_c = out_c
        self.weight = _frozen(conv.weight.permute(0, 2, 1).reshape(in_c, kernel * out_c))
        self.bias = _frozen(conv.bias if conv.bias is not None else torch.zeros(out_c))

    def forward(self, h: Tensor) -> Tensor:
        B, T, C = h.shape
        taps = (h.reshape(B * T, C) @ self.weight).view(B, T, 4, self.out_c)
        even = taps[:, :, 1] + F.pad(taps[:, :-1, 3], (0, 0, 1, 0))
        odd = taps[:, :, 2] + F.pad(taps[:, 1:, 0], (0, 0, 0, 1))
        out = torch.stack([even, odd], dim=2).view(B, 2 * T, self.out_c)
        return out + self.bias


class GemmConvBlock(nn.Module):
    """Conv1dBlock: convolution -> GroupNorm -> Mish."""

    def __init__(self, block: Conv1dBlock):
        super().__init__()
        conv, norm = block[0], block[1]
        self.conv = GemmConv1d(conv)
        self.groups, self.eps = norm.num_groups, norm.eps
        self.norm_weight, self.norm_bias = _frozen(norm.weight), _frozen(norm.bias)

    def forward(self, h: Tensor) -> Tensor:
        h = F.group_norm(self.conv(h).transpose(1, 2), self.groups, self.norm_weight,
                         self.norm_bias, self.eps)
        return _mish(h).transpose(1, 2)


class GemmResidualBlock(nn.Module):
    def __init__(self, block: ConditionalResidualBlock1D):
        super().__init__()
        self.block1, self.block2 = GemmConvBlock(block.block1), GemmConvBlock(block.block2)
        self.skip = GemmConv1d(block.skip) if isinstance(block.skip, nn.Conv1d) else None

    def forward(self, h: Tensor, scale: Tensor, bias: Tensor) -> Tensor:
        out = self.block2(scale * self.block1(h) + bias)
        return out + (h if self.skip is None else self.skip(h))


class GemmUnetBody(nn.Module):
    """The U-Net below its FiLM: (x (B, T, A), scales, biases) -> eps (B, T, A), with the
    i-th residual block modulated by scales[i], biases[i], each (1 or B, 1, c_i)."""

    def __init__(self, unet: ConditionalUnet1D):
        super().__init__()
        self.down = nn.ModuleList(
            nn.ModuleList([GemmResidualBlock(r1), GemmResidualBlock(r2),
                           nn.Identity() if isinstance(d, nn.Identity) else GemmConv1d(d)])
            for r1, r2, d in unet.down)
        self.mid = nn.ModuleList(GemmResidualBlock(m) for m in unet.mid)
        self.up = nn.ModuleList(
            nn.ModuleList([GemmResidualBlock(r1), GemmResidualBlock(r2), GemmConvTranspose1d(u)])
            for r1, r2, u in unet.up)
        self.final_block = GemmConvBlock(unet.final[0])
        self.final_conv = GemmConv1d(unet.final[1])

    def forward(self, x: Tensor, scales: list[Tensor], biases: list[Tensor]) -> Tensor:
        h = x
        i, skips = 0, []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, scales[i], biases[i]), scales[i + 1], biases[i + 1])
            i += 2
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, scales[i], biases[i])
            i += 1
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=2)
            h = res2(res1(h, scales[i], biases[i]), scales[i + 1], biases[i + 1])
            i += 2
            h = upsample(h)
        return self.final_conv(self.final_block(h))


def residual_blocks(unet: ConditionalUnet1D) -> list[ConditionalResidualBlock1D]:
    """The residual blocks in the order the forward pass meets them."""
    blocks = [b for r1, r2, _ in unet.down for b in (r1, r2)] + list(unet.mid)
    return blocks + [b for r1, r2, _ in unet.up for b in (r1, r2)]


class GemmUnet(nn.Module):
    """Drop-in denoiser model(x, k, cond) -> eps, built from a trained ConditionalUnet1D.

    FiLM is computed on the distinct (step, condition) rows only: when every row of the
    batch shares them (the planner's case: one observation, one step), on one row."""

    def __init__(self, unet: ConditionalUnet1D):
        super().__init__()
        self.horizon, self.action_dim, self.cond_dim = unet.horizon, unet.action_dim, unet.cond_dim
        self.step_encoder = unet.step_encoder
        films = [b.film[1] for b in residual_blocks(unet)]
        self.sizes = [f.out_features // 2 for f in films]
        # all FiLM layers read the same input: one stacked GEMM gives every scale and bias
        self.film_weight = _frozen(torch.cat([f.weight for f in films]).t())
        self.film_bias = _frozen(torch.cat([f.bias for f in films]))
        self.body = GemmUnetBody(unet)  # the planner swaps in a traced copy

    def film_terms(self, k: Tensor, cond: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """k (R,), cond (R, C) -> per residual block, scale and bias of shape (R, 1, c)."""
        film = _mish(torch.cat([self.step_encoder(k), cond], dim=-1))
        terms = torch.addmm(self.film_bias, film, self.film_weight)
        scales, biases, at = [], [], 0
        for c in self.sizes:
            scales.append(terms[:, None, at:at + c])
            biases.append(terms[:, None, at + c:at + 2 * c])
            at += 2 * c
        return scales, biases

    def forward(self, x: Tensor, k: Tensor | int, cond: Tensor) -> Tensor:
        B = x.shape[0]
        k = torch.as_tensor(k, device=x.device)
        k = k.expand(B) if k.dim() == 0 else k
        shared = bool((k == k[0]).all()) and torch.equal(cond, cond[:1].expand_as(cond))
        scales, biases = self.film_terms(k[:1], cond[:1]) if shared else self.film_terms(k, cond)
        return self.body(x, scales, biases)

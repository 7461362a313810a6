"""Image metrics of the training side: PSNR and SSIM of frames in [0, 1].
The PyTorch counterparts of `crate/src/eval/metrics.rs` (`metrics_cases.json`,
written by `python -m train.parity`, pins that both compute alike)."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM per image (b, 3, H, W) in [0, 1]: 7x7 uniform windows, the
    usual constants (K1 0.01, K2 0.03), averaged over channels."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    pool = lambda x: F.avg_pool2d(x, 7, 1)
    mu_a, mu_b = pool(a), pool(b)
    va = pool(a * a) - mu_a ** 2
    vb = pool(b * b) - mu_b ** 2
    cov = pool(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (va + vb + c2))
    return s.flatten(1).mean(1)


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    mse = ((a - b) ** 2).flatten(1).mean(1).clamp(min=1e-10)
    return 10 * torch.log10(1.0 / mse)

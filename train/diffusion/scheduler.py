"""Diffusion noise schedules for Stage II, as their own small object (never
inside the network): DDPM for training (`add_noise`, `target`), DDIM for
sampling (`set_timesteps`, `step`, on one timestep or a batch of them). The PyTorch mirror of
`crate/src/diffusion/scheduler.rs`.

- Betas: "scaled_linear" (Stable Diffusion's: linear in sqrt(beta)) or
  "linear", from `beta_start` to `beta_end` over `train_timesteps`.
- Prediction: "epsilon" (the paper's L_LDM: the network predicts the noise)
  or "v" (v = sqrt(ᾱ) ε - sqrt(1 - ᾱ) x0; errors at high noise levels are not
  amplified when x0 is recovered), or "sample" (the network predicts x0
  itself; with one step this is a one-step regression of the frame, the
  baseline Stage II's teacher is compared against).
- "flow": rectified flow (flow matching; Liu et al. 2023, Esser et al.
  2024): x_σ = (1 − σ) x0 + σ ε for σ in [0, 1], the network predicts the
  velocity v = ε − x0 at model time σ·T (the timestep embedding's scale).
  Training draws σ from a logit-normal (SD3's); sampling takes Euler steps
  over σ_i = w(1 − i / n), w(s) = shift·s / (1 + (shift − 1)·s) (`shift` > 1
  spends more steps at high noise). An Euler step is the DDIM step of this
  path, x_σ' = (1 − σ') x̂0 + σ' ε̂, so `step` is one function for both.
  The betas are unused.
- DDIM (η = 0, deterministic) over `n` steps with "trailing" spacing
  (Lin et al. 2024, "Common Diffusion Noise Schedules and Sample Steps are
  Flawed"): t_i = floor(T - i T / n + 1/2) - 1, so even one step starts at
  the noisiest timestep T - 1. `strength` < 1 starts from
  a noised image (image-to-image, the paper's start from the last frame):
  only the last ceil(n * strength) steps run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from train.config import JsonConfig


@dataclass
class SchedulerConfig(JsonConfig):
    """One schema for both sides (`egopm::diffusion::scheduler::SchedulerConfig`)."""

    train_timesteps: int = 1000
    beta_start: float = 0.00085
    beta_end: float = 0.012
    beta_schedule: str = "scaled_linear"
    prediction: str = "epsilon"
    shift: float = 1.0  # flow only: the time shift of the sampling schedule

    def validate(self) -> "SchedulerConfig":
        if self.train_timesteps < 2:
            raise ValueError("train_timesteps must be at least 2")
        if not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError(f"need 0 < beta_start < beta_end < 1, got {self.beta_start}, {self.beta_end}")
        if self.beta_schedule not in ("scaled_linear", "linear"):
            raise ValueError(f"beta_schedule must be scaled_linear or linear, not {self.beta_schedule!r}")
        if self.prediction not in ("epsilon", "v", "sample", "flow"):
            raise ValueError(f"prediction must be epsilon, v, sample or flow, not {self.prediction!r}")
        if not self.shift > 0:
            raise ValueError(f"shift must be positive, got {self.shift}")
        return self


class Scheduler:
    def __init__(self, cfg: SchedulerConfig):
        self.cfg = cfg.validate()
        T = cfg.train_timesteps
        if cfg.beta_schedule == "scaled_linear":
            betas = torch.linspace(cfg.beta_start ** 0.5, cfg.beta_end ** 0.5, T, dtype=torch.float64) ** 2
        else:
            betas = torch.linspace(cfg.beta_start, cfg.beta_end, T, dtype=torch.float64)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, 0)  # float64, cast at use
        self.flow = cfg.prediction == "flow"
        self.timesteps: list = []  # model times: ints (DDPM) or floats σ·T (flow)

    def sigma(self, t, x: torch.Tensor) -> torch.Tensor:
        """Flow: σ = t / T shaped to broadcast over x (t = -1, the clean end: 0)."""
        T = self.cfg.train_timesteps
        if torch.is_tensor(t) and t.dim() > 0:
            return (t.float() / T).clamp(min=0.0).view(-1, *([1] * (x.dim() - 1)))
        return torch.tensor(max(float(t), 0.0) / T)

    def draw_times(self, rng, b: int) -> torch.Tensor:
        """Training times for a batch from a numpy Generator: uniform integer
        timesteps (DDPM), or σ·T with σ logit-normal (flow)."""
        if self.flow:
            return torch.from_numpy(1.0 / (1.0 + np.exp(-rng.standard_normal(b))) * self.cfg.train_timesteps).float()
        return torch.from_numpy(rng.integers(0, self.cfg.train_timesteps, b))

    def abar(self, t: torch.Tensor | int) -> torch.Tensor:
        return self.alphas_cumprod[t].float()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x0) for a batch: t (b,) long (flow: (b,) model times σ·T)."""
        if self.flow:
            s = self.sigma(t, x0)
            return (1 - s) * x0 + s * noise
        a = self.abar(t).view(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def target(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """What the network is trained to output."""
        if self.cfg.prediction == "epsilon":
            return noise
        if self.flow:
            return noise - x0
        if self.cfg.prediction == "sample":
            return x0
        a = self.abar(t).view(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * noise - (1 - a).sqrt() * x0

    def set_timesteps(self, n: int, strength: float = 1.0) -> list[int]:
        T = self.cfg.train_timesteps
        if not 1 <= n <= T:
            raise ValueError(f"steps must be in 1..={T}, got {n}")
        if not 0 < strength <= 1:
            raise ValueError(f"strength must be in (0, 1], got {strength}")
        if self.flow:  # strength < 1 starts part-way down from the noised z_n
            sh = self.cfg.shift
            u = [strength * (1 - i / n) for i in range(n)]
            self.timesteps = [sh * x / (1 + (sh - 1) * x) * T for x in u]
            return self.timesteps
        ts = [math.floor(T - i * T / n + 0.5) - 1 for i in range(n)]
        keep = max(1, min(n, math.ceil(n * strength)))
        self.timesteps = ts[n - keep:]
        return self.timesteps

    def prev_timestep(self, t: int) -> int:
        """The timestep after t in the current schedule (-1 = the clean end)."""
        i = self.timesteps.index(t)
        return self.timesteps[i + 1] if i + 1 < len(self.timesteps) else -1

    def abar_at(self, t, x: torch.Tensor) -> torch.Tensor:
        """ᾱ_t shaped to broadcast over x: a scalar for one timestep, (b, 1, …)
        for a (b,) tensor of them; t = -1, the clean end, has ᾱ = 1."""
        if torch.is_tensor(t) and t.dim() > 0:
            a = torch.where(t >= 0, self.abar(t.clamp(min=0)), torch.ones(len(t)))
            return a.view(-1, *([1] * (x.dim() - 1)))
        t = int(t)
        return self.abar(t) if t >= 0 else torch.tensor(1.0)

    def coefficients(self, t, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(α, σ) of x_t = α x0 + σ ε at t (one time, or a (b,) tensor; -1:
        clean, (1, 0)), shaped to broadcast over x: (sqrt(ᾱ), sqrt(1 − ᾱ)),
        or (1 − σ, σ) for flow."""
        if self.flow:
            s = self.sigma(t, x)
            return 1 - s, s
        a = self.abar_at(t, x)
        return a.sqrt(), (1 - a).sqrt()

    def pred_x0(self, out: torch.Tensor, t, x_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x0, ε) implied by the network output at t (one timestep, or one per
        row of the batch as a (b,) tensor)."""
        if self.flow:
            s = self.sigma(t, x_t)
            return x_t - s * out, x_t + (1 - s) * out
        a = self.abar_at(t, x_t)
        if self.cfg.prediction == "epsilon":
            eps = out
            x0 = (x_t - (1 - a).sqrt() * eps) / a.sqrt()
        elif self.cfg.prediction == "sample":
            x0 = out
            eps = (x_t - a.sqrt() * x0) / (1 - a).sqrt()
        else:
            x0 = a.sqrt() * x_t - (1 - a).sqrt() * out
            eps = a.sqrt() * out + (1 - a).sqrt() * x_t
        return x0, eps

    def step(self, out: torch.Tensor, t, x_t: torch.Tensor, t_prev=None) -> tuple[torch.Tensor, torch.Tensor]:
        """One DDIM step (η = 0) from t to `t_prev`, by default the next
        scheduled timestep (-1: the clean end). t and t_prev are one timestep
        or one per row of the batch ((b,) tensors: the distillation's steps).
        Returns (x_prev, predicted x0)."""
        x0, eps = self.pred_x0(out, t, x_t)
        if self.flow:
            s = self.sigma(self.prev_timestep(t) if t_prev is None else t_prev, x_t)
            return (1 - s) * x0 + s * eps, x0
        a_prev = self.abar_at(self.prev_timestep(t) if t_prev is None else t_prev, x_t)
        return a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps, x0

"""What every training script shares: AdamW with linear warmup and cosine
decay, a checkpoint that resumes a run exactly (model, optimizer, schedule,
step and the data RNG) and refuses other settings, `loss.csv` kept in step
with the checkpoint, progress lines with the time per step and an ETA, and
data-parallel training under torchrun (`train.ddp`: the gradients averaged
over the ranks; only rank 0 writes)."""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from train import ddp


def log(msg: str) -> None:
    """A progress line, from rank 0 only."""
    if ddp.is_main():
        print(msg, flush=True)


class Run:
    def __init__(self, out: Path, model: torch.nn.Module, params: list, *, steps: int, lr: float, config_json: str,
                 run_args: dict, columns: list[str], rng_state: Callable[[], object],
                 set_rng_state: Callable[[object], None], weight_decay: float = 0.01, betas=(0.9, 0.98),
                 warmup: int | None = None, log=log):
        ddp.init()
        self.main = ddp.is_main()
        self.out, self.model, self.params, self.steps = Path(out), model, params, steps
        self.log = log if self.main else (lambda m: None)
        if self.main:
            self.out.mkdir(parents=True, exist_ok=True)
        self.config_json, self.run_args, self.rng_state = config_json, run_args, rng_state
        self.opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, betas=betas)
        w = max(warmup if warmup is not None else steps // 20, 1)
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, lambda s: min(1.0, (s + 1) / w) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
        self.step = 0
        self.ema: float | None = None  # the smoothed loss of progress lines
        self.ckpt = self.out / "checkpoint.pt"
        if self.ckpt.exists():
            st = torch.load(self.ckpt, weights_only=False)
            # --steps may change on resume (the cosine schedule follows the new length)
            same = lambda a: {k: v for k, v in (a or {}).items() if k != "steps"}
            if st["config"] != config_json or same(st.get("run")) != same(run_args):
                raise SystemExit(f"{self.ckpt} was trained with other settings ({st.get('run')}); use another --out")
            model.load_state_dict(st["model"])
            self.opt.load_state_dict(st["opt"])
            self.sched.load_state_dict(st["sched"])
            self.step = st["step"]
            set_rng_state(st["rng"])
            self.log(f"resumed from {self.ckpt} at step {self.step}")
        ddp.broadcast_parameters(model)  # every rank starts from rank 0's weights
        # keep the loss log in step with the checkpoint: drop rows written after it
        self._file = self._csv = None
        if self.main:
            path = self.out / "loss.csv"
            rows = path.read_text().splitlines()[1:] if path.exists() else []
            rows = [r for r in rows if int(r.split(",")[0]) <= self.step]
            path.write_text("\n".join([",".join(columns), *rows]) + "\n")
            self._file = open(path, "a", newline="")
            self._csv = csv.writer(self._file)
        self._t0, self._s0 = time.time(), self.step

    @property
    def done(self) -> bool:
        return self.step >= self.steps

    def update(self, loss: torch.Tensor, clip: float | None = 1.0) -> float:
        """One optimizer step on `loss` (this rank's mean over its rows; the
        gradients are averaged over the ranks), the gradient norm clipped to
        `clip` (None: not clipped); returns the learning rate it used."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        ddp.average_gradients(self.params)
        if clip is not None:
            torch.nn.utils.clip_grad_norm_(self.params, clip)
        lr = self.sched.get_last_lr()[0]
        self.opt.step()
        self.sched.step()
        self.step += 1
        return lr

    def train_step(self, loss: torch.Tensor, *values: str, smoothing: float = 0.98, every: int = 10,
                   ckpt_every: int = 100, note: str = "", clip: float | None = 1.0) -> float:
        """`update`, the loss.csv row (loss, `values`, lr), a progress line every
        `every` steps with the smoothed loss and `note`, and the checkpoint."""
        lr = self.update(loss, clip)
        v = ddp.mean(loss).item()
        self.ema = v if self.ema is None else smoothing * self.ema + (1 - smoothing) * v
        self.record(f"{v:.5f}", *values, f"{lr:.6f}")
        if self.step % every == 0 or self.done:
            self.progress(f"loss {self.ema:.4f}{note} lr {lr:.2e}")
        self.maybe_save(ckpt_every)
        return lr

    def record(self, *values) -> None:
        """A loss.csv row for the current step (rank 0's)."""
        if self._csv is not None:
            self._csv.writerow([self.step, *values])

    def progress(self, msg: str) -> None:
        per = (time.time() - self._t0) / max(self.step - self._s0, 1)
        self.log(f"step {self.step}/{self.steps} {msg} {per:.2f}s/step eta {per * (self.steps - self.step) / 60:.1f}m")

    def maybe_save(self, every: int) -> None:
        if self.main and (self.step % every == 0 or self.step == self.steps):
            self._file.flush()
            tmp = self.ckpt.with_suffix(".tmp")
            torch.save({"model": self.model.state_dict(), "opt": self.opt.state_dict(), "sched": self.sched.state_dict(),
                        "step": self.step, "config": self.config_json, "run": self.run_args, "rng": self.rng_state()},
                       tmp)
            os.replace(tmp, self.ckpt)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


def default_threads() -> int:
    """The cores of this machine shared by the processes torchrun started on it."""
    return max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", "1")))


def add_run_args(p, *, steps: int | None = None, batch: int | None = None, ckpt_every: int = 100) -> None:
    """The options every training script takes: --steps, --batch (None: the
    config's; the global batch, split over torchrun's processes), --seed,
    --ckpt-every, --threads, --out, --export, --tokenizer."""
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch", type=int, default=batch, help="the global batch (split over torchrun's processes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=ckpt_every)
    p.add_argument("--threads", type=int, default=default_threads())
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--export", type=Path, default=None)
    p.add_argument("--tokenizer", type=Path, default=None, help="the tokenizer (default assets/tokenizer.json)")


def seeded_run(out: Path, model: torch.nn.Module, params: list, seed: int, **kw) -> tuple[Run, np.random.Generator]:
    """A `Run` whose data RNG is a numpy Generator seeded with `seed` (restored on resume)."""
    rng = np.random.default_rng(seed)
    run = Run(out, model, params, rng_state=lambda: rng.bit_generator.state,
              set_rng_state=lambda st: setattr(rng.bit_generator, "state", st), **kw)
    return run, rng

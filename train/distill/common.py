"""What the distillation's parts share: the options every part takes, the
run directories, the feature caches keyed by the teachers' files, the
teacher's latents and the export at the end of a run."""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from train import ROOT, cache_dir, ddp, write_atomically
from train.data import Dataset, default_data
from train.io.weights import load_module, save_weights
from train.model.stage2 import StageTwo
from train.model.stage2.data import latents
from train.model.stage2.vae import Vae, VaeConfig
from train.runs import add_run_args


def add_common_args(p) -> None:
    """The teachers, the data and the run options (train.runs.add_run_args)."""
    p.add_argument("--data", type=Path, default=None, help="dataset dir (default $EGOPM_DATA or ~/.cache/egopm/data)")
    p.add_argument("--train-split", default="train")
    p.add_argument("--stage1", type=Path, default=ROOT / "assets/stage1.safetensors", help="the Stage I teacher")
    p.add_argument("--stage2", type=Path, default=ROOT / "assets/stage2.safetensors", help="the Stage II teacher")
    p.add_argument("--vae", type=Path, default=ROOT / "assets/vae.safetensors",
                   help="the teacher's VAE (for the latent cache)")
    p.add_argument("--lr", type=float, default=None)
    add_run_args(p, ckpt_every=100)


def prepare(a, steps: int, batch: int, lr: float) -> None:
    """The part's defaults where the options give none; threads, seed and the process group."""
    a.steps, a.batch, a.lr = a.steps or steps, a.batch or batch, a.lr or lr
    a.data = a.data or default_data()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    ddp.init()


def runs_dir(name: str, smoke: bool) -> Path:
    return cache_dir() / "runs" / (f"student-smoke-{name}" if smoke else f"student-{name}")


def hash_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def cache_lookup(kind: str, prefix: str, a, ds: Dataset, *extra):
    """(path, the cached value or None) of a feature cache entry under
    $EGOPM_CACHE/features, keyed by the teachers' files, the data, the
    split, --trajectories, --seed and `extra`."""
    key = ":".join(str(x) for x in [f"{prefix}{hash_file(a.stage2)}", hash_file(a.stage1), ds.root.resolve(),
                                     a.train_split, a.trajectories, a.seed, *extra])
    path = cache_dir() / "features" / f"{kind}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.pt"
    return path, (torch.load(path) if path.exists() else None)


def cache_store(path: Path, value):
    """Writes a cache entry atomically; returns the value."""
    write_atomically(path, lambda tmp: torch.save(value, tmp))
    return value


def teacher_latents(ds: Dataset, a, t2: StageTwo) -> torch.Tensor:
    """E(v) of the train split by the teacher's VAE, from the cache Stage II's
    training filled (keyed by the --vae file, which must be the teacher's)."""
    vae, sha = load_module(Vae, VaeConfig, a.vae, "vae")
    own = t2.vae.state_dict()
    if vae.cfg.to_json() != t2.vae.cfg.to_json() or any(not torch.equal(v, own[k]) for k, v in vae.state_dict().items()):
        raise SystemExit(f"{a.vae} is not the VAE inside {a.stage2}; pass the teacher's with --vae")
    from train.runs import log

    return latents(ds, a.train_split, vae, sha, log=log)


def finish(run, model, export: Path, kind: str, config_json: str, log, what: str = "") -> int:
    """Closes the run and exports the weights (rank 0)."""
    run.close()
    if run.main:
        save_weights(export, model.eval(), kind, config_json)
        log(f"exported {export}{what}")
    return 0

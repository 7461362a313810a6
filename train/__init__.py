"""egopm's training side in PyTorch: the mirrors of the Rust modules (the
same tree as `crate/src`: `model/`, `diffusion/`, `io/`, `data/`, `eval/`,
`pipeline`), their trainers beside them, the distillation of the student
(`distill/`), the whole recipe (`recipe`) and the parity fixtures
(`parity`)."""

import os
from pathlib import Path

#: The repository root (assets/, crate/tests/fixtures/).
ROOT = Path(__file__).resolve().parents[1]


def cache_dir() -> Path:
    """$EGOPM_CACHE, else ~/.cache/egopm: runs, feature caches."""
    return Path(os.environ.get("EGOPM_CACHE", Path.home() / ".cache/egopm"))


def write_atomically(path: Path, write) -> None:
    """`write(tmp)` to a file of this process beside `path`, then moved onto
    it: a cache entry is whole or absent, even with several processes
    filling it at once."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp{path.suffix}")
    write(tmp)
    os.replace(tmp, path)

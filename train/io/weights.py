"""Weight files: safetensors keyed by module path (= candle VarBuilder path),
with the config and a SHA-256 of the tensor data in the header. The Python
side of `crate/src/io/weights.rs`."""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

WEIGHTS_VERSION = "1"


def save_weights(path: Path, module: torch.nn.Module, kind: str, config_json: str) -> bytes:
    tensors = {k: v.detach().to(torch.float32).contiguous() for k, v in module.state_dict().items()}
    meta = {"egopm_kind": kind, "format_version": WEIGHTS_VERSION, "config": config_json}
    draft = st_save(tensors, metadata={**meta, "sha256": "0" * 64})
    (n,) = struct.unpack("<Q", draft[:8])
    meta["sha256"] = hashlib.sha256(draft[8 + n:]).hexdigest()
    data = st_save(tensors, metadata=meta)
    (n2,) = struct.unpack("<Q", data[:8])
    assert hashlib.sha256(data[8 + n2:]).hexdigest() == meta["sha256"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return data


def load_weights(path: Path, kind: str) -> tuple[dict[str, torch.Tensor], dict]:
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    meta = json.loads(data[8:8 + n]).get("__metadata__", {})
    if meta.get("egopm_kind") != kind:
        raise ValueError(f"{path}: holds {meta.get('egopm_kind')!r} weights, expected {kind!r}")
    if hashlib.sha256(data[8 + n:]).hexdigest() != meta.get("sha256"):
        raise ValueError(f"{path}: checksum mismatch")
    return st_load(data), json.loads(meta["config"])


def load_module(cls, cfg_cls, path: Path, kind: str):
    """A frozen model (eval mode, no gradients) from a weight file of `kind`,
    with the file's SHA-256: `load_module(StageTwo, StageTwoConfig, F, "stage2")`."""
    tensors, cfg = load_weights(path, kind)
    m = cls(cfg_cls.from_dict(cfg)).eval()
    m.load_state_dict(tensors)
    for p in m.parameters():
        p.requires_grad_(False)
    return m, hashlib.sha256(Path(path).read_bytes()).hexdigest()

"""Stage I's training data: every frame of a split with its frozen CLIP
features (cached on disk), labels, and the CoSMo windows (t = 0..3, t = 0
the `[MASK]` state where the episode has no history)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from train import cache_dir, write_atomically
from train.data import Dataset, windows_of
from train.io.weights import load_weights
from train.model.clip import ClipConfig, VisionEncoder
from train.model.stage1 import N_BOXES, StageOneConfig, pool_tokens
from train.model.tokenizer import encode_text


def load_vision(clip_path: Path) -> tuple[VisionEncoder, ClipConfig, str]:
    """The frozen Φ_V from a CLIP weight file, with the file's SHA-256."""
    tensors, cfg = load_weights(clip_path, "clip")
    cfg = ClipConfig.from_dict(cfg)
    enc = VisionEncoder(cfg)
    enc.load_state_dict({k[len("vision."):]: v for k, v in tensors.items() if k.startswith("vision.")})
    enc.eval()
    return enc, cfg, hashlib.sha256(Path(clip_path).read_bytes()).hexdigest()


def split_features(ds: Dataset, split: str, vision, cfg, clip_sha: str, half: bool = True, log=print) -> np.ndarray:
    """Every frame's pooled Φ_V features of a split (frames in shard order),
    cached under $EGOPM_CACHE/features by Φ_V, the pooling, the data and the
    split. A joint dataset's are its parts' (in its order: the first part's
    shards, then the next's), each cached as that part's own, so a model of
    one domain and a model of both share them."""
    if ds.parts:
        arrs = [a for a in (split_features(p, split, vision, cfg, clip_sha, half, log) for p in ds.parts) if len(a)]
        return np.concatenate(arrs) if arrs else np.zeros((0, 0), np.float16 if half else np.float32)
    key = hashlib.sha256(f"{clip_sha}:{cfg.vision_pool}:{ds.manifest['generator_version']}:{split}:"
                         f"{ds.root.resolve()}".encode()).hexdigest()[:16] + ("" if half else "-f32")
    fpath = cache_dir() / "features" / f"stage1-{split}-{key}.npy"
    if fpath.exists():
        return np.load(fpath)
    shards = ds.shards(split)
    feats = []
    for n_done, i in enumerate(shards):
        t = ds.load_shard(i)
        with torch.no_grad():
            x = torch.from_numpy(t[f"rgb_{cfg.clip.image_size}"]).permute(0, 3, 1, 2).float() / 255.0
            f = torch.cat([pool_tokens(vision.tokens(x[s:s + 256]), cfg) for s in range(0, len(x), 256)])
        feats.append((f.half() if half else f).numpy())
        if n_done % 10 == 0:
            log(f"  features {split}: shard {n_done + 1}/{len(shards)}")
    arr = np.concatenate(feats) if feats else np.zeros((0, 0), np.float16 if half else np.float32)
    write_atomically(fpath, lambda tmp: np.save(tmp, arr))
    return arr


class Split:
    """All frames of one split: pooled Φ_V features, boxes, robot state,
    narration ids per frame, prompt ids and task per episode, windows."""

    def __init__(self, ds: Dataset, split: str, vision: VisionEncoder, cfg: StageOneConfig, tok,
                 clip_sha: str, stride_steps: int = 8, log=print, half: bool = True):
        """`half`: keep the features in float16 (half the memory; training
        uses them so) or float32 (as `egopm eval stage1` computes them)."""
        self.task_names = [t["name"] for t in ds.manifest["tasks"]]
        self.instructions = [t["instructions"] for t in ds.manifest["tasks"]]
        boxes, count, ee, grip = [], [], [], []
        self.narr_text, self.frame_task, self.frame_episode, self.frame_in_episode = [], [], [], []
        self.episodes = []  # dicts: task, instruction, start, n
        self.windows = []  # (episode, t0 | -1, t1, t2, t3) global frame indices
        offset = 0
        shards = ds.shards(split)
        self.feats = torch.from_numpy(split_features(ds, split, vision, cfg, clip_sha, half, log))
        for i in shards:
            t = ds.load_shard(i)
            eps = ds.episodes(i)
            boxes.append(t["boxes"])
            count.append(t["box_count"])
            ee.append(t["ee_xyz"])
            grip.append(t["gripper"])
            for e, ep in enumerate(eps):
                k = self.task_names.index(ep["task"])
                gi = len(self.episodes)
                self.episodes.append({"task": k, "instruction": ep["instruction"], "start": offset + ep["frame_start"],
                                      "n": ep["n_frames"], "id": ep["id"]})
                self.narr_text += ep["narrations"]
                self.frame_task += [k] * ep["n_frames"]
                self.frame_episode += [gi] * ep["n_frames"]
                self.frame_in_episode += list(range(ep["n_frames"]))
            for w in windows_of(eps, i, ds.frame_skip, stride_steps):
                gi = len(self.episodes) - len(eps) + w.episode
                f0 = -1 if w.frames[0] is None else offset + w.frames[0]
                self.windows.append((gi, f0, *(offset + f for f in w.frames[1:])))
            offset += len(t["boxes"])
        self.boxes = torch.from_numpy(np.concatenate(boxes))
        cnt = torch.from_numpy(np.concatenate(count)).long()
        self.present = torch.arange(N_BOXES)[None, :] < cnt[:, None]
        self.ee = torch.from_numpy(np.concatenate(ee))
        self.grip = torch.from_numpy(np.concatenate(grip))
        if len(self.feats) != len(self.boxes):
            raise ValueError(f"the feature cache of {ds.root} ({split}) does not match the data; delete "
                             f"{cache_dir() / 'features'}/stage1-{split}-*")
        # a student with its own Φ_V distils from a teacher reading the teacher's features (train.distill)
        self.teacher_feats: torch.Tensor | None = None
        uniq = sorted(set(self.narr_text))
        full = {s: encode_text(tok, s) for s in uniq}
        cut = sum(len(v) > cfg.max_narration_tokens for v in full.values())
        if cut:
            log(f"  {split}: {cut} of {len(uniq)} narrations are longer than max_narration_tokens "
                f"{cfg.max_narration_tokens} and are cut (Stage I train --narration-tokens)")
        ids = {s: v[: cfg.max_narration_tokens] for s, v in full.items()}
        self.narr_ids = [ids[s] for s in self.narr_text]
        self.prompt_ids = [encode_text(tok, ep["instruction"])[: cfg.max_prompt_tokens] for ep in self.episodes]
        self.windows = np.array(self.windows, dtype=np.int64)
        wt = np.array([self.episodes[w[0]]["task"] for w in self.windows])
        self.windows_by_task = [np.nonzero(wt == k)[0] for k in range(len(self.task_names))]
        # a joint dataset's domains (the tasks' "domain"), each with its tasks that have windows
        dom = [t.get("domain", "") for t in ds.manifest["tasks"]]
        self.domains = sorted(set(dom))
        self.tasks_by_domain = [[k for k, d in enumerate(dom) if d == x and len(self.windows_by_task[k])]
                                for x in self.domains]

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n window indices, tasks balanced (each task equally likely); over
        several domains, domains balanced first (each equally likely), then
        their tasks."""
        if len(self.domains) > 1:
            d = rng.integers(0, len(self.domains), n)
            tasks = [self.tasks_by_domain[x][rng.integers(len(self.tasks_by_domain[x]))] for x in d]
        else:
            tasks = rng.integers(0, len(self.task_names), n)
        return np.array([self.windows_by_task[k][rng.integers(len(self.windows_by_task[k]))] for k in tasks])

"""Stage II's training data: the VAE latents of every frame of a split
(cached on disk) and the teacher-forced conditions of a batch of windows
(what Stage I gives Stage II at inference, from the true frames, actions
and narrations)."""

from __future__ import annotations

import contextlib
import hashlib
import shutil

import numpy as np
import torch

from train import cache_dir, write_atomically
from train.data import Dataset
from train.model.clip import ClipConfig, text_ids
from train.model.stage1 import StageOne, action_vector, prefix_ids
from train.model.stage1.data import Split
from train.model.stage1.train import tail_and_targets
from train.model.stage2 import StageTwo
from train.model.stage2.vae import Vae


def latents(ds: Dataset, split: str, vae: Vae, sha: str, log=None) -> torch.Tensor:
    """E(v) of every frame of a split (scaled), cached on disk as float16.
    Each shard's latents are kept as they are done (`….parts/`), so an
    interrupted encoding (a 128x128 encoder takes about an hour over a
    train split here) resumes where it stopped; `log` gets a line every ten
    shards."""
    key = hashlib.sha256(f"{sha}:{ds.manifest['generator_version']}:{split}:{ds.root.resolve()}".encode()).hexdigest()[:16]
    path = cache_dir() / "features" / f"latents-{split}-{key}.npy"
    if path.exists():
        return torch.from_numpy(np.load(path))
    parts = path.with_suffix(".parts")
    parts.mkdir(parents=True, exist_ok=True)
    out = []
    size = vae.cfg.image_size
    shards = list(ds.shards(split))
    with torch.no_grad():
        for n, i in enumerate(shards):
            part = parts / f"{n:05d}.npy"
            frames = ds.manifest["shards"][i]["frames"]
            try:  # (another process filling the same entry may finish and remove the parts meanwhile)
                z = torch.from_numpy(np.load(part))
                if len(z) == frames:
                    out.append(z)
                    continue
            except (FileNotFoundError, ValueError, OSError):
                pass
            x = torch.from_numpy(ds.load_shard(i)[f"rgb_{size}"]).permute(0, 3, 1, 2).float() / 255.0
            z = torch.cat([vae.encode(x[s:s + 256]).half() for s in range(0, len(x), 256)])
            with contextlib.suppress(FileNotFoundError):  # the parts folder removed by another process's finish
                write_atomically(part, lambda tmp: np.save(tmp, z.numpy()))
            out.append(z)
            if log is not None and (n % 10 == 0 or n == len(shards) - 1):
                log(f"  latents {split}: shard {n + 1}/{len(shards)}")
    z = torch.cat(out)
    write_atomically(path, lambda tmp: np.save(tmp, z.numpy()))
    shutil.rmtree(parts, ignore_errors=True)
    return z


def keep_last_maps(s2: StageTwo, rng: np.random.Generator, b: int, drop_last_map: float) -> np.ndarray | None:
    """(b,) bool: the rows whose last frame's box map stays (the others, a
    `drop_last_map` share, are blanked: the CLI and the page may give no
    input boxes); None where the UNet takes no maps or none is dropped (and
    then nothing is drawn from `rng`)."""
    if not s2.unet.cfg.box_maps or drop_last_map <= 0:
        return None
    return rng.random(b) >= drop_last_map


def changed_weights(z_next: torch.Tensor, z_last: torch.Tensor, weight: float, cap: float = 3.0) -> torch.Tensor:
    """(b, 1, h, w) loss weights that stress where the frame changes: 1 +
    weight * min(d / mean d, cap), d the latent change |z_{n+1} - z_n| (RMS
    over channels) at each position and its mean over the batch. Only a
    fraction of the frame moves from one state to the next (13-24% of the
    pixels in Meta-World, the hand and what it holds), and an unweighted loss
    is mostly spent on copying the static rest from z_n."""
    d = (z_next - z_last).pow(2).mean(1, keepdim=True).sqrt()
    return 1 + weight * (d / d.mean().clamp_min(1e-8)).clamp(max=cap)


def drop_rows(rng: np.random.Generator, b: int, p: float) -> np.ndarray | None:
    """(b,) bool: the rows whose condition is dropped (classifier-free
    guidance's training), a `p` share; None (nothing drawn) when p is 0."""
    return rng.random(b) < p if p > 0 else None


def conditions(s1: StageOne, s2: StageTwo, sp: Split, W: np.ndarray, second: np.ndarray, tok, clip_cfg: ClipConfig,
               keep_last: np.ndarray | None = None, drop_text: np.ndarray | None = None,
               drop_action: np.ndarray | None = None, guide: dict | None = None):
    """C, z_n and z_{n+1} frame indices and the UNet's box maps (None if it
    takes none) for windows W: rows with `second` draw t = 3 from (t = 1,
    t = 2), the others t = 2 from (t = 0, t = 1). Where `keep_last` (b,)
    is False the last frame's map is blanked (`keep_last_maps`). The null
    conditions of classifier-free guidance: where `drop_text` is True the
    text (ψ(T) and the narration's T_A) is zeros (one T_A position), where
    `drop_action` is True the action embeddings and both box maps are
    (`null_conditions`, the same at inference). With `guide` (guidance
    scales) the last item is (C, maps, `guidance_sets`) instead of the maps."""
    cfg = s1.cfg
    b = len(W)
    f_prev = np.where(second, W[:, 2], W[:, 1])
    f_last = np.where(second, W[:, 3], W[:, 2])
    f_next = np.where(second, W[:, 4], W[:, 3])
    masked0 = f_prev < 0
    fp = torch.from_numpy(np.maximum(f_prev, 0))
    fl, fn = torch.from_numpy(f_last), torch.from_numpy(f_next)
    feats = torch.stack([sp.feats[fp].float(), sp.feats[fl].float()], 1)
    no = torch.zeros(b, dtype=torch.bool)
    act = lambda f: action_vector(sp.boxes[f], sp.present[f], sp.ee[f], sp.grip[f], cfg, no)
    acts = torch.stack([act(fp), act(fl)], 1)
    m0 = torch.from_numpy(masked0)
    vm = torch.stack([m0, no], 1)
    am = vm.clone()
    prompts = [sp.prompt_ids[e] for e in W[:, 0]]
    narr = [sp.narr_ids[int(t)] for t in f_next]
    ids, _, act_pos = tail_and_targets(cfg, prefix_ids(cfg, prompts, None, am), narr, None)
    with torch.no_grad():
        _, h = s1(ids, feats, vm, acts, am)
        slots = torch.stack([s1.slot_embedding(acts[:, 0], m0), s1.slot_embedding(acts[:, 1], no),
                             s1.slot_embedding(act(fn), no)], 1)
        L = cfg.max_narration_tokens + 1
        t_a = torch.zeros(b, L, cfg.width)
        lens = torch.tensor([len(n) + 1 for n in narr])
        s0 = cfg.narr_start + 1
        for r in range(b):
            t_a[r, : lens[r]] = h[r, s0: s0 + lens[r]]  # narration positions, then the <ACT>
        psi = s2.text(text_ids(tok, [sp.episodes[e]["instruction"] for e in W[:, 0]], clip_cfg))
    vis = torch.where(vm[:, :, None, None], torch.zeros_like(feats), feats)
    maps = s2.box_maps(act(fl), act(fn), b)
    if maps is not None and keep_last is not None:
        maps[:, 0] *= torch.from_numpy(keep_last).float()[:, None, None]
    inputs = (vis, psi, t_a, lens, slots, maps)
    if guide is not None:  # C and the maps, then each guided condition's nulled pair
        return inputs_to_c(s2, inputs), fl, fn, guidance_sets(s2, inputs, guide)
    c, maps = inputs_to_c(s2, inputs, drop_text, drop_action)
    return c, fl, fn, maps


def inputs_to_c(s2: StageTwo, inputs, drop_text=None, drop_action=None):
    """(C, box maps) from the conditioner's inputs, rows nulled as `null_conditions` says."""
    vis, psi, t_a, lens, slots, maps = inputs
    psi, t_a, lens, slots, maps = null_conditions(psi, t_a, lens, slots, maps, drop_text, drop_action)
    return s2.cond(vis, psi, t_a, lens, slots), maps


def guidance_sets(s2: StageTwo, inputs, scales: dict) -> list:
    """`StageTwo.sample`'s `guide`: (scale, C, maps) with the text or the
    action nulled, for each of `scales` ({"action": s, "text": s}) not 1."""
    b = inputs[0].shape[0]
    every = np.ones(b, dtype=bool)
    out = []
    for name in ("action", "text"):
        sc = scales.get(name, 1.0)
        if sc != 1.0:
            c, m = inputs_to_c(s2, inputs, **({"drop_action": every} if name == "action" else {"drop_text": every}))
            out.append((sc, c, m))
    return out


def null_conditions(psi, t_a, lens, slots, maps, drop_text=None, drop_action=None):
    """The conditioner's inputs with the rows of `drop_text` / `drop_action`
    ((b,) bool, or None: none) nulled: the text's ψ(T) and T_A zeros (T_A one
    position long), the action's embeddings and box maps zeros.
    Mirror: `egopm::model::stage2::Null`."""
    if drop_text is not None and drop_text.any():
        d = torch.from_numpy(drop_text)
        psi = torch.where(d[:, None], torch.zeros_like(psi), psi)
        t_a = torch.where(d[:, None, None], torch.zeros_like(t_a), t_a)
        lens = torch.where(d, torch.ones_like(lens), lens)
    if drop_action is not None and drop_action.any():
        d = torch.from_numpy(drop_action)
        slots = torch.where(d[:, None, None], torch.zeros_like(slots), slots)
        if maps is not None:
            maps = torch.where(d[:, None, None, None], torch.zeros_like(maps), maps)
    return psi, t_a, lens, slots, maps

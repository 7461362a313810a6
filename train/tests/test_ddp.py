"""Data-parallel training (train.ddp): two CPU processes on the same global
batch train what one process trains.

Tolerance: after 4 AdamW steps at lr 1e-3 the VAE's weights agree to 1e-5
(measured: 2e-7). The two runs compute the same sums in another order
(each rank's mean over its 4 rows, averaged over the 2 ranks, against one
mean over 8; convolution gradients reduced over half the batch at a time),
so their gradients differ by float32 rounding, ~1e-7 of their size, and an
AdamW step moves a weight by at most about lr, so by ~1e-7 lr for that
rounding. 1e-5 is far below the 4e-3 the four steps can move a weight,
and the weights do move by more than 1e-3; with the gradients not averaged
(each rank on its own 4 rows) rank 0's weights missed one process's by
5e-3 (measured). The CLIP loss over the gathered embeddings has the
one-process gradient to rtol 1e-4 / atol 1e-6 (rounding again; the keys'
bias has a true gradient of 0 and rounding-level values on both sides).
"""

import os
import subprocess
import sys

import torch

from train import ROOT

SUBSET = str(ROOT / "assets/episodes")


def vae_run(out, nproc: int, env: dict, *extra: str) -> None:
    args = ["-m", "train.model.stage2.vae_train", "--config", "smoke", "--data", SUBSET, "--train-split", "test",
            "--eval-split", "test", "--steps", "4", "--batch", "8", "--threads", "1", "--grad", "1.0", *extra,
            "--out", str(out), "--export", str(out / "vae.safetensors")]
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc)] \
        if nproc > 1 else [sys.executable]
    res = subprocess.run([*launch, *args], cwd=ROOT, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


def max_diff(a: dict, b: dict) -> float:
    return max((a[k] - b[k]).abs().max().item() for k in a)


def test_two_processes_train_what_one_process_trains(tmp_path):
    env = {**os.environ, "EGOPM_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    one, two = tmp_path / "one", tmp_path / "two"
    vae_run(one, 1, env)
    vae_run(two, 2, env)
    a, b = (torch.load(d / "checkpoint.pt", weights_only=False) for d in (one, two))
    assert a["step"] == b["step"] == 4
    assert max_diff(a["model"], b["model"]) < 1e-5, max_diff(a["model"], b["model"])
    # with the patch discriminator: the first step's logged figures, which are means over the ranks (the
    # loss, the discriminator's loss) or come from the averaged gradients (the adaptive weight λ), as one
    # process logs them (later steps are not compared: the hinge losses' kinks and Adam on the
    # discriminator turn rounding into differences of its lr)
    adv1, adv2 = tmp_path / "adv1", tmp_path / "adv2"
    vae_run(adv1, 1, env, "--adv", "0.5", "--steps", "1")
    vae_run(adv2, 2, env, "--adv", "0.5", "--steps", "1")
    row = lambda d: dict(zip(*(line.split(",") for line in (d / "loss.csv").read_text().splitlines()[:2])))
    r1, r2 = row(adv1), row(adv2)
    assert r1["step"] == r2["step"] == "1" and r1["lambda"] != "0.0000"
    for k in ("loss", "disc", "lambda"):
        assert abs(float(r1[k]) - float(r2[k])) <= 2e-5, (k, r1, r2)
    assert (adv2 / "disc.pt").exists()
    # the weights moved far more than the tolerance (the check can fail)
    from train.model.stage2.vae import Vae
    from train.model.stage2.vae_train import RUN_PRESETS

    torch.manual_seed(0)
    init = Vae(RUN_PRESETS["smoke"][0]).state_dict()
    assert max((a["model"][k] - init[k]).abs().max().item() for k in init) > 1e-3
    # rank 0 alone wrote the log: one row a step
    assert len((one / "loss.csv").read_text().splitlines()) == len((two / "loss.csv").read_text().splitlines()) == 5
    assert (two / "vae.safetensors").exists() and (two / "eval.json").exists()


def _clip_rank(rank: int, world: int, init: str, out: str) -> None:
    """One rank of the gathered CLIP loss: its 4 of the 8 pairs, the
    embeddings gathered, the gradients averaged (as clip_train does)."""
    from torch import distributed as dist

    from train import ddp
    from train.model.clip import PRESETS, Clip

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    torch.manual_seed(0)
    model = Clip(PRESETS["tiny"])
    images, ids, same = clip_batch()
    rows = slice(rank * 4, rank * 4 + 4)
    loss = model.loss_of(ddp.gather(model.vision(images[rows])), ddp.gather(model.text(ids[rows])), same)
    loss.backward()
    ddp.average_gradients(model.parameters())
    if rank == 0:
        torch.save({"loss": loss.detach(), "grads": {n: p.grad for n, p in model.named_parameters()}}, out)
    dist.destroy_process_group()


def clip_batch():
    g = torch.Generator().manual_seed(1)
    images = torch.rand(8, 3, 64, 64, generator=g)
    ids = torch.zeros(8, 16, dtype=torch.long)
    ids[:, 0], ids[:, 1], ids[:, 2], ids[:, 3] = 1, torch.randint(11, 400, (8,), generator=g), 20, 2
    same = torch.eye(8, dtype=torch.bool)
    same[0, 5] = same[5, 0] = True  # two equal texts
    return images, ids, same


def test_gathered_clip_loss_has_the_one_process_gradient(tmp_path):
    """The contrastive loss needs every pair of the global batch: each rank
    embeds its rows, the embeddings are gathered (`ddp.gather`), and the
    averaged gradients are those of the loss over the whole batch."""
    import torch.multiprocessing as mp

    from train.model.clip import PRESETS, Clip

    out = tmp_path / "grads.pt"
    mp.spawn(_clip_rank, args=(2, f"file://{tmp_path / 'rendezvous'}", str(out)), nprocs=2, join=True)
    got = torch.load(out)
    torch.manual_seed(0)
    model = Clip(PRESETS["tiny"])
    images, ids, same = clip_batch()
    loss = model.loss(images, ids, same)
    loss.backward()
    assert torch.allclose(got["loss"], loss.detach(), atol=1e-6)
    for n, p in model.named_parameters():
        assert torch.allclose(got["grads"][n], p.grad, rtol=1e-4, atol=1e-6), n

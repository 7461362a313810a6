"""The blind box-and-state model: the closed loop's no-pixels baseline.

An MLP that sees what Stage I sees except the pixels and the prompt: the
gripper boxes and robot states (end-effector xyz, gripper opening) of the
last two states (t = 0 missing at an episode's start), the task and the
time (the frame index of t = 1), and predicts the next state's robot state
and gripper box (as changes from t = 1). Trained on the dataset's train
windows (stride 8 environment steps, as Stage I's), checked on val:

    python -m tools.closedloop.blind [--data DIR] [--steps 4000] [--out FILE]

Writes `$EGOPM_CACHE/runs/blind-state/blind_state.pt` (weights, config and
the state normalization) and prints the val error against copying t = 1.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import STRIDE

HIDDEN = 256
TIME_SCALE = 0.02
FRAME_SKIP = 4


def default_path(domain: str = "meta-world") -> Path:
    """Where the blind model of a domain is written and read (ego-hand: trained with `--data` the ego-hand dataset)."""
    run = "blind-egohand" if domain == "ego-hand" else "blind-state"
    return Path(os.environ.get("EGOPM_CACHE", Path.home() / ".cache/egopm")) / "runs" / run / "blind_state.pt"


class Net(torch.nn.Module):
    def __init__(self, n_tasks: int, mean, scale):
        super().__init__()
        self.n_tasks = n_tasks
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        d_in = 2 * (4 + 1 + 4) + 1 + n_tasks + 1
        self.mlp = torch.nn.Sequential(torch.nn.Linear(d_in, HIDDEN), torch.nn.SiLU(), torch.nn.Linear(HIDDEN, HIDDEN),
                                       torch.nn.SiLU(), torch.nn.Linear(HIDDEN, 8))

    def inputs(self, box0, has_box0, s0, has0, box1, has_box1, s1, task, frame):
        """Each (b, …) -> (b, d_in); a missing t = 0 is t = 1 with its flag 0."""
        h0 = has0[:, None]
        box0 = torch.where(h0, box0, box1)
        s0 = torch.where(h0, s0, s1)
        n0, n1 = (s0 - self.mean) / self.scale, (s1 - self.mean) / self.scale
        onehot = torch.nn.functional.one_hot(task, self.n_tasks).float()
        return torch.cat([box0 * has_box0[:, None], has_box0[:, None].float(), n0, box1 * has_box1[:, None],
                          has_box1[:, None].float(), n1, h0.float(), onehot, frame[:, None].float() * TIME_SCALE], 1)

    def forward(self, x, box1, s1):
        """-> next box (b, 4) and next state (b, 4)."""
        o = self.mlp(x)
        box = (box1 + 0.1 * o[:, :4]).clamp(0, 1)
        state = s1 + o[:, 4:] * self.scale
        return box, state

    @torch.no_grad()
    def predict_state(self, prev, cur, task_index: int):
        """Closed-loop use: `policies.State`s -> (next state (4,), next box (4,))."""
        def st(s):
            return torch.tensor([[*s.ee, s.grip]], dtype=torch.float32)

        def bx(s):
            return torch.zeros(1, 4) if s.box is None else torch.tensor(s.box, dtype=torch.float32)[None]

        p = prev or cur
        x = self.inputs(bx(p), torch.tensor([p.box is not None]), st(p), torch.tensor([prev is not None]), bx(cur),
                        torch.tensor([cur.box is not None]), st(cur), torch.tensor([task_index]),
                        torch.tensor([cur.step / FRAME_SKIP]))
        box, state = self(x, bx(cur), st(cur))
        return state[0].double().numpy(), (box[0].numpy() if cur.box is not None else None)


def load(path: Path) -> Net:
    if not Path(path).exists():
        raise FileNotFoundError(f"{path}: no blind model; train it with `python -m tools.closedloop.blind`")
    d = torch.load(path, weights_only=True)
    net = Net(d["n_tasks"], d["mean"], d["scale"])
    net.load_state_dict(d["weights"])
    net.tasks = d.get("tasks")
    return net.eval()


def windows(ds, split: str, tasks: list[str]):
    """Every window of a split as tensors: (t0 frame or -1, t1, t2) and the arrays they index."""
    k = STRIDE // FRAME_SKIP
    rows, arrays, base = [], {"ee": [], "grip": [], "box": [], "count": []}, 0
    for i in ds.shards(split):
        sh = ds.load_shard(i)
        for e in ds.episodes(i):
            s, n = e["frame_start"], e["n_frames"]
            for a in range(max(n - k, 0)):
                rows.append((base + s + a - k if a >= k else -1, base + s + a, base + s + a + k, tasks.index(e["task"]), a))
        arrays["ee"].append(sh["ee_xyz"])
        arrays["grip"].append(sh["gripper"])
        arrays["box"].append(sh["boxes"][:, 0])
        arrays["count"].append(sh["box_count"])
        base += len(sh["gripper"])
    a = {k2: torch.from_numpy(np.concatenate(v)) for k2, v in arrays.items()}
    state = torch.cat([a["ee"], a["grip"][:, None]], 1).float()
    return torch.tensor(rows), state, a["box"].float(), a["count"] > 0


def batch(net, W, state, box, has):
    t0, t1, t2, task, frame = (W[:, j] for j in range(5))
    has0 = t0 >= 0
    t0 = torch.where(has0, t0, t1)
    x = net.inputs(box[t0], has[t0] & has0, state[t0], has0, box[t1], has[t1], state[t1], task, frame)
    return x, box[t1], state[t1], box[t2], has[t2], state[t2]


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from train.data import Dataset, default_data

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    ds = Dataset(a.data or default_data())
    tasks = sorted({e["task"] for i in ds.shards("train") for e in ds.episodes(i)})
    t = time.time()
    W, state, box, has = windows(ds, "train", tasks)
    Wv, sv, bv, hv = windows(ds, "val", tasks)
    print(f"{len(W)} train windows, {len(Wv)} val windows ({time.time() - t:.0f} s)", flush=True)
    mean, scale = state.mean(0), state.std(0).clamp_min(1e-3)
    net = Net(len(tasks), mean, scale)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps)
    g = torch.Generator().manual_seed(a.seed)
    for step in range(a.steps):
        idx = torch.randint(len(W), (a.batch,), generator=g)
        x, b1, s1, b2, h2, s2 = batch(net, W[idx], state, box, has)
        pb, ps = net(x, b1, s1)
        loss = (((ps - s2) / scale) ** 2).mean() + ((pb - b2).abs().sum(-1) * h2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 500 == 0 or step == a.steps - 1:
            print(f"step {step} loss {loss.item():.4f}", flush=True)
    net.eval()
    with torch.no_grad():
        x, b1, s1, b2, h2, s2 = batch(net, Wv, sv, bv, hv)
        _, ps = net(x, b1, s1)
        err = (ps[:, :3] - s2[:, :3]).norm(dim=1).mean().item()
        copy = (s1[:, :3] - s2[:, :3]).norm(dim=1).mean().item()
        gerr = (ps[:, 3] - s2[:, 3]).abs().mean().item()
    res = {"val_windows": len(Wv), "ee_error_m": err, "copy_ee_error_m": copy, "gripper_error": gerr, "tasks": tasks}
    print(json.dumps(res), flush=True)
    out = a.out or default_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"n_tasks": len(tasks), "mean": mean, "scale": scale, "weights": net.state_dict(), "tasks": tasks}, out)
    (out.parent / "eval.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

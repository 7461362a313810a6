import pytest
import os
from pathlib import Path

from train import parity
from train.distill import assemble as distill_assemble
from train.distill import stage1 as distill_stage1
from train.distill import stage2 as distill_stage2
from train.distill.cli import main as distill
from train.io.weights import load_weights
from train.model.stage2 import train as stage2_train
from train.model.stage2 import vae_train


def test_smoke_training_runs_and_exports(tmp_path):
    """The diffusion teacher's smoke run (exports, resumes at the end), then
    --regression on the same VAE: the same UNet, L1 on z_{n+1} itself at the
    1-step schedule's timestep, exported as a 1-step x0 ("sample") model."""
    import torch

    from train.diffusion.scheduler import Scheduler, SchedulerConfig
    from train.model.stage2 import StageTwo, StageTwoConfig

    os.environ["EGOPM_CACHE"] = str(tmp_path / "cache")
    subset = str(parity.ROOT / "assets/episodes")
    vae_out = tmp_path / "vae"
    assert vae_train.main(["--config", "smoke", "--data", subset, "--train-split", "test", "--eval-split", "test",
                           "--threads", "1", "--steps", "4", "--out", str(vae_out)]) == 0
    out = tmp_path / "s2"
    common = ["--config", "smoke", "--data", subset, "--train-split", "test", "--threads", "1",
              "--stage1", str(parity.FIXTURES / "stage1_tiny_cosmo.safetensors"), "--vae", str(vae_out / "vae.safetensors"),
              "--clip", str(parity.FIXTURES / "clip_tiny.safetensors")]
    args = [*common, "--out", str(out)]
    assert stage2_train.main(args) == 0
    rows = (out / "loss.csv").read_text().splitlines()[1:]
    assert len(rows) == stage2_train.RUN_PRESETS["smoke"][1]
    state, cfg = load_weights(out / "stage2.safetensors", "stage2")
    assert "unet.conv_out.weight" in state and "text.proj.weight" in state and "cond.vis_cca.q.weight" in state
    assert cfg["scheduler"]["prediction"] == "epsilon"
    assert stage2_train.main(args) == 0  # resumes at the end

    reg = tmp_path / "reg"
    assert stage2_train.main([*common, "--regression", "--steps", "3", "--out", str(reg)]) == 0
    state, cfg = load_weights(reg / "stage2.safetensors", "stage2")
    assert cfg["steps"] == 1 and cfg["scheduler"]["prediction"] == "sample"
    StageTwo(StageTwoConfig.from_dict(cfg)).load_state_dict(state)
    # one step of an x0 model returns its output as the sample, whatever the input noise
    s = Scheduler(SchedulerConfig(prediction="sample"))
    (t,) = s.set_timesteps(1)
    x_t, out_ = torch.randn(1, 4, 2, 2), torch.randn(1, 4, 2, 2)
    prev, x0 = s.step(out_, t, x_t)
    assert torch.allclose(prev, out_) and torch.allclose(x0, out_)


def test_changed_weights_stress_what_moves(tmp_path):
    """Static positions keep weight 1 (the batch's mean change is the unit),
    moving ones weigh more, capped; a flow run with the weight trains and
    records it; --init from it loads all but ψ."""
    import json

    import torch

    from train.model.stage2.data import changed_weights

    z_last = torch.randn(2, 4, 3, 3)
    z_next = z_last.clone()
    z_next[0, :, 1, 1] += 1.0  # one position moves a little, one a lot
    z_next[1, :, 0, 2] += 100.0
    w = changed_weights(z_next, z_last, 2.0)
    assert w.shape == (2, 1, 3, 3)
    static = torch.ones_like(w, dtype=torch.bool)
    static[0, 0, 1, 1] = static[1, 0, 0, 2] = False
    assert torch.allclose(w[static], torch.ones(int(static.sum())))
    assert 1 < w[0, 0, 1, 1] < w[1, 0, 0, 2] == pytest.approx(1 + 2.0 * 3)
    assert torch.allclose(changed_weights(z_last, z_last, 2.0), torch.ones_like(w))

    os.environ["EGOPM_CACHE"] = str(tmp_path / "cache")
    subset = str(parity.ROOT / "assets/episodes")
    vae_out, out = tmp_path / "vae", tmp_path / "flow"
    common = ["--data", subset, "--train-split", "test", "--threads", "1"]
    assert vae_train.main(["--config", "smoke", *common, "--eval-split", "test", "--steps", "2", "--out", str(vae_out)]) == 0
    assert stage2_train.main(["--config", "smoke", *common, "--steps", "2", "--prediction", "flow", "--changed-weight", "1.5",
                              "--stage1", str(parity.FIXTURES / "stage1_tiny_cosmo.safetensors"),
                              "--vae", str(vae_out / "vae.safetensors"),
                              "--clip", str(parity.FIXTURES / "clip_tiny.safetensors"), "--out", str(out)]) == 0
    losses = [float(r.split(",")[1]) for r in (out / "loss.csv").read_text().splitlines()[1:]]
    assert len(losses) == 2 and all(x == x and x > 0 for x in losses)
    run_args = torch.load(out / "checkpoint.pt", weights_only=False)["run"]
    assert run_args["changed_weight"] == 1.5
    with pytest.raises(SystemExit, match="regression"):  # the L1 baseline takes no weight: refused, not ignored
        stage2_train.main(["--config", "smoke", *common, "--regression", "--changed-weight", "1", "--out", str(tmp_path / "r")])

    # --init takes the UNet and the conditioner, never ψ: a run on a new CLIP keeps the new text encoder
    from train.model.stage2 import StageTwo, StageTwoConfig

    st = torch.load(out / "checkpoint.pt", weights_only=False)
    st["model"] = {k: v + 1 if k.startswith(("text.", "unet.")) else v for k, v in st["model"].items()}
    (tmp_path / "other").mkdir()
    torch.save(st, tmp_path / "other/checkpoint.pt")
    s2 = StageTwo(StageTwoConfig.from_dict(json.loads(st["config"])))
    text = {k: v.clone() for k, v in s2.text.state_dict().items()}
    stage2_train.init_from(s2, tmp_path / "other")
    assert all(torch.equal(v, text[k]) for k, v in s2.text.state_dict().items())
    assert torch.equal(s2.unet.conv_out.weight, st["model"]["unet.conv_out.weight"])

    # a composite student decoder on the flow teacher's sampled frames (its whole sampling, cached)
    dec = tmp_path / "dec"
    args = ["decoder", *common, "--stage1", str(parity.FIXTURES / "stage1_tiny_cosmo.safetensors"),
            "--stage2", str(out / "stage2.safetensors"), "--vae", str(vae_out / "vae.safetensors"),
            "--dec-channels", "8", "8", "0", "--predicted", "0.9", "--composite", "--trajectories", "6",
            "--steps", "2", "--batch", "4", "--out", str(dec)]
    assert distill(args) == 0
    cached = list((tmp_path / "cache/features").glob("predictions-*.pt"))
    assert len(cached) == 1
    pred = torch.load(cached[0])
    assert pred["z"].shape[0] == 6 and torch.isfinite(pred["z"]).all() and len(pred["next"]) == len(pred["last"]) == 6
    _, dc = load_weights(dec / "vae.safetensors", "vae")
    assert dc["composite"] and dc["dec_channels"] == [8, 8, 0]


def test_distillation_smoke_runs_every_part(tmp_path):
    """The student's distillation (train/distill/) on smoke teachers: Stage I
    with half the layers, a narrower decoder, an unshuffled encoder, Stage
    II's warm start and a one-step student from the teacher's trajectories;
    the exported configs are the teacher's with the student's changes."""
    import json

    import torch


    os.environ["EGOPM_CACHE"] = str(tmp_path / "cache")
    subset = str(parity.ROOT / "assets/episodes")
    vae_out, s2_out = tmp_path / "vae", tmp_path / "s2"
    common = ["--data", subset, "--train-split", "test", "--threads", "1"]
    assert vae_train.main(["--config", "smoke", *common, "--eval-split", "test", "--steps", "2", "--out", str(vae_out)]) == 0
    stage1 = str(parity.FIXTURES / "stage1_tiny_cosmo.safetensors")
    assert stage2_train.main(["--config", "smoke", *common, "--steps", "2", "--stage1", stage1,
                              "--vae", str(vae_out / "vae.safetensors"), "--clip",
                              str(parity.FIXTURES / "clip_tiny.safetensors"), "--out", str(s2_out)]) == 0
    teacher = s2_out / "stage2.safetensors"
    before = teacher.read_bytes()
    assert distill(["smoke", *common, "--stage1", stage1, "--stage2", str(teacher),
                         "--vae", str(vae_out / "vae.safetensors")]) == 0
    assert teacher.read_bytes() == before
    runs = tmp_path / "cache/runs"
    _, t1 = load_weights(stage1, "stage1")
    _, s1 = load_weights(runs / "student-smoke-stage1/stage1.safetensors", "stage1")
    assert s1 == {**t1, "layers": max(1, t1["layers"] // 2)}
    # the student with the shorter prefix: a coarser pooling and the prompt's padding masked
    out = tmp_path / "s1-packed"
    assert distill(["stage1", *common, "--stage1", stage1, "--vision-pool", "4", "--mask-prompt-pad",
                         "--steps", "2", "--batch", "4", "--out", str(out)]) == 0
    wp, sp = load_weights(out / "stage1.safetensors", "stage1")
    assert sp == {**t1, "layers": max(1, t1["layers"] // 2), "vision_pool": 4, "mask_prompt_pad": True}
    tc, pc = (distill_stage1.StageOneConfig.from_dict(c) for c in (t1, sp))
    lm = distill_stage1.layout_map(tc, pc)
    assert len(lm) == pc.max_seq and lm[0] == [0] and lm[-1] == [tc.max_seq - 1]
    assert wp["pos_embed"].shape[0] == pc.max_seq
    with pytest.raises(SystemExit):
        distill(["decoder", *common, "--vision-pool", "4"])
    _, t2 = load_weights(teacher, "stage2")
    _, r0 = load_weights(runs / "student-smoke-stage2-r0/stage2.safetensors", "stage2")
    _, r1 = load_weights(runs / "student-smoke-stage2-n1/stage2.safetensors", "stage2")
    assert r0["unet"] == {**t2["unet"], **distill_stage2.SMOKE_UNET} and r0["vae"] == t2["vae"] and r0["cond"] == t2["cond"]
    assert (r0["steps"], r1["steps"]) == (t2["steps"], 1)
    assert json.dumps(r1["unet"]) == json.dumps(r0["unet"])
    w1, _ = load_weights(runs / "student-smoke-stage2-n1/stage2.safetensors", "stage2")
    ws, shipped = load_weights(runs / "student-smoke-stage2-n1/student-stage2.safetensors", "stage2")
    assert shipped == {**r1, "vae": {**t2["vae"], "dec_channels": [8, 8, 0]}}
    assert all(torch.equal(ws[k], w1[k]) for k in w1 if not k.startswith("vae.decoder."))
    # the student's encoder (its frame 2x2-unshuffled) with the teacher's decoder, then put into the student
    ew, ec = load_weights(runs / "student-smoke-encoder/vae.safetensors", "vae")
    tv, tvc = load_weights(vae_out / "vae.safetensors", "vae")
    assert ec == {**tvc, "enc_channels": [0, 8, 8]} and "encoder.block1.conv1.weight" in ew
    assert all(torch.equal(ew[k], tv[k]) for k in tv if k.startswith("decoder."))
    ev = json.loads((runs / "student-smoke-encoder/eval.json").read_text())
    assert ev["frames"] > 0 and ev["psnr_student"] > 0 and ev["psnr_teacher"] > 0
    both = tmp_path / "both.safetensors"
    n1 = runs / "student-smoke-stage2-n1"
    assert distill(["assemble", "--out", str(n1), "--decoder", str(runs / "student-smoke-decoder/vae.safetensors"),
                    "--encoder", str(runs / "student-smoke-encoder/vae.safetensors"), "--export", str(both)]) == 0
    wb, cb = load_weights(both, "stage2")
    assert cb["vae"] == {**t2["vae"], "dec_channels": [8, 8, 0], "enc_channels": [0, 8, 8]}
    assert all(torch.equal(wb[f"vae.{k}"], ew[k]) for k in ew if k.startswith("encoder."))
    assert all(torch.equal(wb[k], ws[k]) for k in ws if not k.startswith("vae.encoder."))
    with pytest.raises(SystemExit, match="not an encoder of these latents"):  # another latent space
        distill(["assemble", "--out", str(n1), "--decoder", str(runs / "student-smoke-decoder/vae.safetensors"),
                 "--encoder", str(parity.FIXTURES / "vae_tiny_deep.safetensors"), "--export", str(both)])
    # the same shapes, distilled from another VAE (its file's decoder is not this teacher's): refused too
    from train.io.weights import save_weights
    from train.model.stage2.vae import Vae, VaeConfig

    other = Vae(VaeConfig.from_dict(ec))
    other.load_state_dict({k: v + 0.5 if k.startswith("decoder.") else v for k, v in ew.items()})
    save_weights(tmp_path / "other-enc.safetensors", other, "vae", other.cfg.to_json())
    with pytest.raises(SystemExit, match="not an encoder of these latents"):
        distill(["assemble", "--out", str(n1), "--decoder", str(runs / "student-smoke-decoder/vae.safetensors"),
                 "--encoder", str(tmp_path / "other-enc.safetensors"), "--export", str(both)])


def test_student_vision_feeds_the_student_stage1_and_stage2(tmp_path):
    """The vision part: a 1-block Φ_V from the teacher's last block, exported
    as a CLIP file (the text encoder the teacher's); the student Stage I built
    on it reads its features while the teacher reads its own, and Stage II's
    warm start distils on the student's features."""
    import json

    import torch

    from train.distill.stage1 import student_split
    from train.distill.stage2 import own_vision, teacher_view
    from train.model.stage1 import StageOne, StageOneConfig
    from train.io.weights import load_module

    os.environ["EGOPM_CACHE"] = str(tmp_path / "cache")
    subset = str(parity.ROOT / "assets/episodes")
    common = ["--data", subset, "--train-split", "test", "--threads", "1"]
    stage1, clip = str(parity.FIXTURES / "stage1_tiny_cosmo.safetensors"), str(parity.FIXTURES / "clip_tiny.safetensors")
    out = tmp_path / "vision"
    assert distill(["vision", *common, "--stage1", stage1, "--clip", clip, "--vision-layers", "1", "--steps", "3",
                    "--batch", "4", "--max-frames", "64", "--eval-split", "test", "--eval-frames", "16",
                    "--out", str(out)]) == 0
    vw, vc = load_weights(out / "clip.safetensors", "clip")
    cw, cc = load_weights(clip, "clip")
    assert vc == {**cc, "vision_layers": 1}
    assert all(torch.equal(vw[k], cw[k]) for k in cw if not k.startswith("vision."))
    ev = json.loads((out / "eval.json").read_text())
    assert ev["frames"] > 0 and -1 <= ev["cosine"] <= 1 and ev["mse"] >= 0
    with pytest.raises(SystemExit, match="blocks"):
        distill(["vision", *common, "--stage1", stage1, "--clip", clip, "--vision-layers", "9", "--steps", "1",
                 "--out", str(tmp_path / "v9")])

    s1_out = tmp_path / "s1"
    assert distill(["stage1", *common, "--stage1", stage1, "--vision", str(out / "clip.safetensors"), "--steps", "2",
                    "--batch", "4", "--out", str(s1_out)]) == 0
    s1, s1_sha = load_module(StageOne, StageOneConfig, s1_out / "stage1.safetensors", "stage1")
    t1, t1_sha = load_module(StageOne, StageOneConfig, stage1, "stage1")
    assert s1.cfg.clip.vision_layers == 1 and own_vision(s1, t1) and not own_vision(t1, t1)
    from train.data import Dataset
    from train.model.tokenizer import load as load_tokenizer

    sp = student_split(Dataset(subset), "test", t1, t1_sha, s1.vision, s1_sha, load_tokenizer(None))
    tv = teacher_view(sp)
    assert sp.feats.shape == tv.feats.shape and not torch.equal(sp.feats, tv.feats)
    assert tv.windows is sp.windows and teacher_view(tv) is tv
    with torch.no_grad():  # the teacher's view holds the teacher's features, the split the student's
        x = torch.from_numpy(Dataset(subset).load_shard(list(Dataset(subset).shards("test"))[0])["rgb_64"][:2])
        x = x.permute(0, 3, 1, 2).float() / 255
        from train.model.stage1 import pool_tokens
        assert torch.allclose(tv.feats[:2].float(), pool_tokens(t1.vision.tokens(x), t1.cfg), atol=1e-2)
        assert torch.allclose(sp.feats[:2].float(), pool_tokens(s1.vision.tokens(x), t1.cfg), atol=1e-2)

    vae_out, s2_out = tmp_path / "vae", tmp_path / "s2"
    assert vae_train.main(["--config", "smoke", *common, "--eval-split", "test", "--steps", "2", "--out", str(vae_out)]) == 0
    assert stage2_train.main(["--config", "smoke", *common, "--steps", "2", "--stage1", stage1,
                              "--vae", str(vae_out / "vae.safetensors"), "--clip", clip, "--out", str(s2_out)]) == 0
    r0 = tmp_path / "r0"
    assert distill(["stage2", *common, "--to", "0", "--unet", "small", "--stage1", stage1,
                    "--student-stage1", str(s1_out / "stage1.safetensors"), "--stage2", str(s2_out / "stage2.safetensors"),
                    "--vae", str(vae_out / "vae.safetensors"), "--steps", "2", "--batch", "4", "--out", str(r0)]) == 0
    assert (r0 / "stage2.safetensors").exists()


def test_one_ddim_step_to_the_distillation_target_lands_on_the_two_step_result():
    """x̃ (train/distill/): the x0 for which one DDIM step from (z_t, t)
    reaches the teacher's two-step z_next."""
    import torch

    from train.diffusion.scheduler import Scheduler, SchedulerConfig

    sched = Scheduler(SchedulerConfig())
    g = torch.Generator().manual_seed(0)
    z_t, z_next = torch.randn(3, 4, 2, 2, generator=g), torch.randn(3, 4, 2, 2, generator=g)
    t, t_next = torch.tensor([999, 749, 249]), torch.tensor([749, 499, -1])
    x_tilde = distill_stage2.distillation_target(sched, z_t, t, z_next, t_next)
    a_t = sched.abar(t)[:, None, None, None]
    eps = (z_t - a_t.sqrt() * x_tilde) / (1 - a_t).sqrt()
    got, x0 = sched.step(eps, t, z_t, t_next)
    assert torch.allclose(x0, x_tilde, atol=1e-4)
    assert torch.allclose(got, z_next, atol=1e-4)


def test_flops_counts_every_part_and_each_step():
    """train/eval/flops.py on the parity fixtures: every part does work, and each
    denoising step adds one UNet pass."""
    from train.eval import flops
    from train.io.weights import load_module
    from train.model.stage1 import StageOne, StageOneConfig
    from train.model.stage2 import StageTwo, StageTwoConfig

    s1, _ = load_module(StageOne, StageOneConfig, parity.FIXTURES / "stage1_tiny_cosmo.safetensors", "stage1")
    s2, _ = load_module(StageTwo, StageTwoConfig, parity.FIXTURES / "stage2_tiny.safetensors", "stage2")
    a, b = flops.measure(s1, s2, 2, 5), flops.measure(s1, s2, 4, 5)
    for k in ["stage1", "phi_v", "cond", "unet_step", "decode", "encode", "psi"]:
        assert a[f"gflop_{k}"] > 0, k
    assert abs(b["gflop_per_frame"] - a["gflop_per_frame"] - 2 * a["gflop_unet_step"]) < 1e-9
    assert a["params_stage1"] == sum(p.numel() for p in s1.parameters())


def test_ablations_x0_student_and_adversarial_decoder_smoke(tmp_path, capsys):
    """The Table 5 ablation runs write their switches (and the no-action run
    has no box maps); a 1-step small student distils from an x0 teacher; the
    decoder-only adversarial fine-tune leaves the encoder, and so the latent
    space and its scaling factor, untouched and resumes its discriminator."""
    import torch


    os.environ["EGOPM_CACHE"] = str(tmp_path / "cache")
    subset = str(parity.ROOT / "assets/episodes")
    data = ["--data", subset, "--train-split", "test", "--threads", "1"]
    vae_out = tmp_path / "vae"
    assert vae_train.main(["--config", "smoke", *data, "--eval-split", "test", "--steps", "3", "--out", str(vae_out)]) == 0
    stage1 = str(parity.FIXTURES / "stage1_tiny_cosmo.safetensors")
    common = ["--config", "smoke", *data, "--stage1", stage1, "--vae", str(vae_out / "vae.safetensors"),
              "--clip", str(parity.FIXTURES / "clip_tiny.safetensors"), "--regression", "--steps", "2"]
    cfgs = {}
    for ablate in [None, "cca", "action"]:
        out = tmp_path / f"abl-{ablate}"
        assert stage2_train.main([*common, *(["--ablate", ablate] if ablate else []), "--out", str(out)]) == 0
        cfgs[ablate] = load_weights(out / "stage2.safetensors", "stage2")[1]
    assert "causal" not in cfgs[None]["cond"] and "action" not in cfgs[None]["cond"]
    assert cfgs["cca"]["cond"] == {**cfgs[None]["cond"], "causal": False} and cfgs["cca"]["unet"] == cfgs[None]["unet"]
    assert cfgs["action"]["cond"] == {**cfgs[None]["cond"], "action": False}
    assert cfgs[None]["unet"]["box_maps"] == 2 and cfgs["action"]["unet"]["box_maps"] == 0

    teacher = tmp_path / "abl-None/stage2.safetensors"
    assert distill(["stage2", "--to", "1", "--unet", "small", *data, "--stage1", stage1, "--student-stage1", stage1,
                         "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"), "--steps", "2",
                         "--batch", "3", "--out", str(tmp_path / "x0-student")]) == 0
    _, s = load_weights(tmp_path / "x0-student/stage2.safetensors", "stage2")
    assert s["steps"] == 1 and s["scheduler"]["prediction"] == "sample"
    assert s["unet"] == {**cfgs[None]["unet"], **distill_stage2.UNET}
    # a second round starts from the first's UNet and conditioner (at lr ~0 it stays there)
    r1, _ = load_weights(tmp_path / "x0-student/stage2.safetensors", "stage2")
    assert distill(["stage2", "--to", "1", "--unet", "small", *data, "--stage1", stage1, "--student-stage1", stage1,
                         "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"), "--steps", "1", "--lr", "1e-12",
                         "--batch", "3", "--init-student", str(tmp_path / "x0-student/stage2.safetensors"),
                         "--out", str(tmp_path / "x0-student-r2")]) == 0
    r2, _ = load_weights(tmp_path / "x0-student-r2/stage2.safetensors", "stage2")
    assert all(torch.allclose(r2[k], r1[k], atol=1e-6) for k in r1 if k.startswith(("unet.", "cond.")))
    import pytest

    with pytest.raises(SystemExit, match="has the UNet"):  # the teacher's UNet is not the small one
        distill(["stage2", "--to", "1", "--unet", "small", *data, "--stage1", stage1, "--student-stage1", stage1,
                      "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"), "--steps", "1",
                      "--init-student", str(teacher), "--out", str(tmp_path / "x0-bad")])
    with pytest.raises(SystemExit, match="--init-student starts"):  # not silently ignored in another student
        distill(["stage2", "--to", "0", "--unet", "small", *data, "--stage1", stage1, "--student-stage1", stage1,
                 "--stage2", str(teacher), "--init-student", str(tmp_path / "x0-student/stage2.safetensors")])
    refused(["decoder", *data, "--init-student", str(tmp_path / "x0-student/stage2.safetensors")], capsys)
    # a one-block Stage I student from a chosen teacher block
    assert distill(["stage1", *data, "--stage1", stage1, "--stage1-layers", "1", "--steps", "1", "--batch", "2",
                         "--out", str(tmp_path / "s1-one")]) == 0
    one, c1 = load_weights(tmp_path / "s1-one/stage1.safetensors", "stage1")
    t1w, _ = load_weights(Path(stage1), "stage1")
    assert c1["layers"] == 1 and one["blocks.0.attn.qkv.weight"].shape == t1w["blocks.1.attn.qkv.weight"].shape
    with pytest.raises(SystemExit, match="blocks 0"):
        distill(["stage1", *data, "--stage1", stage1, "--stage1-layers", "9", "--steps", "1", "--out", str(tmp_path / "s1-bad")])
    dec = tmp_path / "x0-decoder"
    assert distill(["decoder", *data, "--stage1", stage1, "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"),
                         "--dec-channels", "8", "8", "0", "--predicted", "0.5", "--trajectories", "5", "--steps", "2",
                         "--batch", "3", "--out", str(dec)]) == 0
    assert load_weights(dec / "vae.safetensors", "vae")[1]["dec_channels"] == [8, 8, 0]
    assert distill(["decoder", *data, "--stage1", stage1, "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"),
                         "--dec-channels", "8", "8", "0", "--predicted", "0.5", "--trajectories", "5", "--steps", "1",
                         "--batch", "3", "--init-decoder", str(dec / "vae.safetensors"), "--out", str(tmp_path / "dec2")]) == 0
    # a composite decoder from the plain one (its colours kept, a mask added), then a second round of it
    comp = ["decoder", *data, "--stage1", stage1, "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"),
            "--dec-channels", "8", "8", "0", "--predicted", "0.5", "--trajectories", "5", "--steps", "1", "--batch", "3",
            "--composite"]
    assert distill([*comp, "--init-decoder", str(dec / "vae.safetensors"), "--out", str(tmp_path / "comp")]) == 0
    cw, cc = load_weights(tmp_path / "comp/vae.safetensors", "vae")
    assert cc["composite"] is True and cw["decoder.conv_out.weight"].shape[0] == 16 and "decoder.mask.weight" in cw
    assert distill([*comp, "--init-decoder", str(tmp_path / "comp/vae.safetensors"), "--out", str(tmp_path / "comp2")]) == 0
    with pytest.raises(SystemExit, match="continue it with --composite"):
        distill([*comp[:-1], "--init-decoder", str(tmp_path / "comp/vae.safetensors"), "--out", str(tmp_path / "c-bad")])
    # a narrower composite decoder started from the first channels of that one
    narrow = list(comp)
    narrow[narrow.index("--dec-channels") + 1] = "4"
    assert distill([*narrow, "--init-slice", "--init-decoder", str(tmp_path / "comp/vae.safetensors"),
                         "--out", str(tmp_path / "comp-narrow")]) == 0
    nw, nc = load_weights(tmp_path / "comp-narrow/vae.safetensors", "vae")
    assert nc["dec_channels"] == [4, 8, 0] and nw["decoder.block0.conv1.weight"].shape[:2] == (4, 4)
    with pytest.raises(SystemExit, match="--init-slice starts a narrower one"):
        distill([*narrow, "--init-decoder", str(tmp_path / "comp/vae.safetensors"), "--out", str(tmp_path / "c-bad4")])
    with pytest.raises(SystemExit, match=r"has the decoder \[12, 8, 8\]"):  # a Stage II file's VAE, read as the start
        distill([*comp, "--init-decoder", str(tmp_path / "x0-student/stage2.safetensors"), "--out", str(tmp_path / "c-bad3")])
    with pytest.raises(SystemExit, match="give --predicted"):
        distill(["decoder", *data, "--composite", "--out", str(tmp_path / "c-bad2")])
    with pytest.raises(SystemExit, match="composite decoder"):
        distill_stage2.pixel_decoder(tmp_path / "comp/vae.safetensors", None)
    # the composite decoder in a Stage II, and the diagnosis that motivated it, on it
    from train.eval import composite_oracle

    assert distill_assemble.assemble(tmp_path / "x0-student/stage2.safetensors", tmp_path / "comp/vae.safetensors",
                            tmp_path / "comp-stage2.safetensors", 1) == 0
    assert composite_oracle.main(["--stage1", stage1, "--stage2", str(teacher), "--student-stage1", stage1,
                                  "--student-stage2", f"comp={tmp_path / 'comp-stage2.safetensors'}", "--data", subset,
                                  "--split", "test", "--windows", "3", "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "comp: its composite" in printed and "teacher: over the last frame, the truth's mask" in printed
    # a round with the student's x0 decoded by a frozen distilled decoder, against the frame's pixels
    px = ["stage2", "--to", "1", "--unet", "small", *data, "--stage1", stage1, "--student-stage1", stage1,
          "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"), "--steps", "2", "--batch", "3",
          "--init-student", str(tmp_path / "x0-student/stage2.safetensors")]
    assert distill([*px, "--pixel", "1", "--pixel-decoder", str(dec / "vae.safetensors"),
                         "--out", str(tmp_path / "x0-pixel")]) == 0
    assert (tmp_path / "x0-pixel/loss.csv").read_text().splitlines()[0] == "step,loss,teacher,frame,pixels,lr"
    with pytest.raises(SystemExit, match="give --pixel-decoder"):
        distill([*px, "--pixel", "1", "--out", str(tmp_path / "x0-pixel-bad")])
    refused(["decoder", *data, "--pixel", "1"], capsys)
    with pytest.raises(SystemExit, match="distil it --to 1"):
        distill(["stage2", "--to", "2", *data, "--stage1", stage1, "--student-stage1", stage1,
                      "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"), "--steps", "1"])

    gan = tmp_path / "gan"
    args = ["--config", "smoke", *data, "--eval-split", "test", "--init", str(vae_out), "--decoder-only",
            "--adv", "0.5", "--grad", "1", "--ckpt-every", "2", "--out", str(gan)]
    assert vae_train.main([*args, "--steps", "2"]) == 0
    assert vae_train.main([*args, "--steps", "3"]) == 0  # resumes, the discriminator too
    old, old_cfg = load_weights(vae_out / "vae.safetensors", "vae")
    new, new_cfg = load_weights(gan / "vae.safetensors", "vae")
    assert new_cfg == old_cfg
    assert all(torch.equal(new[k], old[k]) for k in old if k.startswith("encoder."))
    assert any(not torch.equal(new[k], old[k]) for k in old if k.startswith("decoder."))
    assert torch.load(gan / "disc.pt", weights_only=False)["step"] == 3
    gan2 = tmp_path / "gan2"  # a second round from the first: its discriminator comes along
    assert vae_train.main([*args[:-2], "--init", str(gan), "--adv", "8", "--steps", "1", "--out", str(gan2)]) == 0
    assert load_weights(gan2 / "vae.safetensors", "vae")[1] == old_cfg
    # the student decoder with a discriminator, started from that round's and resumed with it
    adv = ["decoder", *data, "--stage1", stage1, "--stage2", str(teacher), "--vae", str(vae_out / "vae.safetensors"),
           "--dec-channels", "8", "8", "0", "--predicted", "0.5", "--trajectories", "5", "--batch", "3",
           "--init-decoder", str(dec / "vae.safetensors"), "--adv", "0.5", "--disc", str(gan / "disc.pt"),
           "--ckpt-every", "1", "--out", str(tmp_path / "dec-adv")]
    assert distill([*adv, "--steps", "2"]) == 0
    assert distill([*adv, "--steps", "3"]) == 0
    assert torch.load(tmp_path / "dec-adv/disc.pt", weights_only=False)["step"] == 3
    header = (tmp_path / "dec-adv/loss.csv").read_text().splitlines()[0]
    assert header == "step,loss,teacher,frame,gen,disc,lambda,lr"
    with pytest.raises(SystemExit, match="give --adv"):
        distill(["decoder", *data, "--disc", str(gan / "disc.pt")])
    refused(["stage1", *data, "--adv", "1"], capsys)


def refused(argv, capsys):
    """A part refuses another part's option (each subcommand has its own)."""
    capsys.readouterr()
    with pytest.raises(SystemExit):
        distill(argv)
    assert "unrecognized arguments" in capsys.readouterr().err


def test_latents_resume_from_the_shards_already_encoded(tmp_path):
    """An interrupted encoding keeps each finished shard: a rerun reads them
    instead of encoding again (here a shard planted with zeros comes back as
    zeros), and the parts go once the whole split is cached."""
    import numpy as np
    import torch

    from train.data import Dataset
    from train.model.stage2.data import latents
    from train.model.stage2.vae import Vae, VaeConfig

    os.environ["EGOPM_CACHE"] = str(tmp_path / "cache")
    ds = Dataset(parity.ROOT / "assets/episodes")
    vae = Vae(VaeConfig()).eval()
    whole = latents(ds, "test", vae, "sha-a")
    n0 = len(ds.load_shard(list(ds.shards("test"))[0])["rgb_64"])
    assert whole.shape == (sum(len(ds.load_shard(i)["rgb_64"]) for i in ds.shards("test")), 4, 16, 16)
    parts = list((tmp_path / "cache/features").glob("latents-test-*.parts"))
    assert parts == [] and len(list((tmp_path / "cache/features").glob("latents-test-*.npy"))) == 1
    # another VAE file: a fresh entry, whose first shard an interrupted run left behind
    import hashlib

    latents_dir = tmp_path / "cache/features"
    key = hashlib.sha256(f"sha-b:{ds.manifest['generator_version']}:test:{ds.root.resolve()}".encode()).hexdigest()[:16]
    key_dir = latents_dir / f"latents-test-{key}.parts"
    key_dir.mkdir(parents=True)
    np.save(key_dir / "00000.npy", np.zeros((n0, 4, 16, 16), dtype=np.float16))
    again = latents(ds, "test", vae, "sha-b")
    assert torch.equal(again[:n0], torch.zeros(n0, 4, 16, 16, dtype=torch.float16))
    assert torch.equal(again[n0:], whole[n0:]) and not key_dir.exists()

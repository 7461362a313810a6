"""Distil the student that ships to the browser from the teachers.
The student is the same module code as the teachers with a smaller config;
only what is slow shrinks (measured: `egopm bench`, docs/RESULTS.md).

    python -m train.distill vision          # Φ_V: 1 of the teacher's 4 blocks, on its pooled tokens (`vision`)
    python -m train.distill stage1          # Stage I: 2 of the teacher's 4 layers, then KD (`stage1`; --vision F)
    python -m train.distill stage2 --to 2   # the teacher's UNet, 2 steps along its own trajectories (`stage2`)
    python -m train.distill decoder         # the VAE decoder, no full-resolution stage (`decoder`)
    python -m train.distill encoder         # the VAE encoder, no full- or half-resolution stage (`encoder`)
    python -m train.distill assemble --to 2 # that Stage II with the distilled decoder (`assemble`; --export F)
    python -m train.distill assemble --out RUN --to 1   # RUN's Stage II with it, run at 1 step
    python -m train.distill decoder --predicted 0.5 --init-decoder F    # with an x0 teacher: the decoder on its
                                            # predicted frames; its UNet runs as the 1-step student (`assemble --to 1`)
    python -m train.distill stage2 --to 0 --unet small                 # the small UNet's ε warm start, then
    python -m train.distill stage2 --to 2 --unet small                 # its trajectory distillation (a negative result)
    python -m train.distill smoke           # every part on the smoke teachers, seconds (tests)

- **Stage I**: the teacher's width (Stage II reads its hidden states and
  action embeddings, so they stay comparable), half its layers, started
  from the teacher's blocks 0 and 3 and everything else; Φ_V, the token
  embeddings and the action encoder frozen (the action embeddings Stage II
  queries with are the teacher's). Loss: L_CoSMo on the data plus, at every
  narration and <ACT> target, KL(teacher || student) of the next-token
  distribution and the squared difference of the hidden states.
- **Φ_V** (`vision`, for the page's input time): the teacher's vision tower
  with its last N blocks, trained on the teacher's pooled tokens (MSE);
  `stage1 --vision F` builds the student Stage I on it, which then reads
  its features while the teacher reads its own (`Split.teacher_feats`),
  and Stage II's student distils on the student Stage I's features.
- **Encoder** (`encoder`): the teacher's scaled latent means by MSE, from
  an encoder whose first convolution reads the frame's 4x4 pixel blocks
  (a pixel unshuffle); the latent space stays the teacher's, `assemble
  --encoder F` puts it into the student.
- **Decoder**: D_student(z) against D_teacher(z) and the frame (L1 and
  image-gradient L1) on the train split's latents, half of them perturbed
  like a denoising step's x0; the encoder is the teacher's, so the latent
  space is the same. No convolution at full resolution (a pixel shuffle).
  With an x0 teacher, `--predicted P` replaces the perturbed half: a share
  P of each batch is the teacher's own predicted frame for a train window
  (`teacher_predictions`, cached), against D_teacher of it and the true
  next frame: the latents the decoder meets in the pipeline. `--adv W`
  adds train.model.stage2.vae_train's patch discriminator on the student's frames
  against the true ones (its term W times VQGAN's adaptive weight;
  `--disc` starts it from another run's `disc.pt`, `--disc-lr` sets its
  learning rate), which trades PSNR for sharpness (docs/RESULTS.md).
  `--composite` (with `--predicted`) makes it a composite decoder
  (train/model/stage2/vae.py): its frame laid over the window's last frame through a
  learned mask; each batch is predicted windows (their predicted latents in
  the share P, the true next latents in the rest) drawn over their last
  frames, the frame term on the composite, the teacher term on the decoder's
  own frame. From a plain `--init-decoder` the colours start as its, the
  mask as a threshold on |y - last|.
- **Stage II**, step distillation. A warm start (`--to 0`) trains the small
  UNet and conditioner to output the teacher's ε at every timestep, on the
  student Stage I's conditions (the teacher sees its own). Alone it samples
  badly (docs/ARCHITECTURE.md: errors in ε at high noise are amplified ~15x in
  x0), so `--to N` then learns N steps from the teacher's own sampling:
  the teacher's DDIM trajectories over its 8 steps, from z_n noised as at
  inference (`teacher_trajectories`, cached), and for each student step
  t_i -> t_{i+1} of the N-step grid the x̃ of progressive distillation
  (Salimans & Ho 2022: the x0 whose one DDIM step lands where the teacher's
  8/N steps land), loss on x0 weighted by max(SNR, 1). Progressive
  distillation halves the steps a round with the previous round as
  teacher; here every N is taught by the teacher's trajectory directly
  (what the rounds approximate), one run per N. From an x0 teacher the
  student is one step (`distill_stage2_x0`); `--pixel W --pixel-decoder F`
  adds its x0 decoded by a frozen decoder against the true frame (a round
  of it gained nothing on the small UNet, measured in the commit that added it).

Every run writes checkpoints and loss.csv under $EGOPM_CACHE/runs/student-*
(or --out); the weights go to --export (default: the run directory). Each
part is a subcommand with its own options (`python -m train.distill PART
--help`); `cli` parses them. The whole chain that made the shipped
student is `python -m train.recipe` (docs/TRAINING.md).
"""

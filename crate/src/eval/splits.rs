//! The evaluations on the dataset's splits: CLIP zero-shot, Stage I against
//! its baselines, Stage II's frames, the steering test and contact sheets.

use std::collections::BTreeMap;
use std::fmt;

use crate::model::clip::{frames_to_tensor, Clip};
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::geometry::{box_giou, box_iou};
use crate::model::layers::l2_normalize;
use crate::model::tokenizer::TextTokenizer;

/// Zero-shot task recognition by the CLIP: for each frame, which of the
/// tasks' canonical instructions (the first paraphrase) scores highest.
#[derive(Debug, Clone, PartialEq)]
pub struct ZeroShot {
    /// (correct, frames) per task, in manifest order.
    pub per_task: BTreeMap<String, (u64, u64)>,
    pub order: Vec<String>,
}

impl ZeroShot {
    pub fn accuracy(&self) -> f64 {
        let (c, n) = self.per_task.values().fold((0, 0), |a, v| (a.0 + v.0, a.1 + v.1));
        if n == 0 {
            0.0
        } else {
            c as f64 / n as f64
        }
    }
}

impl fmt::Display for ZeroShot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{:<22} {:>8} {:>9}", "task", "frames", "accuracy")?;
        let mut total = (0, 0);
        for t in &self.order {
            let (c, n) = self.per_task[t];
            total = (total.0 + c, total.1 + n);
            writeln!(f, "{:<22} {:>8} {:>8.1}%", t, n, 100.0 * c as f64 / n.max(1) as f64)?;
        }
        writeln!(f, "{:<22} {:>8} {:>8.1}%", "all", total.1, 100.0 * self.accuracy())
    }
}

/// Runs [`ZeroShot`] over every frame of `split`; `progress(done, total)` after each shard.
pub fn clip_zero_shot(
    model: &Clip,
    tok: &TextTokenizer,
    ds: &Dataset,
    split: &str,
    mut progress: impl FnMut(usize, usize),
) -> Result<ZeroShot> {
    let m = &ds.manifest;
    let size = model.cfg.image_size as u32;
    if !m.resolutions.contains(&size) {
        return Err(Error::Invalid(format!("the dataset has no {size}x{size} frames for this CLIP")));
    }
    let prompts: Vec<&str> = m.tasks.iter().map(|t| t.instructions[0].as_str()).collect();
    let text = l2_normalize(&model.text.forward(&model.text_ids(tok, &prompts)?)?)?; // (tasks, d)
    let shards: Vec<usize> = m.shards_of(split).map(|(i, _)| i).collect();
    if shards.is_empty() {
        return Err(Error::Invalid(format!("no shards in split {split:?}")));
    }
    let mut per_task: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    for (done, &i) in shards.iter().enumerate() {
        let shard = ds.load_shard(i)?;
        let truth = m
            .tasks
            .iter()
            .position(|t| t.name == shard.task)
            .ok_or_else(|| Error::Invalid(format!("task {} is not in the manifest", shard.task)))?;
        let entry = per_task.entry(shard.task.clone()).or_default();
        for start in (0..shard.n_frames()).step_by(256) {
            let end = (start + 256).min(shard.n_frames());
            let frames: Vec<&[u8]> = (start..end).map(|f| shard.frame(size, f)).collect::<Result<_>>()?;
            let img = l2_normalize(&model.vision.forward(&frames_to_tensor(&frames, size as usize)?)?)?;
            let pred = img.matmul(&text.t()?)?.argmax(1)?.to_vec1::<u32>()?;
            entry.0 += pred.iter().filter(|&&p| p as usize == truth).count() as u64;
            entry.1 += pred.len() as u64;
        }
        progress(done + 1, shards.len());
    }
    let order = m.tasks.iter().map(|t| t.name.clone()).filter(|t| per_task.contains_key(t)).collect();
    Ok(ZeroShot { per_task, order })
}

/// Constant-velocity extrapolation `s` states past `b1`: the centre and the
/// size move on as they did from `b0` to `b1` (size kept >= 0, box clamped).
pub fn constant_velocity(b0: &[f32; 4], b1: &[f32; 4], s: f32) -> [f32; 4] {
    let c = |b: &[f32; 4]| [(b[0] + b[2]) * 0.5, (b[1] + b[3]) * 0.5, b[2] - b[0], b[3] - b[1]];
    let (p, q) = (c(b0), c(b1));
    let r: Vec<f32> = (0..4).map(|k| q[k] + s * (q[k] - p[k])).collect();
    let (w, h) = (r[2].max(0.0) * 0.5, r[3].max(0.0) * 0.5);
    [r[0] - w, r[1] - h, r[0] + w, r[1] + h].map(|v| v.clamp(0.0, 1.0))
}

/// Sums of one method's scores over windows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stage1Scores {
    pub windows: u64,
    /// Per predicted step (t = 2, t = 3): sums of IoU and GIoU of the first hand box.
    pub iou: [f64; 2],
    pub giou: [f64; 2],
    /// Narration exact matches and token accuracy sums, when the method narrates.
    pub narr_exact: Option<[f64; 2]>,
    pub narr_tok: Option<[f64; 2]>,
}

impl Stage1Scores {
    fn add(&mut self, pred: [[f32; 4]; 2], truth: [[f32; 4]; 2], narr: Option<([&[u32]; 2], [&[u32]; 2])>) {
        self.windows += 1;
        for k in 0..2 {
            self.iou[k] += box_iou(&pred[k], &truth[k]) as f64;
            self.giou[k] += box_giou(&pred[k], &truth[k]) as f64;
        }
        if let Some((p, g)) = narr {
            let ex = self.narr_exact.get_or_insert([0.0; 2]);
            for k in 0..2 {
                ex[k] += (p[k] == g[k]) as u8 as f64;
            }
            let tk = self.narr_tok.get_or_insert([0.0; 2]);
            for k in 0..2 {
                let hits = g[k].iter().enumerate().filter(|(i, t)| p[k].get(*i) == Some(t)).count();
                tk[k] += hits as f64 / g[k].len().max(1) as f64;
            }
        }
    }

    /// Mean IoU at t = 2 and t = 3.
    pub fn mean_iou(&self) -> [f64; 2] {
        let n = self.windows.max(1) as f64;
        [self.iou[0] / n, self.iou[1] / n]
    }
}

/// The Stage I evaluation table: the baselines, then each model.
#[derive(Debug, Clone, Default)]
pub struct Stage1Eval {
    pub rows: Vec<(String, Stage1Scores)>,
    /// Per task (manifest order): the scores of each row's method.
    pub per_task: Vec<(String, Vec<Stage1Scores>)>,
}

impl fmt::Display for Stage1Eval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{:<28} {:>7} {:>8} {:>8} {:>9} {:>9} {:>11} {:>11} {:>9} {:>9}",
            "method", "windows", "IoU t=2", "IoU t=3", "GIoU t=2", "GIoU t=3", "narr EM t=2", "narr EM t=3",
            "tok t=2", "tok t=3"
        )?;
        for (name, s) in &self.rows {
            let n = s.windows.max(1) as f64;
            let pct = |v: Option<[f64; 2]>, k: usize| v.map_or("-".to_string(), |v| format!("{:.1}%", 100.0 * v[k] / n));
            writeln!(
                f,
                "{:<28} {:>7} {:>8.4} {:>8.4} {:>9.4} {:>9.4} {:>11} {:>11} {:>9} {:>9}",
                name, s.windows, s.iou[0] / n, s.iou[1] / n, s.giou[0] / n, s.giou[1] / n,
                pct(s.narr_exact, 0), pct(s.narr_exact, 1), pct(s.narr_tok, 0), pct(s.narr_tok, 1)
            )?;
        }
        if self.per_task.len() > 1 {
            writeln!(f, "\nHand IoU t=2 / t=3 per task (columns: the rows above, in order)")?;
            write!(f, "{:<22} {:>7}", "task", "windows")?;
            for k in 0..self.rows.len() {
                write!(f, " {:>13}", format!("#{}", k + 1))?;
            }
            writeln!(f)?;
            for (task, scores) in &self.per_task {
                write!(f, "{:<22} {:>7}", task, scores.first().map_or(0, |s| s.windows))?;
                for s in scores {
                    let m = s.mean_iou();
                    write!(f, " {:>13}", format!("{:.3}/{:.3}", m[0], m[1]))?;
                }
                writeln!(f)?;
            }
        }
        Ok(())
    }
}

/// A window's key: (shard, episode, frame of t = 1).
type WindowKey = (usize, usize, usize);

/// The shards of `split` and the windows to evaluate: every window, or a
/// seeded sample of `max_windows` of them.
fn chosen_windows(ds: &Dataset, split: &str, spec: crate::data::WindowSpec, max_windows: Option<usize>)
                  -> Result<(Vec<usize>, std::collections::BTreeSet<WindowKey>)> {
    let m = &ds.manifest;
    let shards: Vec<usize> = m.shards_of(split).map(|(i, _)| i).collect();
    if shards.is_empty() {
        return Err(Error::Invalid(format!("no shards in split {split:?}")));
    }
    let mut all = Vec::new();
    for &i in &shards {
        all.extend(spec.windows_of(&ds.shard_episodes(i)?, i, m.episode.frame_skip)?);
    }
    let chosen = match max_windows {
        Some(n) if n < all.len() => crate::data::window::sample(&all, n, 0),
        _ => all,
    }
    .iter()
    .map(|w| (w.shard, w.episode, w.frames[1].unwrap_or(0)))
    .collect();
    Ok((shards, chosen))
}

/// Evaluates Stage I models against copy-last-box, constant-velocity
/// extrapolation and the blind model on every window of `split` whose four
/// frames have a hand box at t = 1..3 (or `max_windows` of them, the same
/// seeded choice for every method). Models see the two input frames, their
/// first boxes (no robot state, as `egopm predict`) and the episode's
/// instruction, and roll out greedily; t = 0 is `[MASK]` where the episode
/// has no history. `progress(done, total)` after each shard.
pub fn stage1_eval(
    models: &[(String, crate::model::stage1::StageOne)],
    blind: Option<&crate::model::stage1::blind::Blind>,
    tok: &TextTokenizer,
    ds: &Dataset,
    split: &str,
    spec: crate::data::WindowSpec,
    max_windows: Option<usize>,
    mut progress: impl FnMut(usize, usize),
) -> Result<Stage1Eval> {
    use crate::model::clip::frames_to_tensor;
    use crate::model::stage1::{first_box, Action, Sampling};
    use candle_core::IndexOp;

    let m = &ds.manifest;
    let (shards, chosen) = chosen_windows(ds, split, spec, max_windows)?;
    for (name, model) in models {
        model.check_tokenizer(tok).map_err(|e| Error::Invalid(format!("{name}: {e}")))?;
        let s = model.cfg.clip.image_size as u32;
        if !m.resolutions.contains(&s) {
            return Err(Error::Invalid(format!("{name}: the dataset has no {s}x{s} frames")));
        }
    }
    let mut rows: Vec<(String, Stage1Scores)> = vec![
        ("copy-last box".into(), Default::default()),
        ("constant velocity".into(), Default::default()),
    ];
    if blind.is_some() {
        rows.push(("blind (boxes, task, time)".into(), Default::default()));
    }
    let base = rows.len();
    rows.extend(models.iter().map(|(n, _)| (n.clone(), Stage1Scores::default())));
    let mut copy_narr = Stage1Scores::default();
    let mut per_task: Vec<(String, Vec<Stage1Scores>)> =
        m.tasks.iter().map(|t| (t.name.clone(), vec![Stage1Scores::default(); rows.len()])).collect();
    for (done, &si) in shards.iter().enumerate() {
        if !chosen.iter().any(|c| c.0 == si) {
            progress(done + 1, shards.len());
            continue;
        }
        let shard = ds.load_shard(si)?;
        let windows: Vec<_> = spec
            .windows_of(&shard.episodes, si, m.episode.frame_skip)?
            .into_iter()
            .filter(|w| chosen.contains(&(w.shard, w.episode, w.frames[1].unwrap_or(0))))
            .collect();
        let task = m
            .tasks
            .iter()
            .position(|t| t.name == shard.task)
            .ok_or_else(|| Error::Invalid(format!("task {} is not in the manifest", shard.task)))?;
        let mut feats = Vec::new();
        for (_, model) in models {
            let size = model.cfg.clip.image_size;
            let mut parts = Vec::new();
            for start in (0..shard.n_frames()).step_by(256) {
                let end = (start + 256).min(shard.n_frames());
                let frames: Vec<&[u8]> = (start..end).map(|f| shard.frame(size as u32, f)).collect::<Result<_>>()?;
                parts.push(model.features(&frames_to_tensor(&frames, size)?)?);
            }
            feats.push(candle_core::Tensor::cat(&parts, 0)?);
        }
        for w in &windows {
            let [f0, f1, f2, f3] = w.frames;
            let (Some(f1), Some(f2), Some(f3)) = (f1, f2, f3) else { continue };
            // boxes as stored may overshoot [0, 1] by rounding (the loader allows 1e-4)
            let first = |f: usize| shard.frame_boxes(f).first().map(|b| b.map(|v| v.clamp(0.0, 1.0)));
            let (Some(b1), Some(b2), Some(b3)) = (first(f1), first(f2), first(f3)) else { continue };
            let b0 = f0.and_then(first);
            let ep = &shard.episodes[w.episode];
            let truth = [b2, b3];
            let pt = &mut per_task[task].1;
            pt[0].add([b1, b1], truth, None);
            rows[0].1.add([b1, b1], truth, None);
            let cv = match b0 {
                Some(b0) => [constant_velocity(&b0, &b1, 1.0), constant_velocity(&b0, &b1, 2.0)],
                None => [b1, b1], // no history: copy the last box
            };
            pt[1].add(cv, truth, None);
            rows[1].1.add(cv, truth, None);
            if let Some(bl) = blind {
                let p = bl.predict(b0, b1, task, f1 - ep.frame_start)?;
                pt[2].add(p, truth, None);
                rows[2].1.add(p, truth, None);
            }
            let narr_of = |model: &crate::model::stage1::StageOne, f: usize| -> Result<Vec<u32>> {
                let mut ids = tok.encode(&ep.narrations[f - ep.frame_start])?;
                ids.truncate(model.cfg.max_narration_tokens);
                Ok(ids)
            };
            for (k, (_, model)) in models.iter().enumerate() {
                let g2 = narr_of(model, f2)?;
                let g3 = narr_of(model, f3)?;
                if k == 0 {
                    let g1 = narr_of(model, f1)?;
                    copy_narr.add([b1, b1], truth, Some(([&g1, &g1], [&g2, &g3])));
                }
                let mut prompt = tok.encode(&ep.instruction)?;
                prompt.truncate(model.cfg.max_prompt_tokens);
                let boxes = match b0 {
                    Some(b0) => Some([Action { boxes: vec![b0], robot_state: None }, Action { boxes: vec![b1], robot_state: None }]),
                    None => Some([Action { boxes: vec![b1], robot_state: None }, Action { boxes: vec![b1], robot_state: None }]),
                };
                let f0t = f0.filter(|_| b0.is_some()).map(|f| feats[k].i(f)).transpose()?;
                let spec = crate::pipeline::RunSpec {
                    first_masked: f0t.is_none(),
                    frames: crate::pipeline::Frames::Features([f0t, Some(feats[k].i(f1)?)]),
                    actions: boxes,
                    prompt_ids: prompt,
                    stage2: None,
                    sampling: Sampling::Greedy,
                };
                let mut run = crate::pipeline::Run::new(model, None, spec)?;
                run.run_to_end(model, None)?;
                let out = run.finish()?.steps;
                let pred = [first_box(&out[0].action), first_box(&out[1].action)];
                let narr = Some(([&out[0].narration_ids[..], &out[1].narration_ids[..]], [&g2[..], &g3[..]]));
                per_task[task].1[base + k].add(pred, truth, narr);
                rows[base + k].1.add(pred, truth, narr);
            }
        }
        progress(done + 1, shards.len());
    }
    rows[0].1.narr_exact = copy_narr.narr_exact;
    rows[0].1.narr_tok = copy_narr.narr_tok;
    rows[0].0 = "copy-last (box, narration)".into();
    per_task.retain(|(_, s)| s[0].windows > 0);
    Ok(Stage1Eval { rows, per_task })
}

/// A two-stage run on one dataset window: the frames of t = 0 (`None`: the
/// `[MASK]` state) and t = 1 with their first boxes, the episode's
/// instruction, and starting noise from `seed`; frames at Stage II's size.
#[allow(clippy::too_many_arguments)]
fn window_run(s1: &crate::model::stage1::StageOne, s2: &crate::model::stage2::StageTwo, tok: &TextTokenizer, instruction: &str,
              prev: Option<(&[u8], [f32; 4])>, last: (&[u8], [f32; 4]), steps: usize, seed: u64, previews: bool)
              -> Result<crate::pipeline::Run> {
    use crate::diffusion::gaussian_noise;
    use crate::model::stage1::Action;
    use crate::pipeline::{text_ids, Denoising, Frames, Run, RunSpec};
    let images = frames_to_tensor(&[prev.map(|p| p.0).unwrap_or(last.0), last.0], s2.cfg.vae.image_size)?;
    let b0 = prev.map(|p| p.1).unwrap_or(last.1);
    let actions = [Action { boxes: vec![b0], robot_state: None }, Action { boxes: vec![last.1], robot_state: None }];
    let mut prompt = tok.encode(instruction)?;
    prompt.truncate(s1.cfg.max_prompt_tokens);
    let ls = s2.cfg.vae.latent_size();
    let stage2 = Denoising {
        text_ids: text_ids(s2, tok, instruction)?,
        noise: gaussian_noise(seed, (2, s2.cfg.vae.latent_channels, ls, ls))?,
        steps,
        strength: s2.cfg.strength,
        previews,
        guidance: [s2.cfg.guidance_action, s2.cfg.guidance_text],
    };
    let spec = RunSpec { frames: Frames::Images(images), actions: Some(actions), first_masked: prev.is_none(), prompt_ids: prompt,
                         stage2: Some(stage2), sampling: crate::model::stage1::Sampling::Greedy };
    Run::new(s1, Some(s2), spec)
}

/// Frame-prediction scores of one model (or baseline) at t = 2 and t = 3.
#[derive(Debug, Clone, Default)]
pub struct FrameScores {
    pub windows: u64,
    /// Sums over windows: [t2, t3] of PSNR and SSIM over the whole frame and
    /// over the moving region, and the moving region's sharpness ratio.
    pub psnr: [f64; 2],
    pub psnr_moving: [f64; 2],
    pub ssim: [f64; 2],
    pub ssim_moving: [f64; 2],
    pub sharpness: [f64; 2],
    /// CLIP score (cosine of Φ_V(frame) and ψ(prompt)), summed over both frames.
    pub clip_score: f64,
    /// Hand IoU (Stage I's boxes; none for baselines without boxes).
    pub iou: Option<[f64; 2]>,
    /// Φ_V embeddings of the predicted frames, for the Fréchet distance.
    pub embeddings: Vec<Vec<f32>>,
    /// Sums over windows: [t2, t3] PSNR over the changed region
    /// ([`crate::eval::metrics::changed_mask`] of the true frames, with the boxes)
    /// and the sharpness ratio there.
    pub psnr_changed: [f64; 2],
    pub sharpness_changed: [f64; 2],
    /// With several seeds (t = 2, the changed region): per window, the PSNR
    /// between seed 0's and seed 1's frames, and the best and the mean of
    /// the seeds' PSNRs against the truth.
    pub seed_spread: Vec<f64>,
    pub best_of: f64,
    pub mean_of: f64,
    /// The forming curve (t = 2, seed 0, the changed region): per step, per
    /// window, the PSNR of the step's preview against the final frame.
    pub forming: Vec<Vec<f64>>,
}

impl FrameScores {
    fn mean(&self, v: f64) -> f64 {
        v / self.windows.max(1) as f64
    }
}

/// The median of `v` (NaN for none).
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// `egopm eval stage2`: rows of [`FrameScores`] plus the ground truth's own
/// CLIP score and embeddings (the Fréchet reference).
#[derive(Debug, Clone)]
pub struct Stage2Eval {
    pub rows: Vec<(String, FrameScores)>,
    pub truth_clip_score: f64,
    pub truth_embeddings: Vec<Vec<f32>>,
    /// Seeds each model drew per window.
    pub seeds: usize,
    /// Mean share of the frame the changed region covers (t = 2).
    pub changed_share: f64,
}

impl Stage2Eval {
    pub fn frechet(&self, row: usize) -> Result<f64> {
        crate::eval::metrics::frechet_distance(&self.rows[row].1.embeddings, &self.truth_embeddings)
    }
}

impl fmt::Display for Stage2Eval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.rows.first().map(|r| r.1.windows).unwrap_or(0);
        writeln!(f, "{n} windows; PSNR in dB (whole / moving region), SSIM (whole / moving), sharpness = moving-region gradient ratio (1 = real)")?;
        writeln!(
            f,
            "{:<26} {:>15} {:>15} {:>13} {:>13} {:>11} {:>6} {:>9} {:>13}",
            "model", "PSNR t=2", "PSNR t=3", "SSIM t=2", "SSIM t=3", "sharp 2/3", "CLIP", "Fréchet", "Hand IoU 2/3"
        )?;
        for (i, (name, s)) in self.rows.iter().enumerate() {
            let fd = self.frechet(i).map(|v| format!("{v:.3}")).unwrap_or_else(|_| "-".into());
            let iou = s.iou.map(|v| format!("{:.3}/{:.3}", s.mean(v[0]), s.mean(v[1]))).unwrap_or_else(|| "-".into());
            writeln!(
                f,
                "{:<26} {:>7.2}/{:<7.2} {:>7.2}/{:<7.2} {:>6.3}/{:<6.3} {:>6.3}/{:<6.3} {:>5.2}/{:<5.2} {:>6.3} {:>9} {:>13}",
                name,
                s.mean(s.psnr[0]), s.mean(s.psnr_moving[0]), s.mean(s.psnr[1]), s.mean(s.psnr_moving[1]),
                s.mean(s.ssim[0]), s.mean(s.ssim_moving[0]), s.mean(s.ssim[1]), s.mean(s.ssim_moving[1]),
                s.mean(s.sharpness[0]), s.mean(s.sharpness[1]),
                s.clip_score / (2 * s.windows.max(1)) as f64, fd, iou
            )?;
        }
        writeln!(f, "{:<26} {:>83.3}", "ground truth (CLIP score)", self.truth_clip_score / (2 * n.max(1)) as f64)?;
        writeln!(
            f,
            "\nchanged region (true pixels moving > 8/255 between frames, dilated 1 px, with the boxes; {:.1}% of the frame at t=2), {} seed(s):",
            100.0 * self.changed_share,
            self.seeds
        )?;
        writeln!(f, "{:<26} {:>15} {:>11} {:>12} {:>10} {:>10}  forming curve (median dB, preview k vs final)",
                 "model", "PSNR t=2/t=3", "sharp 2/3", "seed spread", "best-of", "mean-of")?;
        for (name, s) in &self.rows {
            let gen = |v: f64| if s.seed_spread.is_empty() { "-".to_string() } else { format!("{:.2}", s.mean(v)) };
            let spread = if s.seed_spread.is_empty() { "-".into() } else { format!("{:.2}", median(&s.seed_spread)) };
            let curve: Vec<String> = s.forming.iter().map(|v| format!("{:.1}", median(v))).collect();
            writeln!(
                f,
                "{:<26} {:>7.2}/{:<7.2} {:>5.2}/{:<5.2} {:>12} {:>10} {:>10}  {}",
                name, s.mean(s.psnr_changed[0]), s.mean(s.psnr_changed[1]), s.mean(s.sharpness_changed[0]),
                s.mean(s.sharpness_changed[1]), spread, gen(s.best_of), gen(s.mean_of), curve.join(" ")
            )?;
        }
        Ok(())
    }
}

/// Stage II on the test windows: each model draws t = 2 and t = 3 from the
/// two true input frames, their true boxes and the episode's instruction
/// (Stage I predicts the actions, Algorithm 1), with seeded noise per
/// window; copy-last-frame is the baseline on the same windows. The moving
/// region is the union of the last and the next true gripper boxes, grown by
/// 1/32 of the frame; the changed region adds the pixels that change
/// ([`crate::eval::metrics::changed_mask`]). With `seeds` > 1 each model
/// draws every window with that many seeds (seed 0's frames are the ones
/// scored), for the seed spread and best-of/mean-of; seed 0 streams its
/// previews for the forming curve. Frames at Stage II's size (every model's
/// the same); Φ_V reads them averaged down to its own.
#[allow(clippy::too_many_arguments)]
pub fn stage2_eval(
    s1: &crate::model::stage1::StageOne,
    models: &[(String, crate::model::stage2::StageTwo, usize)],
    clip: &Clip,
    tok: &TextTokenizer,
    ds: &Dataset,
    split: &str,
    spec: crate::data::WindowSpec,
    max_windows: Option<usize>,
    seeds: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<Stage2Eval> {
    use crate::eval::metrics::{box_mask, changed_mask, psnr, sharpness_ratio, ssim};
    use crate::pipeline::{at_size, tensor_to_rgb, Event};
    use crate::model::stage1::first_box;

    let m = &ds.manifest;
    let size = models.first().map_or(s1.cfg.clip.image_size, |m| m.1.cfg.vae.image_size);
    for (name, s2, _) in models {
        if s2.cfg.vae.image_size != size {
            return Err(Error::Invalid(format!("{name}: draws {}x{0} frames, the first model {size}x{size}", s2.cfg.vae.image_size)));
        }
    }
    if seeds == 0 {
        return Err(Error::Invalid("seeds must be at least 1".into()));
    }
    let margin = 2.0 * size as f32 / 64.0;
    let mut changed_share = 0.0;
    let (shards, chosen) = chosen_windows(ds, split, spec, max_windows)?;
    let mut rows: Vec<(String, FrameScores)> = vec![("copy last frame".into(), FrameScores::default())];
    rows.extend(models.iter().map(|(n, _, k)| (format!("{n} ({k} steps)"), FrameScores { iou: Some([0.0; 2]), ..Default::default() })));
    let (mut truth_clip, mut truth_emb) = (0.0, Vec::new());
    let embed = |rgb: &[&[u8]]| -> Result<(Vec<Vec<f32>>, Tensor)> {
        let e = l2_normalize(&clip.vision.forward(&at_size(&frames_to_tensor(rgb, size)?, clip.cfg.image_size)?)?)?;
        Ok((e.to_vec2::<f32>()?, e))
    };
    use candle_core::Tensor;
    let mut idx = 0u64;
    for (done, &si) in shards.iter().enumerate() {
        if !chosen.iter().any(|c| c.0 == si) {
            progress(done + 1, shards.len());
            continue;
        }
        let shard = ds.load_shard(si)?;
        for w in spec.windows_of(&shard.episodes, si, m.episode.frame_skip)? {
            if !chosen.contains(&(w.shard, w.episode, w.frames[1].unwrap_or(0))) {
                continue;
            }
            let [f0, f1, f2, f3] = w.frames;
            let (Some(f1), Some(f2), Some(f3)) = (f1, f2, f3) else { continue };
            let first = |f: usize| shard.frame_boxes(f).first().map(|b| b.map(|v| v.clamp(0.0, 1.0)));
            let (Some(b1), Some(b2), Some(b3)) = (first(f1), first(f2), first(f3)) else { continue };
            let b0 = f0.and_then(first);
            let ep = &shard.episodes[w.episode];
            let truth = [shard.frame(size as u32, f2)?, shard.frame(size as u32, f3)?];
            let last = shard.frame(size as u32, f1)?;
            let masks = [box_mask(&[b1, b2], size, margin), box_mask(&[b2, b3], size, margin)];
            let changed = [changed_mask(last, truth[0], size, 8, 1, Some(&masks[0]))?,
                           changed_mask(truth[0], truth[1], size, 8, 1, Some(&masks[1]))?];
            changed_share += changed[0].iter().filter(|&&v| v).count() as f64 / (size * size) as f64;
            let ids = clip.text_ids(tok, &[ep.instruction.as_str()])?;
            let text = l2_normalize(&clip.text.forward(&ids)?)?; // (1, d)
            let (te, tt) = embed(&truth)?;
            truth_clip += tt.matmul(&text.t()?)?.sum_all()?.to_scalar::<f32>()? as f64;
            truth_emb.extend(te);
            let score = |s: &mut FrameScores, pred: [&[u8]; 2], boxes: Option<[[f32; 4]; 2]>| -> Result<()> {
                s.windows += 1;
                for k in 0..2 {
                    s.psnr[k] += psnr(pred[k], truth[k], size, None)?;
                    s.psnr_moving[k] += psnr(pred[k], truth[k], size, Some(&masks[k]))?;
                    s.ssim[k] += ssim(pred[k], truth[k], size, None)?;
                    s.ssim_moving[k] += ssim(pred[k], truth[k], size, Some(&masks[k]))?;
                    s.sharpness[k] += sharpness_ratio(pred[k], truth[k], size, Some(&masks[k]))?;
                    s.psnr_changed[k] += psnr(pred[k], truth[k], size, Some(&changed[k]))?;
                    s.sharpness_changed[k] += sharpness_ratio(pred[k], truth[k], size, Some(&changed[k]))?;
                }
                let (pe, pt) = embed(&pred)?;
                s.clip_score += pt.matmul(&text.t()?)?.sum_all()?.to_scalar::<f32>()? as f64;
                s.embeddings.extend(pe);
                if let (Some(iou), Some(b)) = (s.iou.as_mut(), boxes) {
                    iou[0] += box_iou(&b[0], &b2) as f64;
                    iou[1] += box_iou(&b[1], &b3) as f64;
                }
                Ok(())
            };
            score(&mut rows[0].1, [last, last], None)?;
            let prev = f0.filter(|_| b0.is_some()).map(|f| shard.frame(size as u32, f)).transpose()?;
            let prev = prev.zip(b0);
            for (k, (_, s2, steps)) in models.iter().enumerate() {
                let mut drawn2 = Vec::new(); // each seed's t = 2
                for seed in 0..seeds {
                    // seed 0 is the window's own (as with one seed); the others far from every window's
                    let noise_seed = if seed == 0 { idx } else { idx + 1_000_003 * seed as u64 };
                    let mut run = window_run(s1, s2, tok, &ep.instruction, prev, (last, b1), *steps, noise_seed, seed == 0)?;
                    let mut previews = Vec::new();
                    while let Some(ev) = run.next(s1, Some(s2))? {
                        if let Event::Step { frame: 0, preview: Some(p), .. } = ev {
                            previews.push(tensor_to_rgb(&p)?);
                        }
                    }
                    let r = run.finish()?;
                    let f = r.frames.ok_or_else(|| Error::Invalid("no frames were drawn".into()))?;
                    let (p2, p3) = (tensor_to_rgb(&f.narrow(0, 0, 1)?)?, tensor_to_rgb(&f.narrow(0, 1, 1)?)?);
                    if seed == 0 {
                        let boxes = [first_box(&r.steps[0].action), first_box(&r.steps[1].action)];
                        score(&mut rows[1 + k].1, [&p2, &p3], Some(boxes))?;
                        let s = &mut rows[1 + k].1;
                        s.forming.resize(previews.len().max(s.forming.len()), Vec::new());
                        for (i, p) in previews.iter().enumerate() {
                            s.forming[i].push(psnr(p, &p2, size, Some(&changed[0]))?);
                        }
                    }
                    drawn2.push(p2);
                }
                if seeds > 1 {
                    let s = &mut rows[1 + k].1;
                    s.seed_spread.push(psnr(&drawn2[0], &drawn2[1], size, Some(&changed[0]))?);
                    let p: Vec<f64> = drawn2.iter().map(|d| psnr(d, truth[0], size, Some(&changed[0]))).collect::<Result<_>>()?;
                    s.best_of += p.iter().cloned().fold(f64::MIN, f64::max);
                    s.mean_of += p.iter().sum::<f64>() / p.len() as f64;
                }
            }
            idx += 1;
        }
        progress(done + 1, shards.len());
    }
    let n = rows[0].1.windows.max(1) as f64;
    Ok(Stage2Eval { rows, truth_clip_score: truth_clip, truth_embeddings: truth_emb, seeds, changed_share: changed_share / n })
}

/// The gripper's centre in `frame`, found by matching the gripper's look in
/// `reference` (the pixels inside `ref_box`) within `radius` (normalized) of
/// the box centre: the position of least squared difference. -> normalized
/// (x, y) of the matched box's centre.
pub fn locate(frame: &[u8], reference: &[u8], ref_box: &[f32; 4], size: usize, radius: f32) -> (f32, f32) {
    let s = size as f32;
    let (x0, y0) = ((ref_box[0] * s).floor() as i64, (ref_box[1] * s).floor() as i64);
    let (x1, y1) = ((ref_box[2] * s).ceil().min(s) as i64, (ref_box[3] * s).ceil().min(s) as i64);
    let (w, h) = ((x1 - x0).max(1), (y1 - y0).max(1));
    let r = (radius * s).round() as i64;
    let px = |img: &[u8], x: i64, y: i64, c: usize| img[((y as usize) * size + x as usize) * 3 + c] as f32;
    let mut best = (f32::INFINITY, x0, y0);
    for oy in (y0 - r).max(0)..=(y0 + r).min(size as i64 - h) {
        for ox in (x0 - r).max(0)..=(x0 + r).min(size as i64 - w) {
            let mut d = 0.0;
            for y in 0..h {
                for x in 0..w {
                    if y0 + y < 0 || x0 + x < 0 || y0 + y >= size as i64 || x0 + x >= size as i64 {
                        continue;
                    }
                    for c in 0..3 {
                        let e = px(frame, ox + x, oy + y, c) - px(reference, x0 + x, y0 + y, c);
                        d += e * e;
                    }
                }
            }
            if d < best.0 {
                best = (d, ox, oy);
            }
        }
    }
    (((best.1 as f32) + w as f32 / 2.0) / s, ((best.2 as f32) + h as f32 / 2.0) / s)
}

/// The steering test: per shift, the mean displacement of the drawn
/// gripper at t = 2 from where the unshifted run drew it, and the share of
/// windows where it moved at least half the commanded shift that way.
#[derive(Debug, Clone)]
pub struct Steering {
    pub windows: usize,
    /// (commanded shift, mean found shift, share followed)
    pub rows: Vec<([f32; 2], [f64; 2], f64)>,
    /// The locator on the true t = 2 frame: mean distance of its answer from
    /// the true box centre (its own error, for scale).
    pub locator_error: f64,
    /// Rows of panels: the last frame, then the drawn t = 2 of each shift
    /// (the commanded box drawn), for the first windows.
    pub sheet: image::RgbImage,
}

impl fmt::Display for Steering {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{} windows; the locator's own error on true frames: {:.3} (normalized)", self.windows, self.locator_error)?;
        writeln!(f, "{:>16} {:>20} {:>9}", "commanded dx,dy", "drawn gripper dx,dy", "followed")?;
        for (s, m, p) in &self.rows {
            writeln!(f, "{:>7.2},{:<8.2} {:>9.3},{:<10.3} {:>8.1}%", s[0], s[1], m[0], m[1], 100.0 * p)?;
        }
        Ok(())
    }
}

/// Windows of a split, one in every `stride`, with all four frames and boxes.
fn full_windows(ds: &Dataset, split: &str, spec: crate::data::WindowSpec, n: usize) -> Result<Vec<(usize, crate::data::window::Window)>> {
    let m = &ds.manifest;
    let mut all = Vec::new();
    for (i, _) in m.shards_of(split) {
        all.extend(spec.windows_of(&ds.shard_episodes(i)?, i, m.episode.frame_skip)?.into_iter().map(|w| (i, w)));
    }
    let keep: std::collections::BTreeSet<(usize, usize, usize)> = crate::data::window::sample(&all.iter().map(|x| x.1.clone()).collect::<Vec<_>>(), n, 1)
        .iter()
        .map(|w| (w.shard, w.episode, w.frames[1].unwrap_or(0)))
        .collect();
    Ok(all.into_iter().filter(|(_, w)| w.frames.iter().all(|f| f.is_some()) && keep.contains(&(w.shard, w.episode, w.frames[1].unwrap_or(0)))).collect())
}

/// Runs the steering test on `n` windows (seeded) with `shifts`.
#[allow(clippy::too_many_arguments)]
pub fn steering(
    s1: &crate::model::stage1::StageOne,
    s2: &crate::model::stage2::StageTwo,
    steps: usize,
    tok: &TextTokenizer,
    ds: &Dataset,
    split: &str,
    spec: crate::data::WindowSpec,
    n: usize,
    shifts: &[[f32; 2]],
    sheet_rows: usize,
) -> Result<Steering> {
    use crate::pipeline::tensor_to_rgb;
    let size = s2.cfg.vae.image_size;
    let windows = full_windows(ds, split, spec, n)?;
    let mut sums = vec![([0f64; 2], 0usize); shifts.len()];
    let (mut loc_err, mut used) = (0.0, 0usize);
    let factor = (256 / size as u32).max(1);
    let ps = size as u32 * factor;
    let cols = 1 + shifts.len() as u32;
    let rows = sheet_rows.min(windows.len()) as u32;
    let mut sheet = image::RgbImage::from_pixel(cols * (ps + 4), rows * (ps + 4) + 14, crate::render::draw::BLACK);
    for (k, s) in shifts.iter().enumerate() {
        let x = ((k as u32 + 1) * (ps + 4)) as i64;
        crate::render::draw::draw_text(&mut sheet, x, 2, &format!("shift {:+.2},{:+.2}", s[0], s[1]), 1, crate::render::draw::WHITE);
    }
    crate::render::draw::draw_text(&mut sheet, 0, 2, "t=1 (input)", 1, crate::render::draw::WHITE);
    let mut shard_cache: Option<(usize, crate::data::shard::Shard)> = None;
    for (wi, (si, w)) in windows.iter().enumerate() {
        if shard_cache.as_ref().map(|c| c.0) != Some(*si) {
            shard_cache = Some((*si, ds.load_shard(*si)?));
        }
        let shard = &shard_cache.as_ref().unwrap().1;
        let [Some(f0), Some(f1), Some(f2), Some(_)] = w.frames else { continue };
        let first = |f: usize| shard.frame_boxes(f).first().map(|b| b.map(|v| v.clamp(0.0, 1.0)));
        let (Some(b0), Some(b1), Some(b2)) = (first(f0), first(f1), first(f2)) else { continue };
        let ep = &shard.episodes[w.episode];
        let (prev, last, truth2) = (shard.frame(size as u32, f0)?, shard.frame(size as u32, f1)?, shard.frame(size as u32, f2)?);
        let (gx, gy) = locate(truth2, last, &b1, size, 0.3);
        loc_err += (((gx - (b2[0] + b2[2]) / 2.0).powi(2) + (gy - (b2[1] + b2[3]) / 2.0).powi(2)) as f64).sqrt();
        used += 1;
        let row = wi as u32;
        if row < rows {
            let mut p = crate::render::draw::frame_image(last, size as u32, factor)?;
            crate::render::draw::draw_box(&mut p, &b1, 0, 0, ps, 2, crate::render::draw::WHITE);
            image::imageops::overlay(&mut sheet, &p, 0, (14 + row * (ps + 4)) as i64);
        }
        let mut base = None;
        for (k, shift) in shifts.iter().enumerate() {
            let mut run = window_run(s1, s2, tok, &ep.instruction, Some((prev, b0)), (last, b1), steps, wi as u64, false)?;
            run.steer(*shift);
            // Stage I, t = 2's denoising, its decode: stop once t = 2 is drawn
            while run.frames().is_empty() {
                if run.next(s1, Some(s2))?.is_none() {
                    break;
                }
            }
            let drawn = tensor_to_rgb(&run.frames()[0])?;
            let commanded = crate::model::stage1::first_box(&run.outputs()[0].action);
            let c = locate(&drawn, last, &b1, size, 0.3);
            if k == 0 {
                base = Some(c);
            }
            let b = base.unwrap_or(c);
            let d = [(c.0 - b.0) as f64, (c.1 - b.1) as f64];
            sums[k].0[0] += d[0];
            sums[k].0[1] += d[1];
            let norm = ((shift[0] * shift[0] + shift[1] * shift[1]) as f64).sqrt();
            if norm > 0.0 && (d[0] * shift[0] as f64 + d[1] * shift[1] as f64) / norm >= 0.5 * norm {
                sums[k].1 += 1;
            }
            if row < rows {
                let mut p = crate::render::draw::frame_image(&drawn, size as u32, factor)?;
                crate::render::draw::draw_box(&mut p, &commanded, 0, 0, ps, 2, crate::render::draw::YELLOW);
                image::imageops::overlay(&mut sheet, &p, ((k as u32 + 1) * (ps + 4)) as i64, (14 + row * (ps + 4)) as i64);
            }
        }
    }
    let nw = used.max(1) as f64;
    let rows = shifts.iter().zip(&sums).map(|(s, (d, c))| (*s, [d[0] / nw, d[1] / nw], *c as f64 / nw)).collect();
    Ok(Steering { windows: used, rows, locator_error: loc_err / nw, sheet })
}

/// A contact sheet of Stage II on `n` windows (seeded): the two input frames,
/// the true t = 2 and t = 3 (true boxes white), the drawn t = 2 and t = 3
/// (Stage I's boxes yellow and magenta).
#[allow(clippy::too_many_arguments)]
pub fn stage2_sheet(
    s1: &crate::model::stage1::StageOne,
    s2: &crate::model::stage2::StageTwo,
    steps: usize,
    tok: &TextTokenizer,
    ds: &Dataset,
    split: &str,
    spec: crate::data::WindowSpec,
    n: usize,
) -> Result<image::RgbImage> {
    use crate::render::draw::{draw_box, draw_text, frame_image, BLACK, MAGENTA, WHITE, YELLOW};
    use crate::pipeline::tensor_to_rgb;
    use crate::model::stage1::first_box;
    let size = s2.cfg.vae.image_size;
    let windows = full_windows(ds, split, spec, n)?;
    let factor = (192 / size as u32).max(1); // panels of about 192 px, whatever the frame size
    let ps = size as u32 * factor;
    let heads = ["t=0", "t=1", "true t=2", "true t=3", "drawn t=2", "drawn t=3"];
    let mut sheet = image::RgbImage::from_pixel(6 * (ps + 4) + 170, windows.len() as u32 * (ps + 4) + 14, BLACK);
    for (k, h) in heads.iter().enumerate() {
        draw_text(&mut sheet, (k as u32 * (ps + 4)) as i64, 2, h, 1, WHITE);
    }
    for (wi, (si, w)) in windows.iter().enumerate() {
        let shard = ds.load_shard(*si)?;
        let [Some(f0), Some(f1), Some(f2), Some(f3)] = w.frames else { continue };
        let first = |f: usize| shard.frame_boxes(f).first().map(|b| b.map(|v| v.clamp(0.0, 1.0)));
        let (Some(b0), Some(b1), Some(b2), Some(b3)) = (first(f0), first(f1), first(f2), first(f3)) else { continue };
        let ep = &shard.episodes[w.episode];
        let fr: Vec<&[u8]> = [f0, f1, f2, f3].iter().map(|&f| shard.frame(size as u32, f)).collect::<Result<_>>()?;
        let mut run = window_run(s1, s2, tok, &ep.instruction, Some((fr[0], b0)), (fr[1], b1), steps, wi as u64, false)?;
        run.run_to_end(s1, Some(s2))?;
        let r = run.finish()?;
        let f = r.frames.ok_or_else(|| Error::Invalid("no frames were drawn".into()))?;
        let drawn = [tensor_to_rgb(&f.narrow(0, 0, 1)?)?, tensor_to_rgb(&f.narrow(0, 1, 1)?)?];
        let pred = [first_box(&r.steps[0].action), first_box(&r.steps[1].action)];
        let y = (14 + wi as u32 * (ps + 4)) as i64;
        let panels: [(&[u8], Option<([f32; 4], image::Rgb<u8>)>); 6] = [
            (fr[0], Some((b0, WHITE))), (fr[1], Some((b1, WHITE))), (fr[2], Some((b2, WHITE))), (fr[3], Some((b3, WHITE))),
            (&drawn[0], Some((pred[0], YELLOW))), (&drawn[1], Some((pred[1], MAGENTA))),
        ];
        for (k, (rgb, bx)) in panels.iter().enumerate() {
            let mut p = frame_image(rgb, size as u32, factor)?;
            if let Some((b, c)) = bx {
                draw_box(&mut p, b, 0, 0, ps, 1, *c);
            }
            image::imageops::overlay(&mut sheet, &p, (k as u32 * (ps + 4)) as i64, y);
        }
        draw_text(&mut sheet, (6 * (ps + 4)) as i64, y + 4, &shard.task, 1, WHITE);
    }
    Ok(sheet)
}

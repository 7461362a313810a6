//! Stage II's frames on a split's windows (`egopm eval stage2`): PSNR, SSIM,
//! sharpness, the changed region, seeds, the forming curve, CLIP score,
//! Fréchet distance, against copying the last frame.

use std::fmt;

use crate::model::clip::{frames_to_tensor, Clip};
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::geometry::box_iou;
use crate::model::layers::l2_normalize;
use crate::model::tokenizer::TextTokenizer;
use super::windows::*;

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
            let Some((b0, b1, b2, b3)) = window_boxes(&shard, &w) else { continue };
            let (Some(f1), Some(f2), Some(f3)) = (f1, f2, f3) else { continue };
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

//! Stage I on a split's windows against its baselines (`egopm eval stage1`):
//! copy-last, constant velocity, the blind box model.

use std::fmt;

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::geometry::{box_giou, box_iou};
use crate::model::tokenizer::TextTokenizer;
use super::windows::*;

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
            let Some((b0, b1, b2, b3)) = window_boxes(&shard, w) else { continue };
            let (Some(f1), Some(f2), Some(f3)) = (f1, f2, f3) else { continue };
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
                    states: 2,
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

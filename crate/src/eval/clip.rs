//! The CLIP's zero-shot task accuracy on a split (`egopm eval clip`).

use std::collections::BTreeMap;
use std::fmt;

use crate::model::clip::{frames_to_tensor, Clip};
use crate::data::Dataset;
use crate::error::{Error, Result};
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

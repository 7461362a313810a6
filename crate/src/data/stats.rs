//! Per-task dataset statistics (`egopm data stats`).

use std::collections::BTreeMap;
use std::fmt;

use crate::data::dataset::Dataset;
use crate::data::window::WindowSpec;
use crate::error::Result;

/// Statistics of one task (or of all tasks together).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TaskStats {
    pub episodes: u64,
    pub frames: u64,
    pub successes: u64,
    /// Sum of environment steps run, over episodes.
    pub env_steps: u64,
    /// Frames with at least one box.
    pub frames_with_box: u64,
    /// Sums over boxed frames of box width and height (normalized).
    sum_w: f64,
    sum_h: f64,
    /// Sum of box-centre displacement between states one stride apart
    /// (normalized image units), and the number of such pairs.
    sum_motion: f64,
    motion_pairs: u64,
    /// Windows a stride of `stride_steps` gives (t = 0 masked or not).
    pub windows: u64,
}

impl TaskStats {
    /// Fraction of episodes the expert succeeded in.
    pub fn success_rate(&self) -> f64 {
        ratio(self.successes as f64, self.episodes as f64)
    }
    /// Mean box width and height, normalized.
    pub fn mean_box_wh(&self) -> (f64, f64) {
        let n = self.frames_with_box as f64;
        (ratio(self.sum_w, n), ratio(self.sum_h, n))
    }
    /// Mean distance the box centre moves between consecutive states.
    pub fn mean_motion(&self) -> f64 {
        ratio(self.sum_motion, self.motion_pairs as f64)
    }
    /// Mean environment steps per episode.
    pub fn mean_env_steps(&self) -> f64 {
        ratio(self.env_steps as f64, self.episodes as f64)
    }

    fn add(&mut self, o: &TaskStats) {
        self.episodes += o.episodes;
        self.frames += o.frames;
        self.successes += o.successes;
        self.env_steps += o.env_steps;
        self.frames_with_box += o.frames_with_box;
        self.sum_w += o.sum_w;
        self.sum_h += o.sum_h;
        self.sum_motion += o.sum_motion;
        self.motion_pairs += o.motion_pairs;
        self.windows += o.windows;
    }
}

fn ratio(a: f64, b: f64) -> f64 {
    if b > 0.0 {
        a / b
    } else {
        0.0
    }
}

/// Statistics of a dataset, per task, for the chosen splits.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStats {
    pub splits: Vec<String>,
    pub spec: WindowSpec,
    /// Frame size the box sizes are also shown in (pixels).
    pub frame_size: u32,
    pub per_task: BTreeMap<String, TaskStats>,
    /// Task order as in the manifest.
    pub order: Vec<String>,
}

impl DatasetStats {
    /// All tasks together.
    pub fn total(&self) -> TaskStats {
        let mut t = TaskStats::default();
        for s in self.per_task.values() {
            t.add(s);
        }
        t
    }
}

/// Reads every shard of `splits` (all splits when empty) and gathers
/// statistics; `progress(done, total)` is called after each shard.
pub fn dataset_stats(
    ds: &Dataset,
    splits: &[String],
    spec: WindowSpec,
    mut progress: impl FnMut(usize, usize),
) -> Result<DatasetStats> {
    let m = &ds.manifest;
    let k = spec.frames_per_state(m.episode.frame_skip)?;
    let chosen: Vec<usize> = (0..m.shards.len())
        .filter(|&i| splits.is_empty() || splits.contains(&m.shards[i].split))
        .collect();
    let mut per_task: BTreeMap<String, TaskStats> = BTreeMap::new();
    for (done, &i) in chosen.iter().enumerate() {
        let shard = ds.load_shard(i)?;
        let st = per_task.entry(shard.task.clone()).or_default();
        st.windows += spec.windows(&shard, i, m.episode.frame_skip)?.len() as u64;
        for ep in &shard.episodes {
            st.episodes += 1;
            st.frames += ep.n_frames as u64;
            st.successes += ep.success as u64;
            st.env_steps = st.env_steps.saturating_add(ep.env_steps);
            let centre = |f: usize| {
                shard.frame_boxes(f).first().map(|b| (0.5 * (b[0] + b[2]) as f64, 0.5 * (b[1] + b[3]) as f64))
            };
            for f in ep.frame_start..ep.frame_start + ep.n_frames {
                if let Some(b) = shard.frame_boxes(f).first() {
                    st.frames_with_box += 1;
                    st.sum_w += (b[2] - b[0]) as f64;
                    st.sum_h += (b[3] - b[1]) as f64;
                }
                if f + k < ep.frame_start + ep.n_frames {
                    if let (Some(a), Some(b)) = (centre(f), centre(f + k)) {
                        st.sum_motion += ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
                        st.motion_pairs += 1;
                    }
                }
            }
        }
        progress(done + 1, chosen.len());
    }
    let order = m.tasks.iter().map(|t| t.name.clone()).filter(|t| per_task.contains_key(t)).collect();
    let frame_size = m.resolutions.iter().copied().max().unwrap_or(64);
    Ok(DatasetStats { splits: splits.to_vec(), spec, frame_size, per_task, order })
}

impl fmt::Display for DatasetStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let splits = if self.splits.is_empty() { "all splits".to_string() } else { self.splits.join("+") };
        writeln!(
            f,
            "# {splits}; motion = mean box-centre shift between states {} env steps apart; box size in px at {}x{}",
            self.spec.stride_steps, self.frame_size, self.frame_size
        )?;
        writeln!(
            f,
            "{:<22} {:>8} {:>8} {:>8} {:>9} {:>8} {:>13} {:>8} {:>8}",
            "task", "episodes", "frames", "success", "steps/ep", "boxed", "box w x h px", "motion", "windows"
        )?;
        let px = self.frame_size as f64;
        let row = |f: &mut fmt::Formatter<'_>, name: &str, s: &TaskStats| {
            let (w, h) = s.mean_box_wh();
            writeln!(
                f,
                "{:<22} {:>8} {:>8} {:>7.1}% {:>9.1} {:>7.1}% {:>13} {:>8.4} {:>8}",
                name,
                s.episodes,
                s.frames,
                100.0 * s.success_rate(),
                s.mean_env_steps(),
                100.0 * ratio(s.frames_with_box as f64, s.frames as f64),
                format!("{:.1} x {:.1}", w * px, h * px),
                s.mean_motion(),
                s.windows
            )
        };
        for name in &self.order {
            row(f, name, &self.per_task[name])?;
        }
        row(f, "all", &self.total())
    }
}

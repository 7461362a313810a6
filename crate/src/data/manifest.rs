//! The dataset manifest (`manifest.json`), written by `tools/metaworld/generate.py`.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The only on-disk format version this build reads (manifest and shards).
pub const FORMAT_VERSION: u64 = 1;
/// The value of the manifest's `format` key.
pub const FORMAT_NAME: &str = "egopm-episodes";

/// The whole dataset's description: what was generated, how, and where.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    /// Always [`FORMAT_NAME`].
    pub format: String,
    /// On-disk format version; must equal [`FORMAT_VERSION`].
    pub format_version: u64,
    /// The generator that wrote the shards (same seed + version = same bytes).
    pub generator_version: String,
    /// Default domain of the episodes ("metaworld"; episodes carry their own).
    pub domain: String,
    /// Simulator and library versions used.
    #[serde(default)]
    pub versions: BTreeMap<String, String>,
    /// Camera and render settings.
    pub render: RenderSettings,
    /// Frame sizes stored in every shard (`rgb_<size>` tensors); always has 64.
    pub resolutions: Vec<u32>,
    /// Most boxes a frame can hold (rows of the `boxes` tensor).
    pub max_boxes: usize,
    /// How episodes were run and stored.
    pub episode: EpisodeSettings,
    /// Names of the phases; shards store a frame's phase as an index here.
    pub phases: Vec<String>,
    /// The tasks, with their instructions and narrations.
    pub tasks: Vec<TaskInfo>,
    /// Seed range per split (`train`, `val`, `test`).
    pub splits: BTreeMap<String, SplitInfo>,
    /// Episode and frame counts per split.
    pub counts: BTreeMap<String, Counts>,
    /// Every shard file, relative to the manifest's directory.
    pub shards: Vec<ShardInfo>,
}

/// Camera and renderer settings recorded by the generator.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RenderSettings {
    /// MuJoCo camera name.
    pub camera: String,
    /// Whether frames (and boxes) were rotated 180 degrees.
    pub rotate_180: bool,
    /// Size the scene was rendered at (smaller sizes are 2x2 means).
    pub render_size: u32,
    /// Anything else the generator recorded (shadows, anti-aliasing, …).
    #[serde(flatten)]
    pub other: BTreeMap<String, serde_json::Value>,
}

/// How an episode was run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeSettings {
    /// A frame is stored every `frame_skip` environment steps.
    pub frame_skip: u32,
    /// Frames kept after the first success.
    pub post_success_frames: u32,
    /// Environment steps before an unsuccessful episode is cut.
    pub max_env_steps: u32,
}

/// One task: its instruction paraphrases, its phases and their narrations.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TaskInfo {
    /// Task name, e.g. "pick-place".
    pub name: String,
    /// Instructions; the first is canonical.
    pub instructions: Vec<String>,
    /// The expert's phases in order.
    pub phases: Vec<String>,
    /// Narration per phase.
    pub narrations: BTreeMap<String, String>,
}

/// The seeds of one split: per task, episodes `seed_start..seed_end`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SplitInfo {
    pub seed_start: u64,
    pub seed_end: u64,
    pub episodes_per_task: u64,
}

/// Episode and frame counts.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct Counts {
    pub episodes: u64,
    pub frames: u64,
}

/// One shard as the manifest lists it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ShardInfo {
    /// Path relative to the manifest's directory.
    pub file: String,
    pub split: String,
    pub task: String,
    pub episodes: u64,
    pub frames: u64,
    /// File size in bytes (a shorter file is reported as truncated).
    pub bytes: u64,
    /// Episode seeds, in the shard's order.
    pub seeds: Vec<u64>,
}

impl Manifest {
    /// Parses and validates a manifest; `file` names it in errors.
    pub fn from_json(text: &str, file: &str) -> Result<Self> {
        let value: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| Error::format(file, format!("not valid JSON: {e}")))?;
        // Check the version before the schema, so an old or new file gets
        // the version message rather than a missing-field one.
        match value.get("format").and_then(|v| v.as_str()) {
            Some(FORMAT_NAME) => {}
            other => {
                return Err(Error::format(
                    file,
                    format!("not an egopm episode manifest (format is {other:?}, expected {FORMAT_NAME:?})"),
                ))
            }
        }
        let found = value.get("format_version").and_then(|v| v.as_u64()).unwrap_or(0);
        if found != FORMAT_VERSION {
            return Err(Error::Version { file: file.into(), found, expected: FORMAT_VERSION });
        }
        let m: Manifest = serde_json::from_value(value)
            .map_err(|e| Error::format(file, format!("manifest does not match the format: {e}")))?;
        m.validate(file)?;
        Ok(m)
    }

    /// Checks the manifest's internal consistency.
    pub fn validate(&self, file: &str) -> Result<()> {
        let bad = |msg: String| Err(Error::format(file, msg));
        if !self.resolutions.contains(&64) {
            return bad(format!("resolutions {:?} must include 64", self.resolutions));
        }
        if self.max_boxes == 0 {
            return bad("max_boxes must be at least 1".into());
        }
        if self.episode.frame_skip == 0 {
            return bad("episode.frame_skip must be at least 1".into());
        }
        if self.phases.len() > 256 {
            return bad(format!("{} phases do not fit the u8 phase tensor", self.phases.len()));
        }
        if let Some(t) = self.tasks.iter().find(|t| t.instructions.is_empty() || t.instructions.iter().any(|i| i.trim().is_empty())) {
            return bad(format!("task {} needs at least one non-empty instruction", t.name));
        }
        let mut counts: BTreeMap<String, Counts> = BTreeMap::new();
        for s in &self.shards {
            if self.task(&s.task).is_none() {
                return bad(format!("shard {} names task {:?}, which is not in `tasks`", s.file, s.task));
            }
            let Some(split) = self.splits.get(&s.split) else {
                return bad(format!("shard {} names split {:?}, which is not in `splits`", s.file, s.split));
            };
            if s.seeds.len() as u64 != s.episodes {
                return bad(format!("shard {} lists {} seeds for {} episodes", s.file, s.seeds.len(), s.episodes));
            }
            if let Some(seed) = s.seeds.iter().find(|&&x| x < split.seed_start || x >= split.seed_end) {
                return bad(format!(
                    "shard {} has seed {seed}, outside split {} ({}..{})",
                    s.file, s.split, split.seed_start, split.seed_end
                ));
            }
            let c = counts.entry(s.split.clone()).or_default();
            c.episodes += s.episodes;
            c.frames += s.frames;
        }
        let mut ranges: Vec<(&String, &SplitInfo)> = self.splits.iter().collect();
        ranges.sort_by_key(|(_, s)| s.seed_start);
        for w in ranges.windows(2) {
            if w[0].1.seed_end > w[1].1.seed_start {
                return bad(format!("splits {} and {} share seeds", w[0].0, w[1].0));
            }
        }
        if counts != self.counts {
            return bad(format!("`counts` {:?} disagree with the shards {:?}", self.counts, counts));
        }
        Ok(())
    }

    /// The task called `name`.
    pub fn task(&self, name: &str) -> Option<&TaskInfo> {
        self.tasks.iter().find(|t| t.name == name)
    }

    /// The index of phase `name` in [`Manifest::phases`].
    pub fn phase_index(&self, name: &str) -> Option<usize> {
        self.phases.iter().position(|p| p == name)
    }

    /// The shards of one split, with their index in [`Manifest::shards`].
    pub fn shards_of<'a>(&'a self, split: &'a str) -> impl Iterator<Item = (usize, &'a ShardInfo)> + 'a {
        self.shards.iter().enumerate().filter(move |(_, s)| s.split == split)
    }
}

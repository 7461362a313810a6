//! Training windows of consecutive states for CoSMo (paper, Appendix II,
//! "Training Details" and Algorithm 1).
//!
//! A window is four states `t = 0, 1, 2, 3`, one every `stride_steps`
//! environment steps. Stage I predicts `t = 2` from `(t = 0, t = 1)`, then
//! `t = 3` from `(t = 1, t̂ = 2)`. Where `t = 0` would fall before the
//! episode starts, it is the paper's `[MASK]` state: a zero-initialized
//! frame with no boxes and zero robot state ([`State::mask`]): the windows
//! whose `t = 1` is among an episode's first `stride / frame_skip` frames
//! (two at the defaults). With [`MaskPolicy::Always`] every window masks
//! `t = 0`, as Algorithm 1 writes it.

use crate::data::shard::{EpisodeMeta, Shard};
use crate::geometry::BBox;
use crate::error::{Error, Result};

/// When `t = 0` is replaced by the `[MASK]` state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MaskPolicy {
    /// Only when `t = 0` precedes the episode (no history yet).
    #[default]
    WhenMissing,
    /// Always: the model sees `([MASK], t = 1)`, as in Algorithm 1.
    Always,
}

/// How windows are cut from episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowSpec {
    /// Environment steps between consecutive states; a multiple of the
    /// dataset's `frame_skip`. Default 8 (every second stored frame).
    pub stride_steps: u32,
    /// When `t = 0` is masked.
    pub mask: MaskPolicy,
}

impl Default for WindowSpec {
    fn default() -> Self {
        WindowSpec { stride_steps: 8, mask: MaskPolicy::WhenMissing }
    }
}

/// One window: the frame index (in its shard) of each state, `None` = `[MASK]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// Index of the shard in the manifest (or in whatever list the caller keeps).
    pub shard: usize,
    /// Episode index within the shard.
    pub episode: usize,
    /// Frames of t = 0..3; only t = 0 can be `None`.
    pub frames: [Option<usize>; 4],
}

impl Window {
    /// Whether `t = 0` is the `[MASK]` state.
    pub fn is_masked(&self) -> bool {
        self.frames[0].is_none()
    }
}

/// One state of a window: frame, hand boxes and robot state.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// True for the `[MASK]` state.
    pub masked: bool,
    /// (size, size, 3) u8; all zero when masked.
    pub rgb: Vec<u8>,
    /// Hand boxes (none when masked).
    pub boxes: Vec<BBox>,
    /// End-effector xyz (zero when masked).
    pub ee_xyz: [f32; 3],
    /// Gripper opening (zero when masked).
    pub gripper: f32,
    /// Phase index, `None` when masked.
    pub phase: Option<u8>,
    /// Narration of the frame, empty when masked.
    pub narration: String,
    /// Environment step, `None` when masked.
    pub env_step: Option<i32>,
}

impl State {
    /// The `[MASK]` state: zero-initialized, as the paper's `t = 0`.
    pub fn mask(size: u32) -> State {
        State {
            masked: true,
            rgb: vec![0; size as usize * size as usize * 3],
            boxes: Vec::new(),
            ee_xyz: [0.0; 3],
            gripper: 0.0,
            phase: None,
            narration: String::new(),
            env_step: None,
        }
    }
}

impl WindowSpec {
    /// Checks the stride against the dataset's frame skip; returns the
    /// stride in stored frames.
    pub fn frames_per_state(&self, frame_skip: u32) -> Result<usize> {
        if self.stride_steps == 0 || frame_skip == 0 || self.stride_steps % frame_skip != 0 {
            return Err(Error::Invalid(format!(
                "window stride {} env steps is not a positive multiple of the dataset's frame skip ({frame_skip} steps)",
                self.stride_steps
            )));
        }
        Ok((self.stride_steps / frame_skip) as usize)
    }

    /// All windows of one shard, episode by episode, in order.
    pub fn windows(&self, shard: &Shard, shard_index: usize, frame_skip: u32) -> Result<Vec<Window>> {
        self.windows_of(&shard.episodes, shard_index, frame_skip)
    }

    /// All windows of a shard's episodes (from [`Shard::episodes`] or
    /// [`crate::data::Dataset::shard_episodes`], which reads only the header).
    pub fn windows_of(&self, episodes: &[EpisodeMeta], shard_index: usize, frame_skip: u32) -> Result<Vec<Window>> {
        let k = self.frames_per_state(frame_skip)?;
        let mut out = Vec::new();
        for (e, ep) in episodes.iter().enumerate() {
            // t1 = a, t2 = a + k, t3 = a + 2k must lie in the episode.
            for a in 0..ep.n_frames.saturating_sub(2 * k) {
                let t0 = match self.mask {
                    MaskPolicy::Always => None,
                    MaskPolicy::WhenMissing => a.checked_sub(k).map(|x| ep.frame_start + x),
                };
                let at = |j: usize| Some(ep.frame_start + a + j * k);
                out.push(Window { shard: shard_index, episode: e, frames: [t0, at(0), at(1), at(2)] });
            }
        }
        Ok(out)
    }
}

/// The four states of a window at frame size `size`.
pub fn window_states(shard: &Shard, w: &Window, size: u32) -> Result<[State; 4]> {
    let state = |f: Option<usize>| -> Result<State> {
        let Some(i) = f else { return Ok(State::mask(size)) };
        let (e, j) = shard
            .locate(i)
            .ok_or_else(|| Error::Invalid(format!("{}: window frame {i} out of range", shard.name)))?;
        Ok(State {
            masked: false,
            rgb: shard.frame(size, i)?.to_vec(),
            boxes: shard.frame_boxes(i).to_vec(),
            ee_xyz: shard.ee_xyz[i],
            gripper: shard.gripper[i],
            phase: Some(shard.phase[i]),
            narration: shard.episodes[e].narrations[j].clone(),
            env_step: Some(shard.env_step[i]),
        })
    };
    Ok([state(w.frames[0])?, state(w.frames[1])?, state(w.frames[2])?, state(w.frames[3])?])
}

/// Picks `n` of `items` without replacement (all of them if fewer), seeded;
/// the order of the pick is random too.
pub fn sample<T: Clone>(items: &[T], n: usize, seed: u64) -> Vec<T> {
    let mut idx: Vec<usize> = (0..items.len()).collect();
    let mut rng = crate::rng::SplitMix64::new(seed);
    let n = n.min(items.len());
    for i in 0..n {
        let j = i + rng.below((idx.len() - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx[..n].iter().map(|&i| items[i].clone()).collect()
}

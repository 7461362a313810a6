//! One shard: whole episodes of one task and split, as safetensors.
//!
//! The layout (written by `tools/metaworld/mwgen/shards.py`), `n` frames:
//!
//! | tensor      | dtype | shape            |
//! |-------------|-------|------------------|
//! | `rgb_64`    | U8    | (n, 64, 64, 3)   |
//! | `rgb_128`   | U8    | (n, 128, 128, 3) (when the manifest lists 128) |
//! | `boxes`     | F32   | (n, max_boxes, 4), normalized xyxy |
//! | `box_count` | U8    | (n,)             |
//! | `ee_xyz`    | F32   | (n, 3)           |
//! | `gripper`   | F32   | (n,)             |
//! | `action`    | F32   | (n, 4)           |
//! | `phase`     | U8    | (n,)             |
//! | `env_step`  | I32   | (n,)             |
//!
//! The header's `__metadata__["egopm"]` is JSON: `format_version`,
//! `generator_version`, `split`, `task` and per-episode metadata
//! ([`EpisodeMeta`]).

use std::collections::{BTreeMap, HashMap};

use safetensors::{tensor::TensorView, Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::data::manifest::FORMAT_VERSION;
use crate::error::{Error, Result};
use crate::io::safetensors::header_len;

use crate::geometry::BBox;

/// One episode's metadata, from the shard header.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeMeta {
    /// `split/task/seed`, unique in the dataset.
    pub id: String,
    /// "metaworld" for robot data; another domain (a human hand) may follow.
    pub domain: String,
    pub task: String,
    pub seed: u64,
    /// Index of the instruction among the task's paraphrases.
    pub instruction_index: usize,
    /// The episode's prompt.
    pub instruction: String,
    /// Whether the expert succeeded within the step limit.
    pub success: bool,
    /// First environment step at which the task succeeded, -1 if never.
    pub first_success_step: i64,
    /// Environment steps run.
    pub env_steps: u64,
    /// First frame of the episode in the shard's tensors.
    pub frame_start: usize,
    /// Frames stored.
    pub n_frames: usize,
    /// One narration sentence per frame.
    pub narrations: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct ShardMeta {
    format_version: u64,
    generator_version: String,
    split: String,
    task: String,
    episodes: Vec<EpisodeMeta>,
}

/// A shard in memory, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Shard {
    /// The file name used in error messages.
    pub name: String,
    pub generator_version: String,
    pub split: String,
    pub task: String,
    pub episodes: Vec<EpisodeMeta>,
    /// `rgb[size]`: (n, size, size, 3) u8, row-major.
    pub rgb: BTreeMap<u32, Vec<u8>>,
    /// Rows per frame in `boxes`.
    pub max_boxes: usize,
    /// (n · max_boxes) boxes.
    pub boxes: Vec<BBox>,
    pub box_count: Vec<u8>,
    pub ee_xyz: Vec<[f32; 3]>,
    pub gripper: Vec<f32>,
    pub action: Vec<[f32; 4]>,
    pub phase: Vec<u8>,
    pub env_step: Vec<i32>,
}

fn view<'a>(st: &SafeTensors<'a>, file: &str, name: &str, dtype: Dtype, shape: &[usize]) -> Result<TensorView<'a>> {
    let t = st
        .tensor(name)
        .map_err(|_| Error::format(file, format!("tensor `{name}` is missing")))?;
    if t.dtype() != dtype {
        return Err(Error::format(file, format!("tensor `{name}` is {:?}, expected {dtype:?}", t.dtype())));
    }
    if t.shape() != shape {
        return Err(Error::format(file, format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape())));
    }
    Ok(t)
}

fn f32s(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn rows<const K: usize>(v: Vec<f32>) -> Vec<[f32; K]> {
    v.chunks_exact(K).map(|c| std::array::from_fn(|i| c[i])).collect()
}

/// Reads only the episode metadata from the start of a shard file's bytes
/// (`head` must hold at least the whole header; see [`header_len`]).
pub fn episodes_from_header(head: &[u8], name: &str) -> Result<Vec<EpisodeMeta>> {
    let n = header_len(head, name)?;
    let json = head
        .get(8..8 + n)
        .ok_or_else(|| Error::format(name, "header is cut short; truncated file?"))?;
    let header: serde_json::Value =
        serde_json::from_slice(json).map_err(|e| Error::format(name, format!("header is not JSON: {e}")))?;
    let meta = header.get("__metadata__").and_then(|m| m.get("egopm")).and_then(|v| v.as_str());
    Ok(parse_meta(meta, name)?.episodes)
}

/// The `egopm` metadata of a shard header, version checked first.
fn parse_meta(json: Option<&str>, name: &str) -> Result<ShardMeta> {
    let json =
        json.ok_or_else(|| Error::format(name, "no `egopm` metadata in the safetensors header; not an egopm shard"))?;
    let value: serde_json::Value =
        serde_json::from_str(json).map_err(|e| Error::format(name, format!("`egopm` metadata is not JSON: {e}")))?;
    let found = value.get("format_version").and_then(|v| v.as_u64()).unwrap_or(0);
    if found != FORMAT_VERSION {
        return Err(Error::Version { file: name.into(), found, expected: FORMAT_VERSION });
    }
    serde_json::from_value(value)
        .map_err(|e| Error::format(name, format!("`egopm` metadata does not match the format: {e}")))
}

impl Shard {
    /// Parses a shard from its bytes. `resolutions` and `max_boxes` come from
    /// the manifest; `name` is used in errors.
    pub fn from_bytes(bytes: &[u8], name: &str, resolutions: &[u32], max_boxes: usize) -> Result<Shard> {
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::format(name, format!("not a readable safetensors file ({e}); truncated or corrupt?")))?;
        let meta = parse_meta(header.metadata().as_ref().and_then(|m| m.get("egopm")).map(String::as_str), name)?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| Error::format(name, format!("not a readable safetensors file ({e}); truncated or corrupt?")))?;

        // Episodes must tile the frame axis exactly, in order.
        let mut n = 0usize;
        for ep in &meta.episodes {
            if ep.frame_start != n {
                return Err(Error::format(name, format!("episode {} starts at frame {}, expected {n}", ep.id, ep.frame_start)));
            }
            if ep.n_frames == 0 || ep.narrations.len() != ep.n_frames {
                return Err(Error::format(
                    name,
                    format!("episode {} has {} frames and {} narrations", ep.id, ep.n_frames, ep.narrations.len()),
                ));
            }
            if ep.task != meta.task {
                return Err(Error::format(name, format!("episode {} is of task {}, shard of {}", ep.id, ep.task, meta.task)));
            }
            n += ep.n_frames;
        }
        if meta.episodes.is_empty() {
            return Err(Error::format(name, "shard holds no episodes"));
        }

        let mut rgb = BTreeMap::new();
        for &r in resolutions {
            let r_us = r as usize;
            let t = view(&st, name, &format!("rgb_{r}"), Dtype::U8, &[n, r_us, r_us, 3])?;
            rgb.insert(r, t.data().to_vec());
        }
        let boxes = rows::<4>(f32s(view(&st, name, "boxes", Dtype::F32, &[n, max_boxes, 4])?.data()));
        let box_count = view(&st, name, "box_count", Dtype::U8, &[n])?.data().to_vec();
        let ee_xyz = rows::<3>(f32s(view(&st, name, "ee_xyz", Dtype::F32, &[n, 3])?.data()));
        let gripper = f32s(view(&st, name, "gripper", Dtype::F32, &[n])?.data());
        let action = rows::<4>(f32s(view(&st, name, "action", Dtype::F32, &[n, 4])?.data()));
        let phase = view(&st, name, "phase", Dtype::U8, &[n])?.data().to_vec();
        let env_step = view(&st, name, "env_step", Dtype::I32, &[n])?
            .data()
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();

        let shard = Shard {
            name: name.into(),
            generator_version: meta.generator_version,
            split: meta.split,
            task: meta.task,
            episodes: meta.episodes,
            rgb,
            max_boxes,
            boxes,
            box_count,
            ee_xyz,
            gripper,
            action,
            phase,
            env_step,
        };
        shard.check_values()?;
        Ok(shard)
    }

    fn check_values(&self) -> Result<()> {
        for (i, &c) in self.box_count.iter().enumerate() {
            if c as usize > self.max_boxes {
                return Err(Error::format(&self.name, format!("frame {i} has box_count {c} > max_boxes {}", self.max_boxes)));
            }
            for b in self.frame_boxes(i) {
                let ok = b.iter().all(|v| v.is_finite() && (-1e-4..=1.0 + 1e-4).contains(v)) && b[2] >= b[0] && b[3] >= b[1];
                if !ok {
                    return Err(Error::format(&self.name, format!("frame {i} has box {b:?}, not a normalized xyxy box")));
                }
            }
        }
        Ok(())
    }

    /// Serializes the shard back to safetensors bytes (the same layout).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let n = self.n_frames();
        let le = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
            ("boxes".into(), Dtype::F32, vec![n, self.max_boxes, 4], le(&self.boxes.concat())),
            ("box_count".into(), Dtype::U8, vec![n], self.box_count.clone()),
            ("ee_xyz".into(), Dtype::F32, vec![n, 3], le(&self.ee_xyz.concat())),
            ("gripper".into(), Dtype::F32, vec![n], le(&self.gripper)),
            ("action".into(), Dtype::F32, vec![n, 4], le(&self.action.concat())),
            ("phase".into(), Dtype::U8, vec![n], self.phase.clone()),
            ("env_step".into(), Dtype::I32, vec![n], self.env_step.iter().flat_map(|x| x.to_le_bytes()).collect()),
        ];
        for (&r, data) in &self.rgb {
            owned.push((format!("rgb_{r}"), Dtype::U8, vec![n, r as usize, r as usize, 3], data.clone()));
        }
        let views = owned
            .iter()
            .map(|(k, dt, shape, data)| {
                TensorView::new(*dt, shape.clone(), data).map(|v| (k.clone(), v))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| Error::format(&self.name, format!("cannot serialize: {e}")))?;
        let meta = ShardMeta {
            format_version: FORMAT_VERSION,
            generator_version: self.generator_version.clone(),
            split: self.split.clone(),
            task: self.task.clone(),
            episodes: self.episodes.clone(),
        };
        let json = serde_json::to_string(&meta).map_err(|e| Error::format(&self.name, e.to_string()))?;
        safetensors::serialize(views, Some(HashMap::from([("egopm".to_string(), json)])))
            .map_err(|e| Error::format(&self.name, format!("cannot serialize: {e}")))
    }

    /// Frames in the shard.
    pub fn n_frames(&self) -> usize {
        self.box_count.len()
    }

    /// The frame `i` at `size` (64 or 128), (size, size, 3) u8.
    pub fn frame(&self, size: u32, i: usize) -> Result<&[u8]> {
        let data = self.rgb.get(&size).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: no {size}x{size} frames here (stored sizes: {:?})",
                self.name,
                self.rgb.keys().collect::<Vec<_>>()
            ))
        })?;
        let len = size as usize * size as usize * 3;
        data.get(i * len..(i + 1) * len)
            .ok_or_else(|| Error::Invalid(format!("{}: frame {i} out of range ({} frames)", self.name, self.n_frames())))
    }

    /// The boxes in use at frame `i`.
    pub fn frame_boxes(&self, i: usize) -> &[BBox] {
        let start = i * self.max_boxes;
        &self.boxes[start..start + self.box_count[i] as usize]
    }

    /// The episode holding frame `i`, with the frame's index inside it.
    pub fn locate(&self, i: usize) -> Option<(usize, usize)> {
        let e = self.episodes.partition_point(|ep| ep.frame_start + ep.n_frames <= i);
        let ep = self.episodes.get(e)?;
        (i >= ep.frame_start).then(|| (e, i - ep.frame_start))
    }

    /// The episode with id `id`.
    pub fn episode_index(&self, id: &str) -> Option<usize> {
        self.episodes.iter().position(|e| e.id == id)
    }
}

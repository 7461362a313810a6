//! The out-of-domain check on the dataset (`egopm ood fit`, `egopm ood
//! check`): Stage I's Φ_V descriptions of a split's frames
//! ([`crate::model::ood::describe`]) and of image files, each decoded as the
//! page decodes an upload.

use std::path::Path;

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::model::clip::frames_to_tensor;
use crate::model::ood::describe;
use crate::model::stage1::StageOne;
use crate::pipeline::at_size;

/// The descriptions of every `every`-th frame of `split` (shards in manifest
/// order), at most `max` of them; `progress(done, total)` after each shard.
pub fn describe_split(s1: &StageOne, ds: &Dataset, split: &str, every: usize, max: usize,
                      mut progress: impl FnMut(usize, usize)) -> Result<Vec<Vec<f32>>> {
    let size = s1.cfg.clip.image_size as u32;
    if !ds.manifest.resolutions.contains(&size) {
        return Err(Error::Invalid(format!("the dataset has no {size}x{size} frames for this Stage I")));
    }
    let shards: Vec<usize> = ds.manifest.shards_of(split).map(|(i, _)| i).collect();
    if shards.is_empty() {
        return Err(Error::Invalid(format!("no shards in split {split:?}")));
    }
    let mut out = Vec::new();
    for (done, &i) in shards.iter().enumerate() {
        let shard = ds.load_shard(i)?;
        let picked: Vec<usize> = (0..shard.n_frames()).step_by(every.max(1)).collect();
        for chunk in picked.chunks(128) {
            let frames: Vec<&[u8]> = chunk.iter().map(|&f| shard.frame(size, f)).collect::<Result<_>>()?;
            out.extend(describe(&s1.features(&frames_to_tensor(&frames, size as usize)?)?)?);
        }
        progress(done + 1, shards.len());
        if out.len() >= max {
            out.truncate(max);
            break;
        }
    }
    Ok(out)
}

/// The descriptions of the image files in `dir` (PNG or JPEG, sorted by
/// name), each decoded and resized to `resolution` as an uploaded frame is,
/// then read by Stage I at its own size -> (name, description).
pub fn describe_images(s1: &StageOne, dir: &Path, resolution: u32) -> Result<Vec<(String, Vec<f32>)>> {
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| matches!(x.to_ascii_lowercase().to_str(), Some("png" | "jpg" | "jpeg"))))
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(Error::Invalid(format!("{}: no PNG or JPEG files", dir.display())));
    }
    let mut out = Vec::new();
    for p in names {
        let bytes = crate::io::read_capped(&p, crate::io::MAX_FRAME_BYTES, "image")?;
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let f = crate::io::frames::decode_frame(&bytes, &name, resolution)?;
        let img = at_size(&frames_to_tensor(&[&f.rgb], resolution as usize)?, s1.cfg.clip.image_size)?;
        out.push((name, describe(&s1.features(&img)?)?.remove(0)));
    }
    Ok(out)
}

//! A dataset directory on disk: `manifest.json` plus its shards.

use std::path::{Path, PathBuf};

use crate::data::manifest::{Manifest, ShardInfo};
use crate::data::shard::Shard;
use crate::error::{Error, Result};

/// An opened dataset: the validated manifest and where its shards are.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl Dataset {
    /// Opens `dir/manifest.json` and validates it. Shards are read on demand.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::Invalid(format!(
                "{}: no manifest here; generate the dataset with `python tools/metaworld/generate.py --out {}` \
                 or point --data / EGOPM_DATA at a dataset directory",
                path.display(),
                dir.display()
            )),
            _ => Error::io(&path, e),
        })?;
        let manifest = Manifest::from_json(&text, &path.display().to_string())?;
        Ok(Dataset { dir, manifest })
    }

    /// Path of shard `i`.
    pub fn shard_path(&self, i: usize) -> Result<PathBuf> {
        let info = self
            .manifest
            .shards
            .get(i)
            .ok_or_else(|| Error::Invalid(format!("shard {i} out of range ({} shards)", self.manifest.shards.len())))?;
        Ok(self.dir.join(&info.file))
    }

    /// Reads and validates shard `i` against its manifest entry.
    pub fn load_shard(&self, i: usize) -> Result<Shard> {
        let path = self.shard_path(i)?;
        let info = &self.manifest.shards[i];
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let name = path.display().to_string();
        if bytes.len() as u64 != info.bytes {
            return Err(Error::format(
                &name,
                format!(
                    "file is {} bytes, the manifest says {}; truncated or rewritten (regenerate it)",
                    bytes.len(),
                    info.bytes
                ),
            ));
        }
        let shard = Shard::from_bytes(&bytes, &name, &self.manifest.resolutions, self.manifest.max_boxes)?;
        check_against(&shard, info, &name)?;
        if let Some((i, &p)) = shard.phase.iter().enumerate().find(|(_, &p)| p as usize >= self.manifest.phases.len()) {
            return Err(Error::format(&name, format!("frame {i} has phase {p}; the manifest has {} phases", self.manifest.phases.len())));
        }
        Ok(shard)
    }

    /// The episodes of shard `i`, reading only the file's header.
    pub fn shard_episodes(&self, i: usize) -> Result<Vec<crate::data::EpisodeMeta>> {
        use std::io::Read;
        let path = self.shard_path(i)?;
        let name = path.display().to_string();
        let mut f = std::fs::File::open(&path).map_err(|e| Error::io(&path, e))?;
        let mut head = vec![0u8; 8];
        f.read_exact(&mut head).map_err(|_| Error::format(&name, "shorter than a safetensors header; truncated file?"))?;
        let n = crate::io::safetensors::header_len(&head, &name)?;
        head.resize(8 + n, 0);
        f.read_exact(&mut head[8..]).map_err(|_| Error::format(&name, "header is cut short; truncated file?"))?;
        crate::data::shard::episodes_from_header(&head, &name)
    }

    /// Finds an episode by id (`split/task/seed`): (shard index, episode index in it).
    pub fn find_episode(&self, id: &str) -> Result<(usize, usize)> {
        let parts: Vec<&str> = id.split('/').collect();
        let not_found = || {
            Error::Invalid(format!(
                "no episode {id:?}; ids are split/task/seed, e.g. {:?}",
                self.example_id().unwrap_or_default()
            ))
        };
        let [split, task, seed] = parts[..] else { return Err(not_found()) };
        let seed: u64 = seed.parse().map_err(|_| not_found())?;
        let (si, info) = self
            .manifest
            .shards
            .iter()
            .enumerate()
            .find(|(_, s)| s.split == split && s.task == task && s.seeds.contains(&seed))
            .ok_or_else(not_found)?;
        let ei = info.seeds.iter().position(|&s| s == seed).ok_or_else(not_found)?;
        Ok((si, ei))
    }

    fn example_id(&self) -> Option<String> {
        let s = self.manifest.shards.first()?;
        Some(format!("{}/{}/{}", s.split, s.task, s.seeds.first()?))
    }
}

/// The shard's header must agree with what the manifest says of it.
fn check_against(shard: &Shard, info: &ShardInfo, name: &str) -> Result<()> {
    let seeds: Vec<u64> = shard.episodes.iter().map(|e| e.seed).collect();
    if shard.split != info.split || shard.task != info.task {
        return Err(Error::format(
            name,
            format!("header says {}/{}, the manifest says {}/{}", shard.split, shard.task, info.split, info.task),
        ));
    }
    if seeds != info.seeds {
        return Err(Error::format(name, "episode seeds differ from the manifest's; regenerate the manifest"));
    }
    if shard.n_frames() as u64 != info.frames {
        return Err(Error::format(name, format!("{} frames, the manifest says {}", shard.n_frames(), info.frames)));
    }
    Ok(())
}

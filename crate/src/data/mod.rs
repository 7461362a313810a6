//! The episode dataset: manifest, shards, training windows, statistics and
//! contact sheets.
//!
//! The data is generated from the Meta-World MT10 simulator by
//! `tools/metaworld/generate.py` (see its module docs for the layout). This
//! module reads it natively or from bytes, validates it (a missing shard, a
//! wrong shape or an unknown version is an error naming the file) and cuts
//! the windows of consecutive states t = 0..3 that CoSMo trains on (paper,
//! Appendix II, Algorithm 1), with the `[MASK]` state for a missing t = 0.

pub mod dataset;
pub mod manifest;
pub mod shard;
pub mod sheet;
pub mod stats;
pub mod window;

pub use dataset::Dataset;
pub use manifest::{Manifest, FORMAT_VERSION};
pub use shard::{EpisodeMeta, Shard};
pub use window::{window_states, MaskPolicy, State, Window, WindowSpec};

/// The dataset directory when none is given: `$EGOPM_DATA`, else
/// `~/.cache/egopm/data` (where `tools/metaworld/generate.py` writes).
#[cfg(not(target_arch = "wasm32"))]
pub fn default_data_dir() -> std::path::PathBuf {
    if let Some(d) = std::env::var_os("EGOPM_DATA").filter(|d| !d.is_empty()) {
        return d.into();
    }
    let home = std::env::var_os("HOME").unwrap_or_else(|| ".".into());
    std::path::Path::new(&home).join(".cache/egopm/data")
}

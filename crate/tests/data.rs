//! The data module on the committed subset (`assets/episodes`, two test-split
//! episodes per MT10 task written by `tools/metaworld/generate.py`).
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use egopm::io::safetensors::header_len;
use egopm::data::stats::dataset_stats;
use egopm::data::window::{sample, window_states};
use egopm::rng::SplitMix64;
use egopm::data::{Dataset, MaskPolicy, Shard, State, WindowSpec};
use egopm::Error;
use safetensors::tensor::TensorView;
use safetensors::SafeTensors;

fn subset() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/episodes")
}

fn open() -> Dataset {
    Dataset::open(subset()).expect("the committed subset opens")
}

/// A copy of the subset in a temp dir, to break.
fn copy_subset() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in walk(&subset()) {
        let rel = entry.strip_prefix(subset()).unwrap();
        let dst = dir.path().join(rel);
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &dst).unwrap();
    }
    dir
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn subset_loads_and_matches_its_manifest() {
    let ds = open();
    let m = &ds.manifest;
    assert_eq!(m.tasks.len(), 10);
    assert_eq!(m.resolutions, vec![64]);
    assert_eq!(m.render.camera, "corner4");
    let test = m.splits["test"].clone();
    let mut episodes = 0;
    let mut frames = 0;
    for i in 0..m.shards.len() {
        let s = ds.load_shard(i).unwrap();
        assert_eq!(s.task, m.shards[i].task);
        assert_eq!(s.rgb[&64].len(), s.n_frames() * 64 * 64 * 3);
        for ep in &s.episodes {
            assert!(ep.seed >= test.seed_start && ep.seed < test.seed_end);
            assert_eq!(ep.domain, "metaworld");
            assert!(m.task(&ep.task).unwrap().instructions.contains(&ep.instruction));
            // frames every 4 env steps from 0
            let steps = &s.env_step[ep.frame_start..ep.frame_start + ep.n_frames];
            assert!(steps.iter().enumerate().all(|(k, &st)| st == 4 * k as i32), "{steps:?}");
            // the last post_success_frames frames are `done` when successful
            let done = m.phase_index("done").unwrap() as u8;
            if ep.success {
                let tail = &s.phase[ep.frame_start + ep.n_frames - 3..ep.frame_start + ep.n_frames];
                assert!(tail.iter().all(|&p| p == done));
            }
        }
        episodes += s.episodes.len() as u64;
        frames += s.n_frames() as u64;
        // frames are not blank: a rendered scene has many distinct values
        let f = s.frame(64, 0).unwrap();
        assert!(f.iter().copied().max().unwrap() > 100 && f.iter().copied().min().unwrap() < 100);
    }
    assert_eq!(m.counts["test"].episodes, episodes);
    assert_eq!(m.counts["test"].frames, frames);
}

#[test]
fn shard_round_trips_byte_for_byte() {
    let ds = open();
    for i in [0, 4, 9] {
        let bytes = std::fs::read(ds.shard_path(i).unwrap()).unwrap();
        let s = ds.load_shard(i).unwrap();
        let again = s.to_bytes().unwrap();
        let back = Shard::from_bytes(&again, "again", &ds.manifest.resolutions, ds.manifest.max_boxes).unwrap();
        assert_eq!(back, Shard { name: "again".into(), ..s.clone() });
        // The Python generator and this writer produce the same file.
        assert_eq!(again, bytes, "shard {i}: Rust and Python serializations differ");
    }
}

#[test]
fn windows_follow_the_stride_and_mask_t0_before_the_episode() {
    let ds = open();
    let s = ds.load_shard(2).unwrap(); // pick-place
    let spec = WindowSpec::default();
    assert_eq!(spec.stride_steps, 8);
    let ws = spec.windows(&s, 2, ds.manifest.episode.frame_skip).unwrap();
    let expected: usize = s.episodes.iter().map(|e| e.n_frames - 4).sum();
    assert_eq!(ws.len(), expected);
    for w in &ws {
        let ep = &s.episodes[w.episode];
        let t1 = w.frames[1].unwrap();
        let steps: Vec<i32> = w.frames[1..].iter().map(|f| s.env_step[f.unwrap()]).collect();
        assert_eq!(steps[1] - steps[0], 8);
        assert_eq!(steps[2] - steps[1], 8);
        // [MASK] exactly where t = 0 would be before the episode's first frame
        assert_eq!(w.is_masked(), t1 < ep.frame_start + 2, "{w:?}");
        if let Some(t0) = w.frames[0] {
            assert_eq!(s.env_step[t1] - s.env_step[t0], 8);
        }
        assert!(w.frames[3].unwrap() < ep.frame_start + ep.n_frames);
    }
    // each episode starts with two masked windows (t1 = step 0 and step 4)
    assert_eq!(ws.iter().filter(|w| w.is_masked()).count(), 2 * s.episodes.len());

    let states = window_states(&s, &ws[0], 64).unwrap();
    assert_eq!(states[0], State::mask(64));
    assert!(states[0].rgb.iter().all(|&v| v == 0) && states[0].boxes.is_empty());
    assert!(!states[1].masked && states[1].boxes.len() == 1);
    assert_eq!(states[1].rgb, s.frame(64, ws[0].frames[1].unwrap()).unwrap());
    assert_eq!(states[2].narration, s.episodes[0].narrations[2]);

    let all = WindowSpec { stride_steps: 8, mask: MaskPolicy::Always };
    assert!(all.windows(&s, 2, 4).unwrap().iter().all(|w| w.is_masked()));
    let wide = WindowSpec { stride_steps: 16, ..spec };
    let n16: usize = s.episodes.iter().map(|e| e.n_frames.saturating_sub(8)).sum();
    assert_eq!(wide.windows(&s, 2, 4).unwrap().len(), n16);
    let err = WindowSpec { stride_steps: 6, ..spec }.windows(&s, 2, 4).unwrap_err();
    assert!(err.to_string().contains("multiple"), "{err}");
    // header-only reading gives the same windows
    assert_eq!(spec.windows_of(&ds.shard_episodes(2).unwrap(), 2, 4).unwrap(), ws);
}

#[test]
fn sampling_is_seeded_and_without_replacement() {
    let items: Vec<u32> = (0..100).collect();
    let a = sample(&items, 10, 7);
    assert_eq!(a, sample(&items, 10, 7));
    assert_ne!(a, sample(&items, 10, 8));
    let mut sorted = a.clone();
    sorted.sort_unstable();
    sorted.dedup();
    assert_eq!(sorted.len(), 10);
    assert_eq!(sample(&items, 500, 1).len(), 100);
    // `below` is uniform enough: every bucket of 0..10 is hit in 1000 draws
    let mut rng = SplitMix64::new(3);
    let mut hits = [0; 10];
    for _ in 0..1000 {
        hits[rng.below(10) as usize] += 1;
    }
    assert!(hits.iter().all(|&h| h > 60 && h < 140), "{hits:?}");
}

#[test]
fn stats_on_the_subset_agree_with_the_manifest() {
    let ds = open();
    let mut calls = 0;
    let st = dataset_stats(&ds, &[], WindowSpec::default(), |_, _| calls += 1).unwrap();
    assert_eq!(calls, ds.manifest.shards.len());
    let total = st.total();
    assert_eq!(total.episodes, ds.manifest.counts["test"].episodes);
    assert_eq!(total.frames, ds.manifest.counts["test"].frames);
    assert_eq!(total.windows, total.frames - 4 * total.episodes);
    assert_eq!(st.per_task.len(), 10);
    let pp = &st.per_task["pick-place"];
    let (w, h) = pp.mean_box_wh();
    assert!(w > 0.05 && w < 0.3 && h > 0.05 && h < 0.3, "{w} {h}");
    assert!(pp.mean_motion() > 0.005 && pp.mean_motion() < 0.3);
    let text = st.to_string();
    assert!(text.contains("peg-insert-side") && text.lines().count() == 13, "{text}");
}

// --- bad data: every error names the file ---------------------------------

fn set_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("manifest.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// Rewrites shard 0 with `edit` applied to its tensors (name -> (dtype, shape, data))
/// and its metadata JSON, and fixes the manifest's byte count so only the edit is wrong.
fn rewrite_shard0(
    dir: &Path,
    edit: impl FnOnce(&mut HashMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)>, &mut serde_json::Value),
) -> PathBuf {
    let ds = Dataset::open(dir).unwrap();
    let path = ds.shard_path(0).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: HashMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(k, v)| (k, (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
        .collect();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta: serde_json::Value =
        serde_json::from_str(&header.metadata().as_ref().unwrap()["egopm"]).unwrap();
    edit(&mut tensors, &mut meta);
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(k, (dt, sh, d))| (k.clone(), TensorView::new(*dt, sh.clone(), d).unwrap()))
        .collect();
    let out = safetensors::serialize(views, Some(HashMap::from([("egopm".into(), meta.to_string())]))).unwrap();
    std::fs::write(&path, &out).unwrap();
    set_manifest(dir, |m| m["shards"][0]["bytes"] = out.len().into());
    path
}

fn load0(dir: &Path) -> Error {
    Dataset::open(dir).unwrap().load_shard(0).unwrap_err()
}

#[test]
fn missing_shard_is_named() {
    let dir = copy_subset();
    let ds = Dataset::open(dir.path()).unwrap();
    std::fs::remove_file(ds.shard_path(3).unwrap()).unwrap();
    let err = ds.load_shard(3).unwrap_err();
    assert!(matches!(err, Error::Missing { .. }), "{err:?}");
    assert!(err.to_string().contains("door-open-000.safetensors") && err.to_string().contains("missing"), "{err}");
}

#[test]
fn truncated_shard_is_named() {
    let dir = copy_subset();
    let ds = Dataset::open(dir.path()).unwrap();
    let p = ds.shard_path(1).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let msg = ds.load_shard(1).unwrap_err().to_string();
    assert!(msg.contains("push-000.safetensors") && msg.contains("truncated"), "{msg}");
    // and when the manifest's size is fixed too, safetensors itself refuses it
    set_manifest(dir.path(), |m| m["shards"][1]["bytes"] = (bytes.len() / 2).into());
    let msg = Dataset::open(dir.path()).unwrap().load_shard(1).unwrap_err().to_string();
    assert!(msg.contains("push-000.safetensors") && msg.contains("corrupt"), "{msg}");
}

#[test]
fn wrong_shape_is_named() {
    let dir = copy_subset();
    let path = rewrite_shard0(dir.path(), |t, _| {
        let b = t.get_mut("boxes").unwrap();
        let n = b.1[0];
        b.1 = vec![n, 8]; // (n, 2, 4) flattened
    });
    let msg = load0(dir.path()).to_string();
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    assert!(msg.contains("`boxes` has shape") && msg.contains("expected"), "{msg}");

    let dir = copy_subset();
    rewrite_shard0(dir.path(), |t, _| {
        t.remove("rgb_64");
    });
    assert!(load0(dir.path()).to_string().contains("tensor `rgb_64` is missing"));

    let dir = copy_subset();
    rewrite_shard0(dir.path(), |t, _| {
        t.get_mut("phase").unwrap().0 = safetensors::Dtype::I8;
    });
    assert!(load0(dir.path()).to_string().contains("`phase` is I8, expected U8"));
}

#[test]
fn bad_values_are_refused() {
    let dir = copy_subset();
    rewrite_shard0(dir.path(), |t, _| {
        let b = t.get_mut("boxes").unwrap();
        b.2[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert!(load0(dir.path()).to_string().contains("not a normalized xyxy box"));

    let dir = copy_subset();
    rewrite_shard0(dir.path(), |_, meta| meta["episodes"][0]["frame_start"] = 1.into());
    assert!(load0(dir.path()).to_string().contains("starts at frame 1, expected 0"));
}

#[test]
fn unknown_versions_are_named() {
    let dir = copy_subset();
    set_manifest(dir.path(), |m| m["format_version"] = 99.into());
    let err = Dataset::open(dir.path()).unwrap_err();
    assert!(matches!(err, Error::Version { found: 99, expected: 1, .. }), "{err:?}");
    assert!(err.to_string().contains("manifest.json"), "{err}");

    let dir = copy_subset();
    let path = rewrite_shard0(dir.path(), |_, meta| meta["format_version"] = 2.into());
    let err = load0(dir.path());
    assert!(matches!(err, Error::Version { found: 2, .. }), "{err:?}");
    assert!(err.to_string().contains(&path.display().to_string()));

    let dir = copy_subset();
    set_manifest(dir.path(), |m| m["format"] = "something-else".into());
    assert!(Dataset::open(dir.path()).unwrap_err().to_string().contains("not an egopm episode manifest"));
}

#[test]
fn inconsistent_manifests_are_refused() {
    let dir = copy_subset();
    set_manifest(dir.path(), |m| m["counts"]["test"]["frames"] = 1.into());
    assert!(Dataset::open(dir.path()).unwrap_err().to_string().contains("disagree with the shards"));

    let dir = copy_subset();
    set_manifest(dir.path(), |m| m["shards"][0]["seeds"][0] = 5.into());
    assert!(Dataset::open(dir.path()).unwrap_err().to_string().contains("outside split test"));

    let dir = copy_subset();
    set_manifest(dir.path(), |m| m["shards"][2]["task"] = "juggle".into());
    assert!(Dataset::open(dir.path()).unwrap_err().to_string().contains("\"juggle\""));

    let missing = Dataset::open("/nonexistent/egopm").unwrap_err().to_string();
    assert!(missing.contains("no manifest here") && missing.contains("generate.py"), "{missing}");
}

#[test]
fn header_only_reading_refuses_garbage() {
    assert!(header_len(&[1, 2, 3], "x").is_err());
    assert!(header_len(&u64::MAX.to_le_bytes(), "x").is_err());
    assert!(Shard::from_bytes(b"not a shard at all", "junk.safetensors", &[64], 2)
        .unwrap_err()
        .to_string()
        .contains("junk.safetensors"));
}

#[test]
fn episodes_are_found_by_id() {
    let ds = open();
    let (si, ei) = ds.find_episode("test/window-open/200001").unwrap();
    let s = ds.load_shard(si).unwrap();
    assert_eq!(s.episodes[ei].id, "test/window-open/200001");
    let msg = ds.find_episode("test/window-open/9").unwrap_err().to_string();
    assert!(msg.contains("split/task/seed"), "{msg}");
    assert!(ds.find_episode("nonsense").is_err());
}

#[test]
fn windows_match_the_python_mirror() {
    // crate/tests/fixtures/subset_windows.json: `python -m train.data` on assets/episodes
    let fx: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/subset_windows.json")).unwrap(),
    )
    .unwrap();
    let ds = open();
    for (key, spec) in [
        ("stride8_when_missing", WindowSpec { stride_steps: 8, mask: MaskPolicy::WhenMissing }),
        ("stride16_when_missing", WindowSpec { stride_steps: 16, mask: MaskPolicy::WhenMissing }),
        ("stride8_always", WindowSpec { stride_steps: 8, mask: MaskPolicy::Always }),
    ] {
        let mut ours = Vec::new();
        for i in 0..ds.manifest.shards.len() {
            for w in spec.windows_of(&ds.shard_episodes(i).unwrap(), i, 4).unwrap() {
                let f = |x: Option<usize>| x.map_or(-1, |v| v as i64);
                ours.push(vec![w.shard as i64, w.episode as i64, f(w.frames[0]), f(w.frames[1]), f(w.frames[2]), f(w.frames[3])]);
            }
        }
        let theirs: Vec<Vec<i64>> = serde_json::from_value(fx[key].clone()).unwrap();
        assert!(!theirs.is_empty());
        assert_eq!(ours, theirs, "{key}");
    }
}

/// The committed ego-hand subset (`assets/episodes-egohand`, one test episode
/// a task written by `tools/egohand/generate.py`): the same format, read by
/// the same code, with its domain, its head camera and the drawer-place
/// task's two hands (its episodes' extra keys, `hands`, `words`, `attempt`,
/// are the generator's: the Rust reader ignores them).
#[test]
fn the_ego_hand_subset_reads_as_the_same_format() {
    let ds = Dataset::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/episodes-egohand")).unwrap();
    let m = &ds.manifest;
    assert_eq!((m.domain.as_str(), m.render.camera.as_str(), m.tasks.len()), ("ego-hand", "head", 8));
    let mut two_hands = 0;
    for i in 0..m.shards.len() {
        let s = ds.load_shard(i).unwrap();
        for ep in &s.episodes {
            assert_eq!(ep.domain, "ego-hand");
            for f in ep.frame_start..ep.frame_start + ep.n_frames {
                let boxes = s.frame_boxes(f);
                assert!(!boxes.is_empty() && boxes.iter().all(|b| b[0] < b[2] && b[1] < b[3]), "{boxes:?}");
                two_hands += (boxes.len() == 2) as usize;
            }
        }
    }
    assert!(two_hands > 0, "the two-handed task shows both hands");
    let spec = WindowSpec::default();
    let n: usize = (0..m.shards.len()).map(|i| spec.windows_of(&ds.load_shard(i).unwrap().episodes, i, m.episode.frame_skip).unwrap().len()).sum();
    assert_eq!(n, 254, "egopm data stats counts 254 windows");
}

//! The `egopm` binary on the committed subset.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use egopm::data::sheet::TILE;
use egopm::data::Dataset;

fn subset() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/episodes")
}

fn egopm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_egopm")).args(args).env_remove("EGOPM_DATA").output().unwrap()
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn stats_prints_every_task() {
    let data = subset();
    let o = egopm(&["data", "stats", "--data", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    for task in ["reach", "pick-place", "peg-insert-side", "window-close", "all"] {
        let line = out.lines().find(|l| l.starts_with(&format!("{task} "))).unwrap_or_else(|| panic!("{task} missing:\n{out}"));
        assert!(line.contains("100.0%"), "{line}");
    }
    // the env var is honoured too
    let o = Command::new(env!("CARGO_BIN_EXE_egopm")).args(["data", "stats", "--split", "test"]).env("EGOPM_DATA", &data).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn episode_sheet_draws_the_boxes_where_the_labels_say() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sheet.png");
    let o = egopm(&[
        "data", "sheet", "--data", subset().to_str().unwrap(), "--episode", "test/push/200000", "--cols", "4", "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let img = image::open(&out).unwrap().to_rgb8();
    let ds = Dataset::open(subset()).unwrap();
    let (si, ei) = ds.find_episode("test/push/200000").unwrap();
    let shard = ds.load_shard(si).unwrap();
    let ep = &shard.episodes[ei];
    assert_eq!(img.width(), 4 * (TILE + 6) + 6);
    // first tile: the box's top-left corner is yellow (the outline), the
    // centre of the tile far from the box is not
    let b = shard.frame_boxes(ep.frame_start)[0];
    let head = 3 * 10 + 6;
    let (x, y) = (6 + (b[0] * TILE as f32).round() as u32, head + (b[1] * TILE as f32).round() as u32);
    assert_eq!(img.get_pixel(x, y).0, [255, 220, 0], "box corner at ({x}, {y})");
    assert_ne!(img.get_pixel(6 + 5, head + 250).0, [255, 220, 0]);
}

#[test]
fn window_sheet_is_seeded() {
    let dir = tempfile::tempdir().unwrap();
    let run = |seed: &str, name: &str| {
        let out = dir.path().join(name);
        let o = egopm(&[
            "data", "sheet", "--data", subset().to_str().unwrap(), "--windows", "3", "--seed", seed, "--task", "reach",
            "--out", out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        std::fs::read(out).unwrap()
    };
    let a = run("1", "a.png");
    assert_eq!(a, run("1", "b.png"));
    assert_ne!(a, run("2", "c.png"));
}

#[test]
fn bad_input_fails_with_a_message() {
    let data = subset();
    let d = data.to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (&["data", "stats", "--data", "/nonexistent/dir"], "no manifest here"),
        (&["data", "stats", "--data", d, "--split", "holdout"], "no split \"holdout\""),
        (&["data", "stats", "--data", d, "--stride", "6"], "multiple"),
        (&["data", "sheet", "--data", d, "--episode", "test/push/1", "--out", "/tmp/x.png"], "no episode"),
        (&["data", "sheet", "--data", d, "--out", "/tmp/x.png"], "--episode"),
        (&["data", "sheet", "--data", d, "--windows", "2", "--task", "juggle", "--out", "/tmp/x.png"], "no task"),
        (&["data", "sheet", "--data", d, "--windows", "5000", "--out", "/tmp/x.png"], "--windows must be"),
        (&["eval", "clip", "--data", d, "--weights", "/nonexistent/clip.safetensors"], "no such file"),
        (&["eval", "clip", "--data", d, "--split", "train"], "no split \"train\""),
    ];
    for (args, want) in cases {
        let o = egopm(args);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(text(&o).contains(want), "{args:?}: {}", text(&o));
    }
}

#[test]
fn eval_clip_runs_through_candle() {
    // the tiny parity weights are untrained: the run must work, the accuracy is near chance
    let w = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/clip_tiny.safetensors");
    let tok = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/tokenizer.json");
    let o = egopm(&[
        "eval", "clip", "--data", subset().to_str().unwrap(), "--weights", w.to_str().unwrap(), "--tokenizer",
        tok.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    let all = out.lines().find(|l| l.starts_with("all ")).unwrap();
    assert!(all.contains(" 442 "), "{all}");
}

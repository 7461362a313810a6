//! The `egopm` binary on the committed subset.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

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

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `egopm predict` on a committed example with the tiny parity weights (fast;
/// the shipped weights are checked in `tests/stage1.rs` and by `scripts/demo.sh`).
fn predict(extra: &[&str], out: &Path) -> Output {
    let ex = root().join("assets/examples");
    let w = root().join("crate/tests/fixtures/stage1_tiny_cosmo.safetensors");
    let tok = root().join("assets/tokenizer.json");
    let (a, b) = (ex.join("push-t0.png"), ex.join("push-t1.png"));
    let mut args = vec![
        "predict", "--frames", a.to_str().unwrap(), b.to_str().unwrap(), "--prompt", "push the puck to the goal",
        "--weights", w.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--out", out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    egopm(&args)
}

#[test]
fn predict_writes_json_and_overlay() {
    let dir = tempfile::tempdir().unwrap();
    let o = predict(&["--boxes", "0.40,0.40,0.50,0.55;0.42,0.40,0.52,0.55", "--seed", "3"], dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("prediction.json")).unwrap()).unwrap();
    let boxes = j["boxes"].as_array().unwrap();
    assert_eq!(boxes.len(), 2);
    for b in boxes {
        let v: Vec<f64> = b.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert_eq!(v.len(), 4);
        assert!(v.iter().all(|x| (0.0..=1.0).contains(x)) && v[0] <= v[2] && v[1] <= v[3], "{v:?}");
    }
    assert_eq!(j["narration"].as_array().unwrap().len(), 2);
    assert_eq!(j["seed"], 3);
    assert!(j["timings_ms"]["total"].as_f64().unwrap() > 0.0);
    let img = image::open(dir.path().join("overlay.png")).unwrap();
    assert_eq!(img.width(), 256);
    // the GPU draws the same overlay (wgpu offscreen; lavapipe here)
    let gpu = tempfile::tempdir().unwrap();
    let o = predict(&["--boxes", "0.40,0.40,0.50,0.55;0.42,0.40,0.52,0.55", "--seed", "3", "--render", "gpu"], gpu.path());
    assert!(o.status.success(), "{}", text(&o));
    let g = image::open(gpu.path().join("overlay.png")).unwrap();
    assert!(g.to_rgb8() == img.to_rgb8(), "--render gpu drew another overlay than the CPU");
    // without boxes it still predicts
    let o = predict(&[], dir.path());
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn predict_resizes_other_sizes_and_converts_gray() {
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("big.png");
    image::GrayImage::from_pixel(100, 80, image::Luma([90])).save(&big).unwrap();
    let w = root().join("crate/tests/fixtures/stage1_tiny_cosmo.safetensors");
    let tok = root().join("assets/tokenizer.json");
    let o = egopm(&[
        "predict", "--frames", big.to_str().unwrap(), big.to_str().unwrap(), "--prompt", "open the drawer",
        "--weights", w.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--out", dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("resized from 100x80 to 64x64") && t.contains("grayscale"), "{t}");
}

#[test]
fn predict_bad_input_fails_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let not_image = dir.path().join("notes.png");
    std::fs::write(&not_image, b"this is text").unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--boxes".into(), "0.1,0.1,0.2;0.1,0.1,0.2,0.2".into()], "4 per box"),
        (vec!["--boxes".into(), "0.1,0.1,0.2,0.2".into()], "separated by ';'"),
        (vec!["--boxes".into(), "a,b,c,d;0.1,0.1,0.2,0.2".into()], "not a list of numbers"),
        (vec!["--boxes".into(), "0.1,0.1,1.2,0.2;0.1,0.1,0.2,0.2".into()], "normalized"),
    ];
    for (extra, want) in cases {
        let extra: Vec<&str> = extra.iter().map(|s| s.as_str()).collect();
        let o = predict(&extra, dir.path());
        assert!(!o.status.success(), "{extra:?} succeeded");
        assert!(text(&o).contains(want), "{extra:?}: {}", text(&o));
    }
    let w = root().join("crate/tests/fixtures/stage1_tiny_cosmo.safetensors");
    let run_with = |a: &Path, b: &Path, prompt: &str| {
        egopm(&["predict", "--frames", a.to_str().unwrap(), b.to_str().unwrap(), "--prompt", prompt, "--weights",
            w.to_str().unwrap(), "--tokenizer", root().join("assets/tokenizer.json").to_str().unwrap(), "--out",
            dir.path().to_str().unwrap()])
    };
    let run = |a: &Path, b: &Path| run_with(a, b, "x");
    let good = root().join("assets/examples/push-t0.png");
    let o = run_with(&good, &good, "  ");
    assert!(!o.status.success() && text(&o).contains("prompt is empty"), "{}", text(&o));
    let o = run(&not_image, &good);
    assert!(!o.status.success() && text(&o).contains("not an image"), "{}", text(&o));
    let o = run(&dir.path().join("missing.png"), &good);
    assert!(!o.status.success() && text(&o).contains("no such file"), "{}", text(&o));
    let corrupt = dir.path().join("corrupt.png");
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(&corrupt, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&corrupt, &good);
    assert!(!o.status.success() && text(&o).contains("corrupt"), "{}", text(&o));
    // a file that never ends is refused after a bounded read, not read into memory
    let o = run(Path::new("/dev/zero"), &good);
    assert!(!o.status.success() && text(&o).contains("more than 256 MB"), "{}", text(&o));
    // temperatures outside [0, 10] (NaN, infinity, negative) are refused by name
    for t in ["NaN", "inf", "-1", "11"] {
        let o = predict(&[&format!("--temperature={t}")], dir.path());
        assert!(!o.status.success() && text(&o).contains("--temperature must be a number from 0"), "{t}: {}", text(&o));
    }
    // another aspect ratio is stretched, and the note says so
    let wide = dir.path().join("wide.png");
    image::RgbImage::from_pixel(720, 477, image::Rgb([90, 90, 90])).save(&wide).unwrap();
    let o = run_with(&wide, &wide, "open the drawer");
    assert!(o.status.success() && text(&o).contains("aspect ratio (1.51) is not kept"), "{}", text(&o));
}

#[test]
fn predict_samples_the_narration_with_a_temperature_and_still_draws_the_frames() {
    let dir = tempfile::tempdir().unwrap();
    let s2 = root().join("crate/tests/fixtures/stage2_tiny.safetensors");
    let o = predict(&["--stage2", s2.to_str().unwrap(), "--steps", "2", "--temperature", "0.8", "--seed", "4"], dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("prediction.json")).unwrap()).unwrap();
    assert_eq!(j["temperature"].as_f64(), Some(0.8f32 as f64));
    assert!(dir.path().join("t2.png").exists() && dir.path().join("t3.png").exists(), "Stage II was dropped");
}

#[test]
fn predict_with_stage2_writes_frames_and_every_step() {
    let dir = tempfile::tempdir().unwrap();
    let s2 = root().join("crate/tests/fixtures/stage2_tiny.safetensors");
    let o = predict(&["--stage2", s2.to_str().unwrap(), "--steps", "4", "--seed", "5"], dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("prediction.json")).unwrap()).unwrap();
    let n = j["steps"].as_u64().unwrap() as usize;
    assert!(n >= 1 && n <= 4);
    for t in ["t2", "t3"] {
        let img = image::open(dir.path().join(format!("{t}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (64, 64));
        for i in 0..n {
            assert!(dir.path().join(format!("steps/{t}_{i:02}.png")).exists(), "{t} step {i}");
        }
    }
    let overlay = image::open(dir.path().join("overlay.png")).unwrap();
    assert!(overlay.width() > 3 * 256);
    // the same seed draws the same frames
    let dir2 = tempfile::tempdir().unwrap();
    let o = predict(&["--stage2", s2.to_str().unwrap(), "--steps", "4", "--seed", "5"], dir2.path());
    assert!(o.status.success());
    assert_eq!(std::fs::read(dir.path().join("t3.png")).unwrap(), std::fs::read(dir2.path().join("t3.png")).unwrap());
}

#[test]
fn predict_rolls_out_and_acts_counterfactually() {
    let s2 = root().join("crate/tests/fixtures/stage2_tiny.safetensors");
    let run = |extra: &[&str]| {
        let dir = tempfile::tempdir().unwrap();
        let mut args = vec!["--stage2", s2.to_str().unwrap(), "--steps", "2", "--seed", "5"];
        args.extend_from_slice(extra);
        let o = predict(&args, dir.path());
        assert!(o.status.success(), "{}", text(&o));
        let j: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("prediction.json")).unwrap()).unwrap();
        (dir, j)
    };
    let read = |d: &tempfile::TempDir, f: &str| std::fs::read(d.path().join(f)).unwrap();
    let (plain, pj) = run(&[]);
    assert!(!plain.path().join("rollout.gif").exists());
    // a rollout of 5 states: t=2 … t=6, the first two as the plain prediction's
    let (roll, rj) = run(&["--rollout", "5"]);
    assert_eq!(rj["states"], 5);
    assert_eq!(rj["narration"].as_array().unwrap().len(), 5);
    assert_eq!(rj["boxes"][0], pj["boxes"][0]);
    assert_eq!(rj["boxes"][1], pj["boxes"][1]);
    for t in ["t2.png", "t3.png"] {
        assert_eq!(read(&roll, t), read(&plain, t), "{t} changed by the rollout");
    }
    for t in 4..=6 {
        assert!(roll.path().join(format!("t{t}.png")).exists(), "t{t}");
    }
    let gif = image::codecs::gif::GifDecoder::new(std::io::Cursor::new(read(&roll, "rollout.gif"))).unwrap();
    use image::AnimationDecoder;
    assert_eq!(gif.into_frames().count(), 6, "the last input frame and five drawn states");
    let strip = image::open(roll.path().join("rollout-strip.png")).unwrap();
    assert_eq!((strip.width(), strip.height()), (6 * 192 + 5 * 4, 192));
    // a counterfactual action at t=2: acted with, and what follows changes; "-" keeps Stage I's
    let (same, sj) = run(&["--action-boxes", "-"]);
    assert_eq!(read(&same, "t3.png"), read(&plain, "t3.png"));
    assert_eq!(sj["boxes"], pj["boxes"]);
    let (moved, mj) = run(&["--action-boxes", "0.1,0.1,0.3,0.35"]);
    let b: Vec<f64> = mj["boxes"][0].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(b.iter().zip([0.1, 0.1, 0.3, 0.35]).all(|(a, w)| (a - w).abs() < 1e-6), "{b:?}");
    assert_ne!(mj["boxes"][1], pj["boxes"][1], "t=3 reads the given t=2 action");
    assert!(read(&moved, "t2.png") != read(&plain, "t2.png") || read(&moved, "t3.png") != read(&plain, "t3.png"));
    // refused with what to change
    let dir = tempfile::tempdir().unwrap();
    for (args, want) in [
        (vec!["--rollout", "1"], "states must be between 2 and 16"),
        (vec!["--rollout", "17"], "states must be between 2 and 16"),
        (vec!["--action-boxes", "0.1,0.1,0.2,0.2;-;0.1,0.1,0.2,0.2"], "3 groups but 2 states"),
        (vec!["--action-boxes", "0.1,0.1,0.2"], "give 4 per box"),
        (vec!["--action-boxes", "0.5,0.1,0.2,0.2"], "x0 > x1"),
    ] {
        let mut a = vec!["--stage2", s2.to_str().unwrap()];
        a.extend(args);
        let o = predict(&a, dir.path());
        assert!(!o.status.success() && text(&o).contains(want), "{a:?}: {}", text(&o));
    }
}

/// `egopm ood fit` and `ood check` with the shipped Stage I on the committed
/// episodes (their test split standing in for train and val), then
/// `predict --ood`: the example passes, frames of noise are flagged, in
/// prediction.json and on stderr; statistics of another Stage I are refused.
#[test]
fn ood_fit_check_and_predict_warn_on_frames_unlike_the_training_ones() {
    let dir = tempfile::tempdir().unwrap();
    let (s1, tok) = (root().join("assets/student/stage1.safetensors"), root().join("assets/tokenizer.json"));
    let stats = dir.path().join("ood.json");
    let (sub, s1s, st) = (subset(), s1.to_str().unwrap().to_string(), stats.to_str().unwrap().to_string());
    let o = egopm(&["ood", "fit", "--stage1", &s1s, "--data", sub.to_str().unwrap(), "--train-split", "test", "--val-split", "test",
                    "--every", "3", "--variance", "0.99", "--out", &st]);
    assert!(o.status.success() && text(&o).contains("threshold"), "{}", text(&o));
    // a folder of "photos": one of noise
    let photos = dir.path().join("photos");
    std::fs::create_dir(&photos).unwrap();
    let mut seed = 7u64;
    let noise = image::RgbImage::from_fn(64, 64, |_, _| {
        let mut px = [0u8; 3];
        for v in &mut px {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            *v = (seed >> 56) as u8;
        }
        image::Rgb(px)
    });
    let noise_png = photos.join("noise.png");
    noise.save(&noise_png).unwrap();
    let o = egopm(&["ood", "check", "--stats", &st, "--stage1", &s1s, "--data", sub.to_str().unwrap(), "--split", "test", "--every", "3",
                    "--photos", photos.to_str().unwrap()]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    let photo_line = t.lines().find(|l| l.starts_with("photos")).unwrap_or_default();
    assert!(photo_line.contains("1 frames") && photo_line.contains("flagged     1 (100.0%)"), "{t}");
    let ex = root().join("assets/examples");
    let run = |frames: [&Path; 2], ood: &str| {
        let out = tempfile::tempdir().unwrap();
        let o = egopm(&["predict", "--frames", frames[0].to_str().unwrap(), frames[1].to_str().unwrap(), "--prompt", "push the puck to the goal",
                        "--weights", &s1s, "--tokenizer", tok.to_str().unwrap(), "--stage2", "none", "--ood", ood, "--out", out.path().to_str().unwrap()]);
        let j: Option<serde_json::Value> = std::fs::read(out.path().join("prediction.json")).ok().map(|b| serde_json::from_slice(&b).unwrap());
        (o, j)
    };
    let (o, j) = run([&ex.join("push-t0.png"), &ex.join("push-t1.png")], &st);
    assert!(o.status.success() && !text(&o).contains("warning"), "{}", text(&o));
    assert_eq!(j.unwrap()["ood"]["flagged"], false);
    let (o, j) = run([&noise_png, &noise_png], &st);
    assert!(o.status.success() && text(&o).contains("do not look like the scenes the model was trained on"), "{}", text(&o));
    assert_eq!(j.unwrap()["ood"]["flagged"], true);
    // the parity fixture's Stage I is another model: its statistics do not fit
    let tiny = root().join("crate/tests/fixtures/stage1_tiny_cosmo.safetensors");
    let out = tempfile::tempdir().unwrap();
    let o = egopm(&["predict", "--frames", noise_png.to_str().unwrap(), noise_png.to_str().unwrap(), "--prompt", "x", "--weights",
                    tiny.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--ood", &st, "--out", out.path().to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("made with another Stage I"), "{}", text(&o));
}

/// `egopm eval stage2` on the committed episodes with the tiny parity
/// weights: the table (copy-last and the model), the contact sheet and the
/// steering test run and write what they say.
#[test]
fn eval_stage2_writes_table_sheet_and_steering() {
    let dir = tempfile::tempdir().unwrap();
    let f = |n: &str| root().join("crate/tests/fixtures").join(n).to_str().unwrap().to_string();
    let sheet = dir.path().join("sheet.png");
    let steer = dir.path().join("steer.png");
    let s2 = format!("tiny={}@2", f("stage2_tiny.safetensors"));
    let o = egopm(&[
        "eval", "stage2", "--data", subset().to_str().unwrap(), "--stage1", &f("stage1_tiny_cosmo.safetensors"),
        "--weights", &s2, "--clip", root().join("assets/clip.safetensors").to_str().unwrap(),
        "--tokenizer", root().join("assets/tokenizer.json").to_str().unwrap(), "--max-windows", "3",
        "--sheet", sheet.to_str().unwrap(), "--sheet-windows", "2", "--steer-windows", "2", "--steer-sheet", steer.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("copy last frame") && t.contains("tiny (2 steps)") && t.contains("3 windows"), "{t}");
    // the generative figures: the changed region, four seeds' spread, best-of and mean-of, the forming curve
    assert!(t.contains("changed region") && t.contains("4 seed(s)") && t.contains("seed spread") && t.contains("forming curve"), "{t}");
    let row = t.lines().filter(|l| l.starts_with("tiny (2 steps)")).nth(1).unwrap_or_else(|| panic!("no generative row:\n{t}"));
    assert_eq!(row.split_whitespace().count(), 3 + 5 + 2, "{row}"); // name (3 words), 5 figures, 2 forming steps
    assert!(t.contains("commanded dx,dy") && t.contains("0.10,0.00"), "{t}");
    assert!(image::open(&sheet).unwrap().width() > 6 * 192);
    assert!(image::open(&steer).unwrap().height() > 192);
}

#[test]
fn bench_times_the_shipped_student_per_stage() {
    let r = |p: &str| root().join(p).to_str().unwrap().to_string();
    let (s1, s2, tok, ex) = (r("assets/student/stage1.safetensors"), r("assets/student/stage2.safetensors"),
                             r("assets/tokenizer.json"), r("assets/examples"));
    let o = egopm(&["bench", "--stage1", &s1, "--stage2", &s2, "--tokenizer", &tok, "--examples", &ex, "--example", "door-open",
                    "--runs", "1", "--warmup", "0", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let bytes = std::fs::read(&s2).unwrap();
    let cfg: egopm::model::stage2::StageTwoConfig = egopm::io::weights::WeightFile::parse(&bytes, "s2", "stage2").unwrap().config("s2").unwrap();
    assert_eq!(j["steps"], cfg.steps, "the student's own step count");
    let (f, n) = (|k: &str| j[k].as_f64().unwrap(), cfg.steps as f64);
    assert!(f("stage1") > 0.0 && f("step") > 0.0 && f("decode") > 0.0 && f("input") > 0.0 && f("reimagine") > 0.0, "{j}");
    let want = f("stage1") + n * f("step") + f("decode");
    // streaming decodes a preview at every step but the last (the last one is the frame)
    let streamed = want + (n - 1.0) * f("decode");
    assert!((f("per_frame") - want).abs() < 1e-6 && (f("per_frame_streamed") - streamed).abs() < 1e-6 && f("total") > f("per_frame"), "{j}");
    let o = egopm(&["bench", "--stage1", &s1, "--stage2", &s2, "--tokenizer", &tok, "--examples", &ex, "--example", "nope"]);
    assert!(!o.status.success() && text(&o).contains("no example `nope`"), "{}", text(&o));
}

#[test]
fn quantize_writes_q8_0_and_back_to_f32() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/stage2_tiny.safetensors");
    let (q, f) = (dir.join("q8.safetensors"), dir.join("f32.safetensors"));
    let o = egopm(&["quantize", "--weights", fixture.to_str().unwrap(), "--dtype", "q8_0", "--out", q.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let o = egopm(&["quantize", "--weights", q.to_str().unwrap(), "--dtype", "f32", "--out", f.to_str().unwrap()]);
    assert!(o.status.success() && text(&o).contains("dequantized to f32"), "{}", text(&o));
    egopm::model::stage2::StageTwo::from_bytes(&std::fs::read(&f).unwrap(), "f32").unwrap();
    // an f32 file cannot be dequantized, and --tokenizer has no place there
    let o = egopm(&["quantize", "--weights", f.to_str().unwrap(), "--dtype", "f32", "--out", dir.join("x").to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("already f32"), "{}", text(&o));
    let o = egopm(&["quantize", "--weights", q.to_str().unwrap(), "--dtype", "f32", "--tokenizer", "x", "--out", "y"]);
    assert!(!o.status.success() && text(&o).contains("drop --tokenizer"), "{}", text(&o));
}


//! The browser worker's session, driven natively exactly as `web/worker.js`
//! drives it: load from bytes, predict, stream steps, cancel, refuse bad
//! input; the protocol's JSON shape and its JSDoc mirror in web/protocol.js;
//! the model manifest the page loads; and the native prediction the wasm
//! test compares against.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::fixture;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use egopm::web::protocol::{ErrorKind, FrameInput, ModelInfo, ProgressPhase, Request, Response, Timings};
use egopm::io::manifest::manifest;
use egopm::web::session::Session;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn read(p: &str) -> Vec<u8> {
    std::fs::read(root().join(p)).unwrap()
}

fn clock() -> f64 {
    use std::sync::OnceLock;
    static START: OnceLock<std::time::Instant> = OnceLock::new();
    START.get_or_init(std::time::Instant::now).elapsed().as_secs_f64() * 1e3
}

fn encoded(name: &str) -> FrameInput {
    FrameInput::Encoded { name: name.into(), bytes: read(&format!("assets/examples/{name}")).into() }
}

fn push_request(id: u32, steps: Option<usize>) -> Request {
    Request::Predict {
        id,
        frames: [encoded("push-t0.png"), encoded("push-t1.png")],
        prompt: "push the puck to the goal".into(),
        boxes: Some([vec![[0.4989, 0.4456, 0.5957, 0.5816]], vec![[0.5151, 0.457, 0.6116, 0.5885]]]),
        steps,
        seed: Some(5),
        guidance: None,
        states: None,
        actions: None,
    }
}

/// The prediction at the end of `out`: (id, states, frames as RGBA).
fn prediction_of(out: &[Response]) -> (u32, Vec<egopm::model::stage1::StatePrediction>, Vec<Vec<u8>>) {
    match out.last() {
        Some(Response::Prediction { id, states, frames: Some(f), .. }) => (*id, states.clone(), f.iter().map(|b| b.to_vec()).collect()),
        other => panic!("expected a prediction with frames, got {other:?}"),
    }
}

fn tiny_session() -> Session<fn() -> f64> {
    let mut s = Session::new(clock as fn() -> f64);
    let r = s.load(&fixture("stage1_tiny_cosmo.safetensors"), &read("assets/tokenizer.json"), Some(&fixture("stage2_tiny.safetensors")));
    assert!(matches!(r, Response::Load { stage2: Some(_), .. }), "{r:?}");
    s
}

fn error_of(r: &[Response]) -> (ErrorKind, String) {
    match r {
        [Response::Error { kind, message, .. }] => (*kind, message.clone()),
        other => panic!("expected one error, got {other:?}"),
    }
}

#[test]
fn streams_every_step_then_the_prediction_matching_the_native_pipeline() {
    let mut s = tiny_session();
    let first = s.handle(push_request(1, Some(4)));
    let total = match first.as_slice() {
        [Response::Progress { phase: ProgressPhase::Steps, loaded: 0, total, .. }] => *total,
        other => panic!("{other:?}"),
    };
    let out = s.run_to_end();
    assert!(!s.busy());
    let steps: Vec<(usize, usize, usize)> = out
        .iter()
        .filter_map(|r| match r {
            Response::Step { frame, index, total, rgba, size, .. } => {
                assert_eq!(rgba.len(), (*size * *size * 4) as usize);
                Some((*frame, *index, *total))
            }
            _ => None,
        })
        .collect();
    assert_eq!(steps.len() as u64, total, "one step message per denoising step");
    let n = steps[0].2;
    let want: Vec<(usize, usize, usize)> = (0..2).flat_map(|f| (0..n).map(move |i| (f, i, n))).collect();
    assert_eq!(steps, want, "t = 2's steps in order, then t = 3's");
    let actions: Vec<usize> = out.iter().filter_map(|r| if let Response::Action { frame, .. } = r { Some(*frame) } else { None }).collect();
    assert_eq!(actions, vec![0, 1]);
    let Some(Response::Prediction { id, states, frames, steps: Some(k), timings_ms, .. }) = out.last() else { panic!("{:?}", out.last()) };
    assert_eq!((*id, *k), (1, n));
    assert!(timings_ms.total >= timings_ms.denoise && timings_ms.denoise > 0.0);
    // the same as the CLI's path (Pipeline::predict) on the same input
    let m = s.models().unwrap();
    let size = m.resolution();
    let fr = egopm::io::frames::decode_pair((&read("assets/examples/push-t0.png"), "a"), (&read("assets/examples/push-t1.png"), "b"), size).unwrap();
    let Request::Predict { boxes, .. } = push_request(1, None) else { unreachable!() };
    let mut req = egopm::pipeline::Request::new([&fr[0].rgb, &fr[1].rgb], boxes, "push the puck to the goal", 5);
    req.steps = Some(4);
    let native = m.pipeline.predict(&req, |_, _, _| Ok(())).unwrap();
    let native_frames = native.frames.unwrap();
    assert_eq!(states, &native.prediction.states);
    let frames = frames.as_ref().unwrap();
    for k in 0..2 {
        let rgb: Vec<u8> = frames[k].chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
        assert_eq!(rgb, native_frames[k]);
    }
}

#[test]
fn cancel_stops_between_steps_and_busy_is_refused() {
    let mut s = tiny_session();
    s.handle(push_request(7, Some(6)));
    s.next();
    s.next();
    assert!(s.busy());
    let (kind, msg) = error_of(&s.handle(push_request(8, Some(6))));
    assert_eq!(kind, ErrorKind::Busy);
    assert!(msg.contains("still running"), "{msg}");
    assert!(s.handle(Request::Cancel { id: 99 }).is_empty(), "cancelling another id changes nothing");
    assert_eq!(s.handle(Request::Cancel { id: 7 }), vec![Response::Cancelled { id: 7 }]);
    assert!(!s.busy() && s.next().is_empty());
    // and the session takes the next prediction
    s.handle(push_request(9, Some(2)));
    assert!(matches!(s.run_to_end().last(), Some(Response::Prediction { id: 9, .. })));
}

#[test]
fn reimagine_draws_the_last_prediction_again_under_another_action() {
    let mut s = tiny_session();
    s.handle(push_request(1, Some(2)));
    let (_, states, frames) = prediction_of(&s.run_to_end());
    // Stage I's own actions again: the same prediction, from the input encoded once
    s.handle(Request::Reimagine { id: 2, of: 1, actions: vec![] });
    let out = s.run_to_end();
    let (id, same_states, same) = prediction_of(&out);
    assert_eq!((id, &same_states, &same), (2, &states, &frames));
    let Some(Response::Prediction { timings_ms, .. }) = out.last() else { unreachable!() };
    assert_eq!(timings_ms.input, 0.0, "the input is not decoded or encoded again");
    assert!(!out.iter().any(|r| matches!(r, Response::Step { .. })), "a redraw is shown whole: no step previews");
    assert!(out.iter().any(|r| matches!(r, Response::Progress { .. })), "its steps still report progress");
    // t = 2's box moved: t = 2 is drawn under it (Stage I's narration of t = 2 stays its own), t = 3 follows from it
    let b = states[0].boxes[0];
    let moved = [b[0] + 0.2, b[1], (b[2] + 0.2).min(1.0), b[3]];
    s.handle(Request::Reimagine { id: 3, of: 1, actions: vec![Some(vec![moved])] });
    let (_, cf_states, cf) = prediction_of(&s.run_to_end());
    assert_eq!(cf_states[0].narration, states[0].narration);
    assert_ne!(cf[0], frames[0], "t = 2 drawn under the moved box");
    // the same request gives the same frames (the base run is not consumed)
    s.handle(Request::Reimagine { id: 4, of: 1, actions: vec![Some(vec![moved])] });
    assert_eq!(prediction_of(&s.run_to_end()).2, cf);
    // both the model's own prediction and the last re-imagined one export
    for of in [1, 4] {
        assert!(matches!(s.handle(Request::Export { id: 20, of }).as_slice(), [Response::Export { .. }]), "export {of}");
    }
    assert_eq!(error_of(&s.handle(Request::Export { id: 21, of: 3 })).0, ErrorKind::Input, "an earlier re-imagined one is gone");
    // the same as predicting with the action given up front
    let Request::Predict { id: _, frames: f, prompt, boxes, steps, seed, guidance, states: n, .. } = push_request(5, Some(2)) else { unreachable!() };
    s.handle(Request::Predict { id: 5, frames: f, prompt, boxes, steps, seed, guidance, states: n, actions: Some(vec![Some(vec![moved])]) });
    assert_eq!(prediction_of(&s.run_to_end()).2, cf);
    // only the last prediction can be reimagined; bad boxes and too many states are input errors
    let (kind, msg) = error_of(&s.handle(Request::Reimagine { id: 6, of: 1, actions: vec![] }));
    assert!(kind == ErrorKind::Input && msg.contains("not the last one (5)"), "{kind:?} {msg}");
    let (kind, msg) = error_of(&s.handle(Request::Reimagine { id: 7, of: 5, actions: vec![Some(vec![[0.5, 0.5, 0.2, 0.9]])] }));
    assert_eq!(kind, ErrorKind::Input, "{msg}");
    let (kind, msg) = error_of(&s.handle(Request::Reimagine { id: 8, of: 5, actions: vec![None, None, None] }));
    assert!(kind == ErrorKind::Input && msg.contains("3 action overrides for 2 predicted states"), "{msg}");
    // while one runs, another is busy
    s.handle(Request::Reimagine { id: 9, of: 5, actions: vec![] });
    s.next();
    assert_eq!(error_of(&s.handle(Request::Reimagine { id: 10, of: 5, actions: vec![] })).0, ErrorKind::Busy);
}

/// `push_request` with another seed.
fn push_seeded(id: u32, seed: u32) -> Request {
    let Request::Predict { frames, prompt, boxes, steps, guidance, states, actions, .. } = push_request(id, Some(2)) else { unreachable!() };
    Request::Predict { id, frames, prompt, boxes, steps, seed: Some(seed), guidance, states, actions }
}

#[test]
fn the_same_input_with_another_seed_reuses_its_encoding_and_draws_what_a_fresh_session_draws() {
    let mut s = tiny_session();
    s.handle(push_seeded(1, 5));
    let (_, _, seed5) = prediction_of(&s.run_to_end());
    s.handle(push_seeded(2, 6));
    let again = s.run_to_end();
    assert!(matches!(again.last(), Some(Response::Prediction { seed: 6, .. })), "{:?}", again.last());
    let (_, states6, seed6) = prediction_of(&again);
    assert_ne!(seed6, seed5, "another seed, another future");
    // what a session that never saw seed 5 draws for seed 6: the same states and frames
    let mut fresh = tiny_session();
    fresh.handle(push_seeded(1, 6));
    let out = fresh.run_to_end();
    assert_eq!(prediction_of(&out), (1, states6.clone(), seed6.clone()));
    // (that the encoding and Stage I's t = 2 are not computed again is measured, not asserted: `egopm bench`'s
    // predictions change one pixel every other time so that each encodes its input)
    // and the reimagined one of the reseeded prediction draws with its own seed's noise
    s.handle(Request::Reimagine { id: 3, of: 2, actions: vec![] });
    assert_eq!(prediction_of(&s.run_to_end()).2, seed6);
    // another prompt is another input
    let Request::Predict { frames, boxes, steps, guidance, states, actions, .. } = push_seeded(4, 6) else { unreachable!() };
    s.handle(Request::Predict { id: 4, frames, prompt: "push the puck to the left".into(), boxes, steps, seed: Some(6), guidance, states, actions });
    let other = s.run_to_end();
    let mut fresh = tiny_session();
    let Request::Predict { frames, boxes, steps, guidance, states, actions, .. } = push_seeded(4, 6) else { unreachable!() };
    fresh.handle(Request::Predict { id: 4, frames, prompt: "push the puck to the left".into(), boxes, steps, seed: Some(6), guidance, states, actions });
    assert_eq!(prediction_of(&other), prediction_of(&fresh.run_to_end()));
}

#[test]
fn a_rollout_answers_a_frame_and_a_state_per_predicted_state() {
    let mut s = tiny_session();
    let Request::Predict { id, frames, prompt, boxes, steps, seed, guidance, .. } = push_request(1, Some(1)) else { unreachable!() };
    let first = s.handle(Request::Predict { id, frames, prompt, boxes, steps, seed, guidance, states: Some(5), actions: None });
    assert!(matches!(first.as_slice(), [Response::Progress { total: 5, .. }]), "{first:?}");
    let out = s.run_to_end();
    let (_, states, frames) = prediction_of(&out);
    assert_eq!((states.len(), frames.len()), (5, 5));
    // t = 2 and t = 3 as the two-state prediction draws them (the noise is drawn once for every state)
    s.handle(push_request(2, Some(1)));
    let (_, two_states, two) = prediction_of(&s.run_to_end());
    assert_eq!((&states[..2], &frames[..2]), (&two_states[..], &two[..]));
    let Request::Predict { id, frames, prompt, boxes, steps, seed, guidance, .. } = push_request(3, Some(1)) else { unreachable!() };
    let (kind, msg) = error_of(&s.handle(Request::Predict { id, frames, prompt, boxes, steps, seed, guidance, states: Some(17), actions: None }));
    assert!(kind == ErrorKind::Input && msg.contains("between 2 and 16"), "{msg}");
    // the last finished prediction's files: a GIF of t = 1 and each state, and the strip
    match s.handle(Request::Export { id: 4, of: 2 }).as_slice() {
        [Response::Export { id: 4, of: 2, gif, strip_png }] => {
            use image::AnimationDecoder;
            let dec = image::codecs::gif::GifDecoder::new(std::io::Cursor::new(gif.to_vec())).unwrap();
            assert_eq!(dec.into_frames().count(), 3, "t = 1, t = 2, t = 3");
            let strip = image::load_from_memory(strip_png).unwrap();
            assert!(strip.width() > 3 * strip.height(), "{}x{}", strip.width(), strip.height());
        }
        other => panic!("{other:?}"),
    }
    let (kind, msg) = error_of(&s.handle(Request::Export { id: 5, of: 1 }));
    assert!(kind == ErrorKind::Input && msg.contains("(2)"), "only the last prediction's: {msg}");
}

#[test]
fn bad_input_is_an_input_error_and_the_session_keeps_working() {
    let mut s = tiny_session();
    let with = |frames: [FrameInput; 2], prompt: &str, boxes: Option<[Vec<[f32; 4]>; 2]>| Request::Predict {
        id: 3, frames, prompt: prompt.into(), boxes, steps: Some(2), seed: None, guidance: None, states: None, actions: None,
    };
    let text = FrameInput::Encoded { name: "notes.txt".into(), bytes: b"hello, not an image".to_vec().into() };
    let (k, m) = error_of(&s.handle(with([text, encoded("push-t1.png")], "push", None)));
    assert_eq!(k, ErrorKind::Input);
    assert!(m.contains("notes.txt") && m.contains("not an image"), "{m}");
    let png = read("assets/examples/push-t1.png");
    let corrupt = FrameInput::Encoded { name: "half.png".into(), bytes: png[..png.len() / 2].to_vec().into() };
    let (_, m) = error_of(&s.handle(with([encoded("push-t0.png"), corrupt], "push", None)));
    assert!(m.contains("half.png") && m.contains("corrupt"), "{m}");
    // a header claiming 6000x4000 is refused before any pixel is decoded
    let big = read("tests/fixtures/huge-header.png");
    let (_, m) = error_of(&s.handle(with([FrameInput::Encoded { name: "big.png".into(), bytes: big.into() }, encoded("push-t1.png")], "push", None)));
    assert!(m.contains("24.0 megapixels"), "{m}");
    let (_, m) = error_of(&s.handle(with([encoded("push-t0.png"), encoded("push-t1.png")], "   ", None)));
    assert!(m.contains("prompt is empty"), "{m}");
    let rgba = FrameInput::Rgba { name: "canvas".into(), width: 10, height: 10, data: vec![0u8; 399].into() };
    let (_, m) = error_of(&s.handle(with([rgba, encoded("push-t1.png")], "push", None)));
    assert!(m.contains("399 bytes"), "{m}");
    let (_, m) = error_of(&s.handle(with([encoded("push-t0.png"), encoded("push-t1.png")], "push", Some([vec![[0.5, 0.5, 0.2, 0.9]], vec![]]))));
    assert!(m.contains("x0 > x1"), "{m}");
    // a very long prompt is cut, not refused; RGBA frames of another size are resized with a note
    let long = "push the puck to the goal ".repeat(200);
    let px = FrameInput::Rgba { name: "canvas".into(), width: 100, height: 80, data: vec![200u8; 100 * 80 * 4].into() };
    s.handle(with([px, encoded("push-t1.png")], &long, None));
    let out = s.run_to_end();
    let Some(Response::Prediction { prompt_truncated, notes, .. }) = out.last() else { panic!("{out:?}") };
    assert!(*prompt_truncated);
    assert!(notes.iter().any(|n| n.contains("resized from 100x80")), "{notes:?}");
    assert!(notes.iter().any(|n| n.contains("differ in size")), "{notes:?}");
}

#[test]
fn a_load_of_files_checked_against_the_manifest_reports_what_a_hashing_load_reports() {
    let m = egopm::io::manifest::parse(&read("assets/model.json"), "model.json").unwrap();
    let f = |k: &str| (read(&format!("assets/{}", m[k].path)), m[k].sha256.clone());
    let ((s1, h1), (s2, h2), tok) = (f("stage1"), f("stage2"), read("assets/tokenizer.json"));
    let mut a = Session::new(clock as fn() -> f64);
    let mut b = Session::new(clock as fn() -> f64);
    let info = |r: Response| match r {
        Response::Load { stage1, stage2, resolution, default_steps, .. } => (stage1, stage2, resolution, default_steps),
        other => panic!("{other:?}"),
    };
    let (ra, rb) = (info(a.load(&s1, &tok, Some(&s2))), info(b.load_verified((&s1, &h1), &tok, Some((&s2, &h2)))));
    assert_eq!(ra, rb);
    assert_eq!((ra.0.sha256.as_str(), ra.1.as_ref().unwrap().sha256.as_str()), (h1.as_str(), h2.as_str()), "the manifest's hashes are the files'");
    // the out-of-domain statistics know this Stage I by the hash given
    assert_eq!(b.load_ood(&read("assets/ood.json")), None);
    a.handle(push_request(1, None));
    b.handle(push_request(1, None));
    assert_eq!(prediction_of(&a.run_to_end()), prediction_of(&b.run_to_end()));
}

#[test]
fn predict_before_load_and_broken_weights_say_so() {
    let mut s = Session::new(clock as fn() -> f64);
    let (k, _) = error_of(&s.handle(push_request(1, None)));
    assert_eq!(k, ErrorKind::NotLoaded);
    let w = fixture("stage1_tiny_cosmo.safetensors");
    let r = s.load(&w[..w.len() / 3], &read("assets/tokenizer.json"), None);
    assert!(matches!(r, Response::Error { kind: ErrorKind::Load, .. }), "{r:?}");
    assert!(s.models().is_none());
}

#[test]
fn the_shipped_weights_refuse_another_tokenizer() {
    // the same vocabulary, other bytes: the header's tokenizer SHA-256 no longer matches
    let mut s = Session::new(clock as fn() -> f64);
    let mut tok = read("assets/tokenizer.json");
    tok.push(b'\n');
    let r = s.load(&read("assets/student/stage1.safetensors"), &tok, Some(&read("assets/student/stage2.safetensors")));
    let Response::Error { kind: ErrorKind::Load, message, .. } = &r else { panic!("{r:?}") };
    assert!(message.contains("tokenizer"), "{message}");
    assert!(s.models().is_none());
}

#[test]
fn shipped_stage1_predicts_in_one_message_without_stage2() {
    let mut s = Session::new(clock as fn() -> f64);
    let r = s.load(&read("assets/student/stage1.safetensors"), &read("assets/tokenizer.json"), None);
    assert!(matches!(r, Response::Load { stage2: None, resolution: 64, .. }), "{r:?}");
    let out = s.handle(push_request(2, None));
    let [Response::Prediction { states, frames: None, .. }] = out.as_slice() else { panic!("{out:?}") };
    assert_eq!(states.len(), 2);
    assert!(!s.busy());
}

/// The native prediction the wasm test (`crate/tests/wasm.rs`) compares
/// with: the shipped model (the quantized student) on the push example. Regenerate with
/// `EGOPM_REGEN=1 cargo test --test session`.
#[test]
fn native_reference_for_the_browser_test_is_current() {
    let mut s = Session::new(clock as fn() -> f64);
    let stage2 = std::fs::read(root().join("assets/student/stage2.safetensors")).ok();
    s.load(&read("assets/student/stage1.safetensors"), &read("assets/tokenizer.json"), stage2.as_deref());
    let mut all = s.handle(push_request(1, None));
    all.extend(s.run_to_end());
    let Some(Response::Prediction { states, frames, size, .. }) = all.last() else { panic!("{all:?}") };
    let got = serde_json::json!({
        "boxes": states.iter().map(|s| s.boxes.clone()).collect::<Vec<_>>(),
        "narration": states.iter().map(|s| s.narration.clone()).collect::<Vec<_>>(),
        "frames_sha256": frames.as_ref().map(|f| f.iter().map(|b| egopm::web::session::sha256_hex(b)).collect::<Vec<_>>()),
        "size": size,
    });
    let path = root().join("crate/tests/fixtures/web_native_push.json");
    if std::env::var_os("EGOPM_REGEN").is_some() {
        std::fs::write(&path, serde_json::to_string_pretty(&got).unwrap() + "\n").unwrap();
        // the frames themselves, for the browser test's PSNR
        for (k, f) in frames.iter().flatten().enumerate() {
            let rgb: Vec<u8> = f.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
            let img = image::RgbImage::from_raw(*size, *size, rgb).unwrap();
            img.save(root().join(format!("crate/tests/fixtures/web_native_push_t{}.png", k + 2))).unwrap();
        }
    }
    let want: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(got["narration"], want["narration"], "regenerate with EGOPM_REGEN=1 cargo test --test session");
    assert_eq!(got["frames_sha256"], want["frames_sha256"], "regenerate with EGOPM_REGEN=1 cargo test --test session");
    let (g, w) = (got["boxes"].to_string(), want["boxes"].to_string());
    let nums = |s: &str| s.split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-' || c == 'e')).filter(|t| !t.is_empty()).map(|t| t.parse::<f64>().unwrap()).collect::<Vec<_>>();
    let (g, w) = (nums(&g), nums(&w));
    assert_eq!(g.len(), w.len());
    assert!(g.iter().zip(&w).all(|(a, b)| (a - b).abs() < 1e-6), "{g:?} vs {w:?}: regenerate with EGOPM_REGEN=1");
}

/// The native 12-state rollout of the push example (the browser test's
/// reference for "dream on"): narrations and boxes, and the exported strip
/// (the same picture `egopm predict --rollout 12` writes as rollout-strip.png).
#[test]
fn native_rollout_reference_for_the_browser_test_is_current() {
    let mut s = Session::new(clock as fn() -> f64);
    s.load(&read("assets/student/stage1.safetensors"), &read("assets/tokenizer.json"), Some(&read("assets/student/stage2.safetensors")));
    let Request::Predict { frames, prompt, boxes, steps, seed, guidance, .. } = push_request(1, None) else { unreachable!() };
    s.handle(Request::Predict { id: 1, frames, prompt, boxes, steps, seed, guidance, states: Some(12), actions: None });
    let (_, states, _) = prediction_of(&s.run_to_end());
    let exported = s.handle(Request::Export { id: 2, of: 1 });
    let [Response::Export { strip_png, gif, .. }] = exported.as_slice() else { panic!("no export: {exported:?}") };
    let got = serde_json::json!({
        "narration": states.iter().map(|s| s.narration.clone()).collect::<Vec<_>>(),
        "boxes": states.iter().map(|s| s.boxes.clone()).collect::<Vec<_>>(),
        "strip_sha256": egopm::web::session::sha256_hex(strip_png),
    });
    let path = root().join("crate/tests/fixtures/web_native_push_rollout.json");
    if std::env::var_os("EGOPM_REGEN").is_some() {
        std::fs::write(&path, serde_json::to_string_pretty(&got).unwrap() + "\n").unwrap();
        std::fs::write(root().join("crate/tests/fixtures/web_native_push_rollout.png"), strip_png).unwrap();
    }
    let want: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(got["narration"], want["narration"], "regenerate with EGOPM_REGEN=1 cargo test --test session");
    assert_eq!(got["strip_sha256"], want["strip_sha256"], "regenerate with EGOPM_REGEN=1 cargo test --test session");
    assert!(!gif.is_empty());
}

#[test]
fn the_shipped_out_of_domain_check_passes_the_example_and_flags_noise() {
    let mut s = Session::new(clock as fn() -> f64);
    s.load(&read("assets/student/stage1.safetensors"), &read("assets/tokenizer.json"), Some(&read("assets/student/stage2.safetensors")));
    assert_eq!(s.load_ood(&read("assets/ood.json")), None);
    s.handle(push_request(1, None));
    let out = s.run_to_end();
    let Some(Response::Prediction { ood: Some(o), .. }) = out.last() else { panic!("{:?}", out.last()) };
    assert!(!o.flagged && o.score < o.threshold, "{o:?}");
    // frames of noise are unlike any simulated scene
    let mut seed = 1u64;
    let noise: Vec<u8> = (0..64 * 64 * 4).map(|_| { seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1); (seed >> 56) as u8 }).collect();
    let frame = || FrameInput::Rgba { name: "noise".into(), width: 64, height: 64, data: noise.clone().into() };
    s.handle(Request::Predict { id: 2, frames: [frame(), frame()], prompt: "pick up the cup".into(), boxes: None, steps: None, seed: None,
                                guidance: None, states: None, actions: None });
    let out = s.run_to_end();
    let Some(Response::Prediction { ood: Some(o), .. }) = out.last() else { panic!("{:?}", out.last()) };
    assert!(o.flagged, "{o:?}");
    // statistics of another Stage I are a load error; a broken file too
    let mut tiny = tiny_session();
    let (kind, msg) = error_of(&[tiny.load_ood(&read("assets/ood.json")).unwrap()]);
    assert!(kind == ErrorKind::Load && msg.contains("another Stage I"), "{msg}");
    let (kind, msg) = error_of(&[s.load_ood(b"{\"format\": 1}").unwrap()]);
    assert!(kind == ErrorKind::Load && msg.contains("not an out-of-domain statistics file"), "{msg}");
}

#[test]
fn model_manifest_lists_the_shipped_files() {
    let m: serde_json::Value = serde_json::from_slice(&read("assets/model.json")).unwrap();
    let mut files: Vec<(&str, String)> =
        vec![("stage1", "student/stage1.safetensors".into()), ("tokenizer", "tokenizer.json".into())];
    if root().join("assets/student/stage2.safetensors").exists() {
        files.push(("stage2", "student/stage2.safetensors".into()));
    }
    files.push(("ood", "ood.json".into()));
    let bytes: Vec<Vec<u8>> = files.iter().map(|(_, p)| read(&format!("assets/{p}"))).collect();
    let refs: Vec<(&str, &str, &[u8])> = files.iter().zip(&bytes).map(|((n, p), b)| (*n, p.as_str(), b.as_slice())).collect();
    assert_eq!(m, manifest(&refs), "assets/model.json is stale: run `egopm manifest`");
    // the reader (Python bindings, `Pipeline::from_manifest`) gives those bytes, and refuses a changed file
    let f = egopm::io::manifest::read(&root().join("assets/model.json")).unwrap();
    assert_eq!((&f.stage1, &f.tokenizer), (&bytes[0], &bytes[1]));
    assert_eq!(f.stage2.as_ref(), bytes.get(2));
    assert_eq!(f.ood.as_ref(), bytes.get(3));
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("model.json"), serde_json::to_vec(&m).unwrap()).unwrap();
    std::fs::create_dir(dir.path().join("student")).unwrap();
    for ((_, p), b) in files.iter().zip(&bytes) {
        let mut b = b.clone();
        if p.ends_with("stage1.safetensors") {
            *b.last_mut().unwrap() ^= 1;
        }
        std::fs::write(dir.path().join(p), b).unwrap();
    }
    let e = egopm::io::manifest::read(&dir.path().join("model.json")).unwrap_err().to_string();
    assert!(e.contains("SHA-256") && e.contains("egopm manifest"), "{e}");
}

#[test]
fn requests_parse_from_the_json_the_page_sends() {
    let j = r#"{"type":"predict","id":4,"frames":[{"kind":"encoded","name":"a.png","bytes":[1,2]},
        {"kind":"rgba","name":"c","width":1,"height":1,"data":[1,2,3,4]}],"prompt":"open the door","boxes":null,"seed":3}"#;
    let r: Request = serde_json::from_str(j).unwrap();
    assert!(matches!(r, Request::Predict { id: 4, steps: None, seed: Some(3), .. }));
    assert!(serde_json::from_str::<Request>(r#"{"type":"predict","id":1}"#).is_err());
    assert!(serde_json::from_str::<Request>(r#"{"type":"cancel","id":1,"extra":2}"#).is_err(), "unknown fields are refused");
}

/// Each message type with its field names, from serializing one of each.
fn rust_messages() -> BTreeMap<String, BTreeSet<String>> {
    let info = ModelInfo { bytes: 1, sha256: "x".into() };
    let state = egopm::model::stage1::StatePrediction {
        boxes: vec![], box_presence: vec![], robot_state: [0.0; 4], narration: String::new(),
        narration_ids: vec![], action_embedding: vec![], text_embedding: vec![],
    };
    let values: Vec<(&str, serde_json::Value)> = vec![
        ("request", serde_json::to_value(Request::Load { manifest: "m".into() }).unwrap()),
        ("request", serde_json::to_value(push_request(1, Some(1))).unwrap()),
        ("request", serde_json::to_value(Request::Reimagine { id: 2, of: 1, actions: vec![None] }).unwrap()),
        ("request", serde_json::to_value(Request::Export { id: 3, of: 1 }).unwrap()),
        ("request", serde_json::to_value(Request::Cancel { id: 1 }).unwrap()),
        ("response", serde_json::to_value(Response::Progress { phase: ProgressPhase::Steps, loaded: 0, total: 1, file: None }).unwrap()),
        ("response", serde_json::to_value(Response::Load { stage1: info.clone(), stage2: None, resolution: 64, default_steps: 1, ms: 0.0 }).unwrap()),
        ("response", serde_json::to_value(Response::Action { id: 1, frame: 0, boxes: vec![], narration: String::new(), ms: 0.0 }).unwrap()),
        ("response", serde_json::to_value(Response::Step { id: 1, frame: 0, index: 0, total: 1, timestep: 1.0, ms: 0.0, size: 1, rgba: vec![].into() }).unwrap()),
        ("response", serde_json::to_value(Response::Prediction { id: 1, states: vec![state.clone()], frames: None, size: 64, steps: None, seed: 0, prompt_truncated: false, notes: vec![], timings_ms: Timings::default(), memory_bytes: None, ood: None }).unwrap()),
        ("response", serde_json::to_value(Response::Export { id: 3, of: 1, gif: vec![].into(), strip_png: vec![].into() }).unwrap()),
        ("response", serde_json::to_value(Response::Error { id: None, kind: ErrorKind::Input, message: String::new() }).unwrap()),
        ("response", serde_json::to_value(Response::Cancelled { id: 1 }).unwrap()),
    ];
    let mut out = BTreeMap::new();
    for (side, v) in values {
        let o = v.as_object().unwrap();
        let name = format!("{side}:{}", o["type"].as_str().unwrap());
        out.insert(name, o.keys().cloned().collect());
    }
    out.insert("state".into(), serde_json::to_value(&state).unwrap().as_object().unwrap().keys().cloned().collect());
    out.insert("timings".into(), serde_json::to_value(Timings::default()).unwrap().as_object().unwrap().keys().cloned().collect());
    out
}

/// The same from web/protocol.js: each `@typedef {object} XRequest|XResponse`
/// block's `@property` names.
fn js_messages() -> BTreeMap<String, BTreeSet<String>> {
    let text = std::fs::read_to_string(root().join("web/protocol.js")).unwrap();
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut current: Option<String> = None;
    for line in text.lines() {
        let l = line.trim_start_matches([' ', '*', '/']).trim();
        if let Some(rest) = l.strip_prefix("@typedef {object} ") {
            let name = rest.split_whitespace().next().unwrap();
            current = if let Some(n) = name.strip_suffix("Request") {
                Some(format!("request:{}", n.to_lowercase()))
            } else if let Some(n) = name.strip_suffix("Response") {
                Some(format!("response:{}", n.to_lowercase()))
            } else if name == "StatePrediction" {
                Some("state".into())
            } else if name == "Timings" {
                Some("timings".into())
            } else {
                None
            };
            if let Some(c) = &current {
                out.entry(c.clone()).or_default();
            }
        } else if l.starts_with("@typedef") {
            current = None;
        } else if let (Some(c), Some(rest)) = (&current, l.strip_prefix("@property ")) {
            let after = rest.rsplit_once('}').map(|(_, a)| a).unwrap_or(rest).trim();
            let name = after.split_whitespace().next().unwrap().trim_matches(['[', ']']);
            out.get_mut(c).unwrap().insert(name.to_string());
        }
    }
    out
}

#[test]
fn protocol_js_mirrors_the_rust_protocol() {
    assert_eq!(js_messages(), rust_messages(), "web/protocol.js and crate/src/web/protocol.rs disagree");
}

//! Stage I: parity of the candle model with the PyTorch one
//! (`train/model/stage1/__init__.py`) on the fixtures `python -m train.parity` wrote (the
//! "tiny" config with seeded random weights), module shapes, `[MASK]`
//! handling, the end-to-end rollout, the blind baseline, bad input, and the
//! shipped weights. Tolerance: 1e-4 absolute on activations (f32); generated
//! token ids must be equal.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, IndexOp, Tensor};
use egopm::model::stage1::blind::Blind;
use egopm::model::stage1::{
    box_digits, decode_action, digits_box, first_box, Action, Sampling, StageOne, StateInput, ACTION_DIM, TEXT_DIGITS,
};
use egopm::model::tokenizer::TextTokenizer;

const TOL: f32 = 1e-4;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn io() -> HashMap<String, Tensor> {
    candle_core::safetensors::load_buffer(&fixture("stage1_tiny_io.safetensors"), &Device::Cpu).unwrap()
}

fn model(name: &str) -> StageOne {
    let f = format!("stage1_tiny_{name}.safetensors");
    StageOne::from_bytes(&fixture(&f), &f).unwrap()
}

fn ids_of(t: &Tensor) -> Vec<u32> {
    t.to_dtype(DType::I64).unwrap().to_vec1::<i64>().unwrap().into_iter().map(|v| v as u32).collect()
}

fn vec4(t: &Tensor) -> [f32; 4] {
    let v = t.to_vec1::<f32>().unwrap();
    [v[0], v[1], v[2], v[3]]
}

/// The teacher-forced rows of model `name`'s fixture: its states (row r),
/// prompt and full ids.
fn forced_row(io: &HashMap<String, Tensor>, name: &str, r: usize) -> (Vec<StateInput>, Vec<u32>, Vec<u32>) {
    let vm = io[&format!("{name}.vis_masked")].to_vec2::<u8>().unwrap();
    let am = io[&format!("{name}.act_masked")].to_vec2::<u8>().unwrap();
    let states = (0..2)
        .map(|s| {
            let a: Vec<f32> = io[&format!("{name}.actions")].i((r, s)).unwrap().to_vec1().unwrap();
            StateInput {
                features: (vm[r][s] == 0).then(|| io[&format!("{name}.feats")].i((r, s)).unwrap()),
                action: (am[r][s] == 0).then(|| a.try_into().unwrap()),
                digits: None,
            }
        })
        .collect();
    (states, ids_of(&io[&format!("{name}.prompt{r}")]), ids_of(&io[&format!("{name}.ids")].i(r).unwrap()))
}

/// The rows of PyTorch's (L, n) output that Rust computes: all, or where
/// `mask_prompt_pad` leaves the prompt's [PAD]s out, the kept ones.
fn kept_rows(io: &HashMap<String, Tensor>, name: &str, key: &str, r: usize) -> Tensor {
    let t = io[&format!("{name}.{key}")].i(r).unwrap();
    match io.get(&format!("{name}.kept")) {
        None => t,
        Some(k) => {
            let rows: Vec<u32> = k.i(r).unwrap().to_vec1::<u8>().unwrap().iter().enumerate()
                .filter(|(_, &v)| v == 1).map(|(i, _)| i as u32).collect();
            t.index_select(&Tensor::new(rows, &Device::Cpu).unwrap(), 0).unwrap()
        }
    }
}

#[test]
fn features_and_teacher_forced_forward_match_pytorch() {
    let io = io();
    // "packed": a coarser pooling fed the finer features (Stage II's) and the prompt's [PAD]s left out;
    // "actions": the decoder reads the input actions (the blocks are the same)
    for name in ["cosmo", "packed", "actions"] {
        let m = model(name);
        let c = &m.cfg;
        let images = io[&format!("{name}.images")].flatten_to(1).unwrap();
        let feats = m.features_at(&images, 2).unwrap().reshape(io[&format!("{name}.feats")].dims()).unwrap();
        let d = max_abs_diff(&feats, &io[&format!("{name}.feats")]);
        assert!(d < TOL, "{name}: features differ by {d}");
        assert_eq!(m.features(&images).unwrap().dim(1).unwrap(), c.vision_tokens());
        let n = c.narr_start() + 1;
        for r in 0..2 {
            let (states, prompt, row) = forced_row(&io, name, r);
            assert_eq!(m.prefix_ids(&states, &prompt).unwrap(), row[..n], "{name}: prefix layout, row {r}");
            let (logits, hidden) = m.forward_full(&states, &prompt, &row[n..]).unwrap();
            let dl = max_abs_diff(&logits, &kept_rows(&io, name, "logits", r));
            let dh = max_abs_diff(&hidden, &kept_rows(&io, name, "hidden", r));
            assert!(dl < TOL && dh < TOL, "{name} row {r}: logits differ by {dl}, hidden by {dh}");
            let pads = if c.mask_prompt_pad { c.max_prompt_tokens - prompt.len().min(c.max_prompt_tokens) } else { 0 };
            assert_eq!(logits.dims(), [c.max_seq() - pads, c.vocab_size], "{name} row {r}");
        }
    }
    let m = model("packed");
    let (mut odd, prompt, _) = forced_row(&io, "packed", 0);
    odd[1].features = Some(Tensor::zeros((3, m.cfg.clip.vision_width), DType::F32, &Device::Cpu).unwrap());
    assert!(m.forward_full(&odd, &prompt, &[]).is_err(), "3 vision tokens are no pooling of the grid");
}

/// Generation feeds the narration a token at a time through the token
/// decoder (plain loops, `egopm::model::stage1::decoder`), not candle's blocks: its hidden
/// states and logits must be PyTorch's teacher-forced rows, and a token past
/// the sequence an error.
#[test]
fn token_decoder_matches_the_teacher_forced_forward() {
    let io = io();
    for name in ["cosmo", "packed"] {
        let m = model(name);
        let n = m.cfg.narr_start() + 1;
        for r in 0..2 {
            let (states, prompt, row) = forced_row(&io, name, r);
            let (logits, hidden) = m.forward_tokens(&states, &prompt, &row[n..]).unwrap();
            assert_eq!(logits.len(), row.len() - n);
            for (k, (l, h)) in logits.iter().zip(&hidden).enumerate() {
                let dl = max_abs_diff(&Tensor::new(l.as_slice(), &Device::Cpu).unwrap(), &io[&format!("{name}.logits")].i((r, n + k)).unwrap());
                let dh = max_abs_diff(&Tensor::new(h.as_slice(), &Device::Cpu).unwrap(), &io[&format!("{name}.hidden")].i((r, n + k)).unwrap());
                assert!(dl < TOL && dh < TOL, "{name} row {r}, token {k}: logits differ by {dl}, hidden by {dh}");
            }
            let mut long = row[n..].to_vec();
            long.push(m.cfg.eos_id);
            assert!(m.forward_tokens(&states, &prompt, &long).is_err(), "a token past max_seq must be refused");
        }
    }
}

#[test]
fn rollout_matches_pytorch_for_cosmo_and_ablations() {
    let io = io();
    // "actions": the decoder reads the input states' actions too (act_dec_actions)
    for name in ["cosmo", "text", "single", "packed", "actions"] {
        let m = model(name);
        let feats = &io[&format!("{name}.feats")];
        let boxes = &io[&format!("{name}.boxes")];
        for (variant, with_boxes) in [("", true), ("nobox_", false)] {
            let pb = &io[&format!("{name}.{variant}pred_boxes")];
            let pn = io[&format!("{name}.{variant}pred_narr")].to_dtype(DType::I64).unwrap();
            for r in 0..2 {
                let prompt = ids_of(&io[&format!("{name}.prompt{r}")]);
                // the first row of the with-boxes case starts from the [MASK] state
                let masked_first = with_boxes && r == 0;
                let f0 = (!masked_first).then(|| feats.i((r, 0)).unwrap());
                let actions = with_boxes.then(|| {
                    [0, 1].map(|s| Action { boxes: vec![vec4(&boxes.i((r, s)).unwrap())], robot_state: None })
                });
                let spec = egopm::pipeline::RunSpec {
                    first_masked: f0.is_none(),
                    frames: egopm::pipeline::Frames::Features([f0, Some(feats.i((r, 1)).unwrap())]),
                    actions,
                    prompt_ids: prompt.clone(),
                    stage2: None,
                    sampling: Sampling::Greedy,
                    states: 2,
                };
                let mut run = egopm::pipeline::Run::new(&m, None, spec).unwrap();
                run.run_to_end(&m, None).unwrap();
                let out = run.finish().unwrap().steps;
                for k in 0..2 {
                    let want = vec4(&pb.i((r, k)).unwrap());
                    let got = first_box(&out[k].action);
                    let d = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                    assert!(d < TOL, "{name} {variant}row {r} t={}: box {got:?} vs {want:?}", k + 2);
                    let narr: Vec<u32> = pn.i((r, k)).unwrap().to_vec1::<i64>().unwrap().into_iter()
                        .filter(|&v| v >= 0).map(|v| v as u32).collect();
                    assert_eq!(out[k].narration_ids, narr, "{name} {variant}row {r} t={} narration", k + 2);
                    assert_eq!(out[k].action_embedding.len(), m.cfg.width);
                    assert_eq!(out[k].text_embedding.len(), narr.len());
                }
            }
        }
    }
}

/// The action decoder's raw output on PyTorch's teacher-forced `<ACT>`
/// states, for the decoder of the state alone and the one that reads the
/// input actions too (random action vectors: both hands, robot state and
/// flags; a [MASK]ed action in each row, read as zeros).
#[test]
fn raw_decoder_output_matches_pytorch_with_and_without_the_input_actions() {
    let io = io();
    for name in ["cosmo", "actions"] {
        let m = model(name);
        assert_eq!(m.cfg.act_dec_actions, name == "actions");
        let raw = io[&format!("{name}.raw")].to_vec2::<f32>().unwrap();
        let pos = io[&format!("{name}.act_pos")].to_dtype(DType::I64).unwrap().to_vec1::<i64>().unwrap();
        for r in 0..2 {
            let (states, _, _) = forced_row(&io, name, r);
            let h = io[&format!("{name}.hidden")].i((r, pos[r] as usize)).unwrap().to_vec1::<f32>().unwrap();
            let got = m.decode_raw(&h, &states).unwrap();
            let d = got.iter().zip(&raw[r]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(d < TOL, "{name} row {r}: the raw decoder output differs by {d}");
        }
        assert!(m.decode_raw(&[0.0; 3], &forced_row(&io, name, 0).0).is_err(), "a state of another width is refused");
    }
}

#[test]
fn decoder_output_matches_pytorch() {
    // the raw action decoder output at the <ACT> of the teacher-forced rows
    let m = model("cosmo");
    let io = io();
    let raw = io["cosmo.raw"].to_vec2::<f32>().unwrap();
    for r in raw {
        let a = decode_action(&r.try_into().unwrap(), None, m.cfg.anchor_step);
        assert_eq!(a.len(), ACTION_DIM);
        assert!(a[..8].iter().all(|v| (0.0..=1.0).contains(v)), "boxes in [0, 1]: {a:?}");
        assert!(a[0] <= a[2] && a[1] <= a[3], "xyxy order");
        assert_eq!(a[ACTION_DIM - 1], 1.0);
    }
    assert!(m.cfg.validate().is_ok());
    // with an anchor a zero output keeps the anchor's box (the decoder predicts motion)
    let anchor = Action { boxes: vec![[0.1, 0.2, 0.3, 0.4]], robot_state: None }.vector(&m.cfg);
    let z = decode_action(&[0.0; ACTION_DIM - 1], Some(&anchor), 0.1);
    assert_eq!(first_box(&z), [0.1, 0.2, 0.3, 0.4]);
    assert_eq!(z[4..8], [0.25, 0.25, 0.75, 0.75]); // the second slot has no anchor box: absolute
}

#[test]
fn mask_state_changes_the_prediction_and_missing_features_equal_mask() {
    let m = model("cosmo");
    let io = io();
    let feats = &io["cosmo.feats"];
    let prompt = ids_of(&io["cosmo.prompt0"]);
    let b = Action { boxes: vec![[0.2, 0.2, 0.4, 0.5]], robot_state: None };
    let run = |f0: Option<Tensor>| {
        let mut s0 = StateInput { features: f0, action: Some(b.vector(&m.cfg)), digits: None };
        if s0.features.is_none() {
            s0.action = None;
        }
        let s1 = StateInput { features: Some(feats.i((0, 1)).unwrap()), action: Some(b.vector(&m.cfg)), digits: None };
        m.forward_full(&[s0, s1], &prompt, &[]).unwrap().1
    };
    let masked = run(None);
    let real = run(Some(feats.i((0, 0)).unwrap()));
    // the [MASK] state feeds the [MASK] embedding: positions before it agree, later ones differ
    let v0 = m.cfg.vision_slot(0);
    assert!(max_abs_diff(&masked.narrow(0, 0, v0).unwrap(), &real.narrow(0, 0, v0).unwrap()) < 1e-6);
    let last = m.cfg.narr_start();
    assert!(max_abs_diff(&masked.i(last).unwrap(), &real.i(last).unwrap()) > 1e-4);
}

#[test]
fn text_digits_round_trip() {
    let b = [0.1234, 0.0, 0.5, 1.0];
    let d = box_digits(&b);
    assert_eq!(d.len(), TEXT_DIGITS);
    let back = digits_box(&d);
    for k in 0..4 {
        assert!((back[k] - b[k]).abs() <= 0.51 / 99.0);
    }
    // inverted coordinates come back ordered
    let got = digits_box(&[5, 0, 5, 0, 1, 0, 1, 0]);
    let want = [10.0 / 99.0, 10.0 / 99.0, 50.0 / 99.0, 50.0 / 99.0];
    assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "{got:?}");
}

#[test]
fn blind_matches_pytorch() {
    let io = candle_core::safetensors::load_buffer(&fixture("blind_tiny_io.safetensors"), &Device::Cpu).unwrap();
    let m = Blind::from_bytes(&fixture("blind_tiny.safetensors"), "blind_tiny.safetensors").unwrap();
    let has0 = io["has0"].to_vec1::<u8>().unwrap();
    let task = io["task"].to_vec1::<i64>().unwrap();
    let time = io["time"].to_vec1::<i64>().unwrap();
    for r in 0..3 {
        let b0 = vec4(&io["box0"].i(r).unwrap());
        let b1 = vec4(&io["box1"].i(r).unwrap());
        let out = m.predict((has0[r] == 1).then_some(b0), b1, task[r] as usize, time[r] as usize).unwrap();
        for k in 0..2 {
            let want = vec4(&io["out"].i((r, k)).unwrap());
            let d = want.iter().zip(&out[k]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(d < TOL, "row {r} t={}: {:?} vs {want:?}", k + 2, out[k]);
        }
    }
    assert!(m.predict(None, [0.0; 4], 10, 0).is_err(), "task out of range");
}

#[test]
fn damaged_or_wrong_weight_files_are_clear_errors() {
    let good = fixture("stage1_tiny_cosmo.safetensors");
    let err = |b: &[u8]| StageOne::from_bytes(b, "w.safetensors").unwrap_err().to_string();
    assert!(err(&good[..good.len() / 2]).contains("w.safetensors"));
    let mut flipped = good.clone();
    let n = flipped.len();
    flipped[n - 5] ^= 0x40;
    assert!(err(&flipped).contains("checksum"), "{}", err(&flipped));
    let clip = fixture("clip_tiny.safetensors");
    assert!(err(&clip).contains("expected `stage1`"), "{}", err(&clip));
}

#[test]
fn save_load_round_trip_keeps_every_tensor() {
    // the weight file holds exactly the module tree: reading it back through
    // safetensors gives the same names the model loads
    let bytes = fixture("stage1_tiny_cosmo.safetensors");
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let names: std::collections::BTreeSet<String> = st.names().into_iter().map(String::from).collect();
    for n in ["proj.weight", "token_embed.weight", "pos_embed", "blocks.0.attn.qkv.weight", "ln_final.weight",
        "lm_head.weight", "act_enc.fc1.weight", "act_dec.fc3.bias", "vision.cls"] {
        assert!(names.contains(n), "missing {n}");
    }
    let a = StageOne::from_bytes(&bytes, "a").unwrap();
    let b = StageOne::from_bytes(&bytes, "b").unwrap();
    assert_eq!(a.cfg, b.cfg);
    let json = serde_json::to_string(&a.cfg).unwrap();
    let back: egopm::model::stage1::StageOneConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, a.cfg);
}

fn tokenizer() -> TextTokenizer {
    TextTokenizer::from_file(root().join("../assets/tokenizer.json")).unwrap()
}

#[test]
fn eval_matches_the_python_evaluation_and_baselines() {
    let want: serde_json::Value =
        serde_json::from_slice(&fixture("stage1_eval_subset.json")).unwrap();
    let ds = egopm::data::Dataset::open(root().join("../assets/episodes")).unwrap();
    let blind = Blind::from_bytes(&fixture("blind_tiny.safetensors"), "blind").unwrap();
    let ev = egopm::eval::stage1_eval(&[("tiny".into(), model("cosmo"))], Some(&blind), &tokenizer(), &ds, "test",
        egopm::data::WindowSpec::default(), None, |_, _| {}).unwrap();
    let row = |i: usize| &ev.rows[i].1;
    let close = |got: f64, key: &str, v: &serde_json::Value| {
        let w = v[key].as_f64().unwrap();
        assert!((got - w).abs() < 1e-4, "{key}: rust {got} vs python {w}");
    };
    assert_eq!(row(3).windows, want["model"]["windows"].as_u64().unwrap());
    for (i, name) in [(0, "copy_last"), (1, "constant_velocity"), (2, "blind")] {
        let m = row(i).mean_iou();
        close(m[0], &format!("{name}_iou_t2"), &want);
        close(m[1], &format!("{name}_iou_t3"), &want);
    }
    let m = row(3).mean_iou();
    close(m[0], "hand_iou_t2", &want["model"]);
    close(m[1], "hand_iou_t3", &want["model"]);
    let n = row(3).windows as f64;
    close(row(3).narr_exact.unwrap()[0] / n, "narr_exact_t2", &want["model"]);
    close(row(3).narr_tok.unwrap()[1] / n, "narr_tok_t3", &want["model"]);
    // a seeded subset evaluates the same windows for every method
    let small = egopm::eval::stage1_eval(&[("tiny".into(), model("cosmo"))], None, &tokenizer(), &ds, "test",
        egopm::data::WindowSpec::default(), Some(40), |_, _| {}).unwrap();
    assert!(small.rows.iter().all(|r| r.1.windows == 40), "{small}");
}

#[test]
fn baseline_geometry_by_hand() {
    use egopm::eval::constant_velocity;
    use egopm::geometry::{box_giou, box_iou};
    let a = [0.0, 0.0, 0.2, 0.2];
    let b = [0.1, 0.1, 0.3, 0.3];
    assert!((box_iou(&a, &b) - 0.01 / 0.07).abs() < 1e-6);
    // hull 0.09, union 0.07: giou = 1/7 - 0.02/0.09
    assert!((box_giou(&a, &b) - (0.01 / 0.07 - 0.02 / 0.09)).abs() < 1e-5);
    assert!((box_iou(&a, &a) - 1.0).abs() < 1e-6 && (box_giou(&a, &a) - 1.0).abs() < 1e-5);
    // constant velocity moves the centre on and keeps the size change
    let cv = constant_velocity(&a, &b, 1.0);
    assert!(cv.iter().zip([0.2, 0.2, 0.4, 0.4]).all(|(x, y)| (x - y).abs() < 1e-6), "{cv:?}");
    // a shrinking box never inverts
    let big = [0.0, 0.0, 0.6, 0.6];
    let small = [0.25, 0.25, 0.35, 0.35];
    let cv = constant_velocity(&big, &small, 2.0);
    assert!(cv[0] <= cv[2] && cv[1] <= cv[3], "{cv:?}");
}

#[test]
fn shipped_weights_load_and_predict_the_examples() {
    let bytes = std::fs::read(root().join("../assets/stage1.safetensors")).expect("assets/stage1.safetensors is shipped");
    let m = StageOne::from_bytes(&bytes, "assets/stage1.safetensors").unwrap();
    let tok = tokenizer();
    let ex: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root().join("../assets/examples/examples.json")).unwrap()).unwrap();
    let mut ious = Vec::new();
    // the shipped Stage I is Meta-World's: the ego-hand examples are another domain's (scored when a joint model ships)
    let mw = ex["examples"].as_array().unwrap().iter().filter(|e| e["domain"].as_str().unwrap_or("metaworld") == "metaworld");
    for e in mw {
        let frame = |k: usize| {
            let p = root().join("../assets/examples").join(e["frames"][k].as_str().unwrap());
            egopm::io::frames::decode_frame(&std::fs::read(p).unwrap(), "f", 64).unwrap().rgb
        };
        let (f0, f1) = (frame(0), frame(1));
        let bx = |v: &serde_json::Value| {
            let v: Vec<f32> = v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
            [v[0], v[1], v[2], v[3]]
        };
        let boxes = [vec![bx(&e["boxes"][0])], vec![bx(&e["boxes"][1])]];
        let p = predict(&m, &tok, [&f0, &f1], Some(boxes), e["prompt"].as_str().unwrap(), Sampling::Greedy).unwrap();
        assert_eq!(p.states.len(), 2);
        for k in 0..2 {
            ious.push(egopm::geometry::box_iou(&p.states[k].boxes[0], &bx(&e["truth"]["boxes"][k])));
            assert!(!p.states[k].narration.is_empty());
        }
    }
    assert!(ious.len() >= 20, "the examples hold {} Meta-World states, not the ten examples' 20", ious.len());
    let mean = ious.iter().sum::<f32>() / ious.len() as f32;
    assert!(mean > 0.3, "the shipped model's mean IoU on the examples is {mean}");
}

#[test]
fn bad_api_input_is_an_error_not_a_panic() {
    let (m, tok) = (model("cosmo"), tokenizer());
    let s = m.cfg.clip.image_size;
    let frame = vec![128u8; s * s * 3];
    let ok = [Vec::from([[0.4f32, 0.4, 0.5, 0.5]]), Vec::from([[0.41f32, 0.4, 0.51, 0.5]])];
    let p = |boxes: Option<[Vec<[f32; 4]>; 2]>, prompt: &str, f: &[u8]| predict(&m, &tok, [f, &frame], boxes, prompt, Sampling::Greedy);
    assert!(p(Some(ok.clone()), "push the puck", &frame).is_ok());
    let msg = |r: egopm::Result<_>| r.err().map(|e: egopm::Error| e.to_string()).unwrap_or_default();
    assert!(msg(p(Some(ok.clone()), "   ", &frame)).contains("prompt is empty"));
    assert!(msg(p(Some(ok.clone()), "x", &frame[..10])).contains("bytes"));
    let nan = [Vec::from([[f32::NAN, 0.4, 0.5, 0.5]]), ok[1].clone()];
    assert!(msg(p(Some(nan), "x", &frame)).contains("normalized"));
    let out_of_range = [Vec::from([[0.4f32, 0.4, 1.5, 0.5]]), ok[1].clone()];
    assert!(msg(p(Some(out_of_range), "x", &frame)).contains("normalized"));
    let inverted = [Vec::from([[0.6f32, 0.4, 0.5, 0.5]]), ok[1].clone()];
    assert!(msg(p(Some(inverted), "x", &frame)).contains("x0 > x1"));
    let three = [vec![[0.1f32, 0.1, 0.2, 0.2]; 3], ok[1].clone()];
    assert!(msg(p(Some(three), "x", &frame)).contains("at most"));
    // an over-long prompt is cut and says so
    let long = "push the puck to the goal ".repeat(40);
    let r = p(Some(ok.clone()), &long, &frame).unwrap();
    assert!(r.prompt_truncated);
    assert!(!p(Some(ok), "push the puck", &frame).unwrap().prompt_truncated);
    // seeded sampling is reproducible
    let a = predict(&m, &tok, [&frame, &frame], None, "open the drawer", Sampling::Seeded { seed: 7, temperature: 1.0 }).unwrap();
    let b = predict(&m, &tok, [&frame, &frame], None, "open the drawer", Sampling::Seeded { seed: 7, temperature: 1.0 }).unwrap();
    assert_eq!(a.states[0].narration, b.states[0].narration);
    assert_eq!(a.states[1].boxes, b.states[1].boxes);
}

/// Stage I alone through the pipeline, as the CLI and the worker run it.
fn predict(m: &StageOne, tok: &egopm::model::tokenizer::TextTokenizer, frames: [&[u8]; 2], boxes: Option<[Vec<[f32; 4]>; 2]>,
           prompt: &str, sampling: Sampling) -> egopm::Result<egopm::model::stage1::Prediction> {
    let p = egopm::pipeline::Pipeline::new(m.clone(), tok.clone(), None)?;
    let mut req = egopm::pipeline::Request::new(frames, boxes, prompt, 0);
    req.sampling = sampling;
    Ok(p.predict(&req, |_, _, _| Ok(()))?.prediction)
}

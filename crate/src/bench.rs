//! Per-stage timings of a model on one of the shipped examples, the same
//! code natively (`egopm bench`) and in the browser (`scripts/bench.sh`
//! runs both): loads the files from bytes, runs warm-ups, then several
//! predictions through the worker's [`Session`], and reports the median of
//! every stage. `clock` returns milliseconds.
//!
//! "Per predicted frame" is what the speed budget counts: Stage I for the frame,
//! every denoising step and one decode (the frame). Streaming a preview at
//! every step adds a decode per step; that figure is reported beside it.

use serde::Serialize;

use crate::error::{Error, Result};
use crate::web::protocol::{FrameInput, Request, Response};
use crate::web::session::Session;

/// What a benchmark predicts: one of `assets/examples/examples.json`'s
/// windows (its two frames' bytes, prompt and one box a frame).
pub struct Example<'a> {
    pub prev: &'a [u8],
    pub last: &'a [u8],
    pub prompt: &'a str,
    pub boxes: [Vec<[f32; 4]>; 2],
}

/// Medians over the timed runs, in milliseconds.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BenchReport {
    pub runs: usize,
    pub warmup: usize,
    /// Denoising steps a frame.
    pub steps: usize,
    pub load: f64,
    /// Reading the input frames (given as RGBA, as the page sends a drawn
    /// canvas) and encoding them (Φ_V, the last frame's latents), once a
    /// prediction of a new input; the prompt is the same each time, so ψ is
    /// the one the pipeline kept.
    pub input: f64,
    /// Stage I for one predicted frame (the mean of t = 2 and t = 3), with
    /// Stage II's conditions and Φ_V of the drawn t = 2.
    pub stage1: f64,
    /// One denoising step (UNet and scheduler).
    pub step: f64,
    /// One decode of a latent to a frame.
    pub decode: f64,
    /// Stage I + every step + one decode, for one frame.
    pub per_frame: f64,
    /// The same with a preview decoded at every step (what the page shows).
    pub per_frame_streamed: f64,
    /// A whole prediction (input, both frames, previews).
    pub total: f64,
    /// The last prediction drawn again with its t = 2 box moved (a drag's
    /// unit of work in the page: `reimagine`, the encoded input reused).
    pub reimagine: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Times `runs` predictions after `warmup` untimed ones.
pub fn run<C: Fn() -> f64 + Copy>(clock: C, stage1: &[u8], tokenizer: &[u8], stage2: &[u8], example: &Example,
                                  steps: Option<usize>, warmup: usize, runs: usize) -> Result<BenchReport> {
    if runs == 0 {
        return Err(Error::Invalid("--runs must be at least 1".into()));
    }
    let mut s = Session::new(clock);
    let load = match s.load(stage1, tokenizer, Some(stage2)) {
        Response::Load { ms, .. } => ms,
        Response::Error { message, .. } => return Err(Error::Invalid(format!("loading the model: {message}"))),
        r => return Err(Error::Invalid(format!("loading the model: unexpected {r:?}"))),
    };
    let mut rows: Vec<[f64; 5]> = Vec::new();
    let mut steps_run = 0;
    let rgba = |bytes: &[u8], name: &str| -> Result<image::RgbaImage> {
        Ok(image::load_from_memory(bytes).map_err(|e| Error::Invalid(format!("the example's {name} frame: {e}")))?.to_rgba8())
    };
    let (prev, last) = (rgba(example.prev, "previous")?, rgba(example.last, "last")?);
    for id in 0..(warmup + runs) as u32 {
        // every other prediction's last frame one bit apart in one pixel, so that each is a new input (the
        // session reuses the encoding of an input it has just seen)
        let mut last = last.clone();
        last.get_pixel_mut(0, 0).0[0] ^= (id % 2) as u8;
        let frame = |name: &str, f: image::RgbaImage| FrameInput::Rgba { name: name.into(), width: f.width(), height: f.height(),
                                                                          data: f.into_raw().into() };
        let req = Request::Predict {
            id,
            frames: [frame("prev.png", prev.clone()), frame("last.png", last)],
            prompt: example.prompt.into(),
            boxes: Some(example.boxes.clone()),
            steps,
            seed: Some(5),
            guidance: None,
            states: None,
            actions: None,
        };
        let mut out = s.handle(req);
        out.extend(s.run_to_end());
        if let Some(Response::Error { message, .. }) = out.iter().find(|r| matches!(r, Response::Error { .. })) {
            return Err(Error::Invalid(format!("prediction failed: {message}")));
        }
        let n_st = out.iter().filter(|r| matches!(r, Response::Step { .. })).count();
        let Some(Response::Prediction { timings_ms: t, steps: Some(k), .. }) = out.last() else {
            return Err(Error::Invalid("the prediction did not finish with frames (is the second file a Stage II model?)".into()));
        };
        steps_run = *k;
        if (id as usize) < warmup || n_st == 0 {
            continue;
        }
        let n = n_st as f64;
        rows.push([t.input, t.stage1 / 2.0, t.denoise / n, t.decode / n, t.total]);
    }
    // re-imagined: t = 2's box moved left and right by turns, t = 3's as Stage I predicts it
    let of = (warmup + runs - 1) as u32; // the last prediction
    let mut reimagined = Vec::new();
    for k in 0..(warmup + runs) as u32 {
        let dx = if k % 2 == 0 { -0.05 } else { 0.05 };
        let [x0, y0, x1, y1] = example.boxes[1][0];
        let moved = [(x0 + dx).clamp(0.0, 1.0), y0, (x1 + dx).clamp(0.0, 1.0), y1];
        let t = clock();
        let mut out = s.handle(Request::Reimagine { id: of + 1 + k, of, actions: vec![Some(vec![moved])] });
        out.extend(s.run_to_end());
        if let Some(Response::Error { message, .. }) = out.iter().find(|r| matches!(r, Response::Error { .. })) {
            return Err(Error::Invalid(format!("re-imagining failed: {message}")));
        }
        if k as usize >= warmup {
            reimagined.push(clock() - t);
        }
    }
    let col = |i: usize| median(rows.iter().map(|r| r[i]).collect());
    let (stage1, step, decode) = (col(1), col(2), col(3));
    let k = steps_run as f64;
    Ok(BenchReport {
        runs,
        warmup,
        steps: steps_run,
        load,
        input: col(0),
        stage1,
        step,
        decode,
        per_frame: stage1 + k * step + decode,
        per_frame_streamed: stage1 + k * (step + decode),
        total: col(4),
        reimagine: median(reimagined),
    })
}

/// Timings of Stage II's UNet and decoder and of Stage I's narration step
/// on fixed inputs (the peer benchmark's: `tools/peers/export.py` writes
/// them with PyTorch's outputs), medians in milliseconds, with egopm's
/// largest difference from PyTorch.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ModulesReport {
    pub runs: usize,
    pub warmup: usize,
    /// One UNet pass (one denoising step without guidance).
    pub unet: f64,
    /// One decode, laid over the frame before for a composite decoder.
    pub decoder: f64,
    /// One token of narration: the blocks against the key/value cache of the
    /// positions before it, the final LayerNorm and the LM head's logits.
    pub narration: Option<f64>,
    pub unet_max_diff: f32,
    pub decoder_max_diff: f32,
    pub narration_max_diff: Option<f32>,
}

/// Times `runs` UNet passes and decodes of a Stage II model, and with a
/// Stage I model narration steps, on the inputs of `inputs` (a safetensors
/// file: `unet.z_t`, `unet.t`, `unet.cond`, `unet.z_last`, optional
/// `unet.maps`, `unet.out`, `decoder.z`, `decoder.last`, `decoder.z_last`,
/// `decoder.out`, and for Stage I `narration.x` (width), `narration.past_k`
/// and `narration.past_v` (blocks, positions, width), `narration.out` (the
/// logits)) after `warmup` untimed ones, interleaved.
pub fn modules<C: Fn() -> f64>(clock: C, stage2: &[u8], stage1: Option<&[u8]>, inputs: &[u8], warmup: usize, runs: usize)
                               -> Result<ModulesReport> {
    use candle_core::{Device, Tensor};
    if runs == 0 {
        return Err(Error::Invalid("--runs must be at least 1".into()));
    }
    let s2 = crate::model::stage2::StageTwo::from_bytes(stage2, "stage2")?;
    let t = candle_core::safetensors::load_buffer(inputs, &Device::Cpu)
        .map_err(|e| Error::Invalid(format!("the module inputs: {e}")))?;
    let get = |k: &str| t.get(k).ok_or_else(|| Error::Invalid(format!("the module inputs have no {k}")));
    let (z_t, cond, z_last, maps) = (get("unet.z_t")?, get("unet.cond")?, get("unet.z_last")?, t.get("unet.maps"));
    let ts: Vec<f32> = get("unet.t")?.flatten_all()?.to_vec1()?;
    let (z, last, z_prev) = (get("decoder.z")?, get("decoder.last")?, get("decoder.z_last")?);
    let diff = |a: &Tensor, b: &Tensor| -> Result<f32> {
        if a.dims() != b.dims() {
            return Err(Error::Invalid(format!("egopm's output is {:?}, the reference {:?}", a.dims(), b.dims())));
        }
        Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
    };
    let narr = match stage1 {
        Some(b) => {
            let s1 = crate::model::stage1::StageOne::from_bytes(b, "stage1")?;
            let x: Vec<f32> = get("narration.x")?.flatten_all()?.to_vec1()?;
            let (pk, pv) = (get("narration.past_k")?.to_vec3::<f32>()?, get("narration.past_v")?.to_vec3::<f32>()?);
            let kv: Vec<_> = pk.into_iter().zip(pv).map(|(k, v)| (k.concat(), v.concat())).collect();
            let want: Vec<f32> = get("narration.out")?.flatten_all()?.to_vec1()?;
            Some((s1, x, crate::model::stage1::decoder::TokenCache::from_kv(kv), want))
        }
        None => None,
    };
    let (mut unet, mut decoder, mut step) = (Vec::new(), Vec::new(), Vec::new());
    let (mut du, mut dd, mut dn) = (0f32, 0f32, 0f32);
    for i in 0..warmup + runs {
        let t0 = clock();
        let o = s2.unet.forward(z_t, &ts, cond, Some(z_last), maps)?;
        let t1 = clock();
        let y = s2.vae.decode_over(z, Some((last, z_prev)))?;
        let t2 = clock();
        if let Some((s1, x, cache, want)) = &narr {
            // a fresh copy of the cache each time (a step appends to it), outside the timing
            let mut c = cache.clone();
            let d = s1.token_decoder();
            let t3 = clock();
            let logits = d.logits(&d.feed(x, &mut c)?)?;
            let t4 = clock();
            if i >= warmup {
                step.push(t4 - t3);
            }
            if i == 0 {
                if logits.len() != want.len() {
                    return Err(Error::Invalid(format!("{} logits, the reference has {}", logits.len(), want.len())));
                }
                dn = logits.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            }
        }
        if i == 0 {
            du = diff(&o, get("unet.out")?)?;
            dd = diff(&y, get("decoder.out")?)?;
        }
        if i >= warmup {
            unet.push(t1 - t0);
            decoder.push(t2 - t1);
        }
    }
    Ok(ModulesReport {
        runs,
        warmup,
        unet: median(unet),
        decoder: median(decoder),
        narration: narr.as_ref().map(|_| median(step.clone())),
        unet_max_diff: du,
        decoder_max_diff: dd,
        narration_max_diff: narr.as_ref().map(|_| dn),
    })
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "medians of {} runs after {} warm-up(s), {} denoising steps a frame, ms:", self.runs, self.warmup, self.steps)?;
        writeln!(f, "  load {:.1}  input {:.1}  Stage I/frame {:.1}  step {:.1}  decode {:.1}", self.load, self.input,
                 self.stage1, self.step, self.decode)?;
        write!(f, "  per predicted frame {:.1} (streaming every step's preview: {:.1}); whole prediction {:.1}; re-imagined {:.1}",
               self.per_frame, self.per_frame_streamed, self.total, self.reimagine)
    }
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(vec![]).is_nan());
    }
}

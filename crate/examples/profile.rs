//! Where one predicted frame's time goes, finer than `egopm bench`'s
//! stages: Φ_V of one frame, Stage I's step (the prefix pass and the
//! narration a token at a time), ψ, the conditioner, one UNet step and one
//! decode, each the median of 25 runs after 5 warm-ups, on the push example.
//!
//! ```sh
//! RAYON_NUM_THREADS=1 cargo run --release --example profile -- STAGE1 STAGE2
//! ```

use std::time::Instant;

use candle_core::{Device, IndexOp, Tensor};
use egopm::model::stage1::{Sampling, StageOne, StateInput};
use egopm::model::stage2::StageTwo;
use egopm::{Error, Result};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn timed<T>(into: &mut Vec<f64>, f: impl FnOnce() -> Result<T>) -> Result<T> {
    let c = Instant::now();
    let out = f()?;
    into.push(c.elapsed().as_secs_f64() * 1e3);
    Ok(out)
}

fn read(p: &str) -> Result<Vec<u8>> {
    std::fs::read(p).map_err(|e| Error::Invalid(format!("{p}: {e}")))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, f1, f2] = args.as_slice() else {
        return Err(Error::Invalid("usage: profile STAGE1 STAGE2".into()));
    };
    let s1 = StageOne::from_bytes(&read(f1)?, f1)?;
    let s2 = StageTwo::from_bytes(&read(f2)?, f2)?;
    let tok = egopm::model::tokenizer::TextTokenizer::from_bytes(&read("assets/tokenizer.json")?)?;
    let frame = |p: &str| -> Result<Vec<u8>> {
        Ok(image::load_from_memory(&read(p)?).map_err(|e| Error::Invalid(format!("{p}: {e}")))?.to_rgb8().into_raw())
    };
    let (v0, v1) = (frame("assets/examples/push-t0.png")?, frame("assets/examples/push-t1.png")?);
    let size = s1.cfg.clip.image_size;
    let images = egopm::model::clip::frames_to_tensor(&[&v0, &v1], size)?;
    let prompt = "push the puck to the goal";
    let enc = tok.encode_prompt(prompt, s1.cfg.max_prompt_tokens)?;
    let text_ids = egopm::pipeline::text_ids(&s2, &tok, prompt)?;
    let names = ["Φ_V, one frame", "Stage I step", "  its prefix pass", "ψ", "conditioner", "UNet step", "decode"];
    let mut t = vec![Vec::new(); names.len()];
    let mut narration = 0;
    for run in 0..30 {
        let feats = s1.features(&images)?;
        timed(&mut t[0], || s1.features(&images.narrow(0, 1, 1)?))?;
        let states: Vec<StateInput> =
            (0..2).map(|s| Ok(StateInput { features: Some(feats.i(s)?), action: None, digits: None })).collect::<Result<_>>()?;
        let out = timed(&mut t[1], || s1.step(&states, &enc.ids, Sampling::Greedy))?;
        timed(&mut t[2], || s1.forward_full(&states, &enc.ids, &[]))?;
        let psi = timed(&mut t[3], || Ok(s2.text.forward(&text_ids)?.squeeze(0)?))?;
        let mut ta: Vec<f32> = out.text_embedding.iter().flatten().copied().collect();
        ta.extend(&out.action_embedding);
        let ta = Tensor::from_vec(ta, (out.text_embedding.len() + 1, s1.cfg.width), &Device::Cpu)?;
        let slots = Tensor::stack(&[s1.slot_embedding(None)?, s1.slot_embedding(None)?, s1.slot_embedding(Some(&out.action))?], 0)?;
        let vis = Tensor::stack(&[feats.i(0)?, feats.i(1)?], 0)?;
        let cond = timed(&mut t[4], || s2.cond.forward(&vis, &psi, &ta, &slots))?;
        let z = s2.vae.encode(&images.narrow(0, 1, 1)?)?;
        let maps = s2.box_maps(None, &out.action)?;
        timed(&mut t[5], || Ok(s2.unet.forward(&z, &[999.0], &cond, Some(&z), maps.as_ref())?))?;
        let last = images.narrow(0, 1, 1)?; // what a composite decoder draws over
        timed(&mut t[6], || s2.vae.decode_over(&z, Some((&last, &z))))?;
        if run < 5 {
            t.iter_mut().for_each(|v| v.clear());
        }
        narration = out.narration_ids.len();
    }
    println!("{f1} + {f2}, {} thread(s), {narration} narration tokens, medians of 25 (ms):", candle_core::utils::get_num_threads());
    for (n, v) in names.iter().zip(t) {
        println!("{n:>18}: {:6.2}", median(v));
    }
    Ok(())
}

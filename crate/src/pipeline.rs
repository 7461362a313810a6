//! The whole Ego-PM prediction, Algorithm 1 at inference: Stage I predicts
//! the action and narration of t = 2, Stage II draws frame t = 2, Stage I
//! predicts t = 3 from (t = 1, t̂ = 2) with the drawn frame, Stage II draws
//! t = 3. Mirror: `train/pipeline.py` (whose doc comment lists Stage II's
//! inputs). The loop lives here, not in the networks; `on_step` sees every
//! denoising step's predicted clean latent, decoded, so a viewer can stream it.

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::stage1::{Action, ActionMode, StageOne, StateInput, StepOutput};
use crate::stage2::StageTwo;

/// One denoising step, as the callback sees it.
pub struct FrameStep<'a> {
    /// 0 for t = 2, 1 for t = 3.
    pub frame: usize,
    /// Step index and diffusion timestep.
    pub index: usize,
    pub timestep: usize,
    /// The predicted clean frame at this step, decoded: (1, 3, S, S) in [0, 1].
    pub preview: &'a Tensor,
}

/// Stage I's outputs and Stage II's frames for t = 2 and t = 3.
pub struct FrameRollout {
    pub steps: [StepOutput; 2],
    /// (2, 3, S, S) in [0, 1].
    pub frames: Tensor,
}

/// Predicts t = 2 and t = 3 with both stages.
///
/// `images`: (2, 3, S, S) in [0, 1], oldest first; `actions`: the two input
/// frames' actions or `None`; `first_masked`: t = 0 is the `[MASK]` state;
/// `text_ids`: ψ's ids of the prompt (1, L); `noise`: (2, C, s, s), the
/// starting noise of each frame.
#[allow(clippy::too_many_arguments)]
pub fn rollout_frames(
    s1: &StageOne,
    s2: &StageTwo,
    images: &Tensor,
    actions: Option<[Action; 2]>,
    first_masked: bool,
    prompt_ids: &[u32],
    text_ids: &Tensor,
    noise: &Tensor,
    steps: usize,
    strength: f64,
    mut on_step: impl FnMut(FrameStep) -> Result<()>,
) -> Result<FrameRollout> {
    let c = &s1.cfg;
    if c.states != 2 || c.action_mode != ActionMode::Embedding {
        return Err(Error::Invalid("frame prediction needs the CoSMo Stage I with action embeddings".into()));
    }
    let feats = s1.features(images)?; // (2, K, Cv)
    let psi = s2.text.forward(text_ids)?.squeeze(0)?;
    let vecs: [Option<[f32; crate::stage1::ACTION_DIM]>; 2] = match &actions {
        Some(a) => {
            a[0].validate()?;
            a[1].validate()?;
            [(!first_masked).then(|| a[0].vector(c)), Some(a[1].vector(c))]
        }
        None => [None, None],
    };
    let mut state_feats = [(!first_masked).then(|| feats.get(0)).transpose()?, Some(feats.get(1)?)];
    let mut acts = vecs;
    let mut last = images.narrow(0, 1, 1)?;
    let mut outs = Vec::new();
    let mut frames = Vec::new();
    for f in 0..2 {
        let states: Vec<StateInput> = (0..2)
            .map(|s| StateInput { features: state_feats[s].clone(), action: acts[s], digits: None })
            .collect();
        let out = s1.step(&states, prompt_ids, crate::stage1::Sampling::Greedy)?;
        let mut slots = Vec::new();
        for a in &acts {
            slots.push(s1.slot_embedding(a.as_ref())?);
        }
        slots.push(s1.slot_embedding(Some(&out.action))?);
        let mut ta: Vec<f32> = out.text_embedding.iter().flatten().copied().collect();
        ta.extend(&out.action_embedding);
        let ta = Tensor::from_vec(ta, (out.text_embedding.len() + 1, c.width), &Device::Cpu)?;
        let zeros = feats.get(1)?.zeros_like()?;
        let vis = Tensor::stack(&[state_feats[0].clone().unwrap_or(zeros.clone()), state_feats[1].clone().unwrap_or(zeros)], 0)?;
        let cond = s2.cond.forward(&vis, &psi, &ta, &Tensor::stack(&slots, 0)?)?;
        let z_last = s2.vae.encode(&last)?;
        let z = s2.sample(&z_last, &cond, &noise.narrow(0, f, 1)?, steps, strength, |i, t, x0| {
            let preview = s2.vae.decode(x0)?;
            on_step(FrameStep { frame: f, index: i, timestep: t, preview: &preview })
        })?;
        let frame = s2.vae.decode(&z)?;
        let f2 = s1.features(&frame)?.get(0)?;
        state_feats = [state_feats[1].take(), Some(f2)];
        acts = [acts[1], Some(out.action)];
        last = frame.clone();
        frames.push(frame);
        outs.push(out);
    }
    let steps: [StepOutput; 2] = outs.try_into().map_err(|_| Error::Invalid("two steps expected".into()))?;
    Ok(FrameRollout { steps, frames: Tensor::cat(&frames, 0)? })
}

//! What the evaluations share: the windows they read and a two-stage run on one.


use crate::model::clip::frames_to_tensor;
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::model::tokenizer::TextTokenizer;

/// A window's key: (shard, episode, frame of t = 1).
pub(super) type WindowKey = (usize, usize, usize);

/// The shards of `split` and the windows to evaluate: every window, or a
/// seeded sample of `max_windows` of them.
pub(super) fn chosen_windows(ds: &Dataset, split: &str, spec: crate::data::WindowSpec, max_windows: Option<usize>)
                  -> Result<(Vec<usize>, std::collections::BTreeSet<WindowKey>)> {
    let m = &ds.manifest;
    let shards: Vec<usize> = m.shards_of(split).map(|(i, _)| i).collect();
    if shards.is_empty() {
        return Err(Error::Invalid(format!("no shards in split {split:?}")));
    }
    let mut all = Vec::new();
    for &i in &shards {
        all.extend(spec.windows_of(&ds.shard_episodes(i)?, i, m.episode.frame_skip)?);
    }
    let chosen = match max_windows {
        Some(n) if n < all.len() => crate::data::window::sample(&all, n, 0),
        _ => all,
    }
    .iter()
    .map(|w| (w.shard, w.episode, w.frames[1].unwrap_or(0)))
    .collect();
    Ok((shards, chosen))
}

/// A two-stage run on one dataset window: the frames of t = 0 (`None`: the
/// `[MASK]` state) and t = 1 with their first boxes, the episode's
/// instruction, and starting noise from `seed`; frames at Stage II's size.
#[allow(clippy::too_many_arguments)]
pub(super) fn window_run(s1: &crate::model::stage1::StageOne, s2: &crate::model::stage2::StageTwo, tok: &TextTokenizer, instruction: &str,
              prev: Option<(&[u8], [f32; 4])>, last: (&[u8], [f32; 4]), steps: usize, seed: u64, previews: bool)
              -> Result<crate::pipeline::Run> {
    use crate::diffusion::gaussian_noise;
    use crate::model::stage1::Action;
    use crate::pipeline::{text_ids, Denoising, Frames, Run, RunSpec};
    let images = frames_to_tensor(&[prev.map(|p| p.0).unwrap_or(last.0), last.0], s2.cfg.vae.image_size)?;
    let b0 = prev.map(|p| p.1).unwrap_or(last.1);
    let actions = [Action { boxes: vec![b0], robot_state: None }, Action { boxes: vec![last.1], robot_state: None }];
    let mut prompt = tok.encode(instruction)?;
    prompt.truncate(s1.cfg.max_prompt_tokens);
    let ls = s2.cfg.vae.latent_size();
    let stage2 = Denoising {
        text_ids: text_ids(s2, tok, instruction)?,
        psi: None,
        noise: gaussian_noise(seed, (2, s2.cfg.vae.latent_channels, ls, ls))?,
        steps,
        strength: s2.cfg.strength,
        previews,
        guidance: [s2.cfg.guidance_action, s2.cfg.guidance_text],
    };
    let spec = RunSpec { frames: Frames::Images(images), actions: Some(actions), first_masked: prev.is_none(), prompt_ids: prompt,
                         stage2: Some(stage2), sampling: crate::model::stage1::Sampling::Greedy, states: 2 };
    Run::new(s1, Some(s2), spec)
}

/// Windows of a split, one in every `stride`, with all four frames and boxes.
pub(super) fn full_windows(ds: &Dataset, split: &str, spec: crate::data::WindowSpec, n: usize) -> Result<Vec<(usize, crate::data::window::Window)>> {
    let m = &ds.manifest;
    let mut all = Vec::new();
    for (i, _) in m.shards_of(split) {
        all.extend(spec.windows_of(&ds.shard_episodes(i)?, i, m.episode.frame_skip)?.into_iter().map(|w| (i, w)));
    }
    let keep: std::collections::BTreeSet<(usize, usize, usize)> = crate::data::window::sample(&all.iter().map(|x| x.1.clone()).collect::<Vec<_>>(), n, 1)
        .iter()
        .map(|w| (w.shard, w.episode, w.frames[1].unwrap_or(0)))
        .collect();
    Ok(all.into_iter().filter(|(_, w)| w.frames.iter().all(|f| f.is_some()) && keep.contains(&(w.shard, w.episode, w.frames[1].unwrap_or(0)))).collect())
}

/// A window's first hand boxes: t = 0 (`None` where it is `[MASK]`ed or
/// has no box) and t = 1, 2, 3; `None` when one of those three has none.
/// Boxes as stored may overshoot [0, 1] by rounding (the loader allows 1e-4):
/// they are clamped.
pub(super) fn window_boxes(shard: &crate::data::shard::Shard, w: &crate::data::window::Window) -> Option<(Option<[f32; 4]>, [f32; 4], [f32; 4], [f32; 4])> {
    let [f0, f1, f2, f3] = w.frames;
    let first = |f: usize| shard.frame_boxes(f).first().map(|b| b.map(|v| v.clamp(0.0, 1.0)));
    Some((f0.and_then(first), first(f1?)?, first(f2?)?, first(f3?)?))
}

//! The steering test (moved boxes, the drawn gripper located) and Stage II's
//! contact sheet.

use std::fmt;

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::model::tokenizer::TextTokenizer;
use super::windows::*;

/// The gripper's centre in `frame`, found by matching the gripper's look in
/// `reference` (the pixels inside `ref_box`) within `radius` (normalized) of
/// the box centre: the position of least squared difference. -> normalized
/// (x, y) of the matched box's centre.
pub fn locate(frame: &[u8], reference: &[u8], ref_box: &[f32; 4], size: usize, radius: f32) -> (f32, f32) {
    let s = size as f32;
    let (x0, y0) = ((ref_box[0] * s).floor() as i64, (ref_box[1] * s).floor() as i64);
    let (x1, y1) = ((ref_box[2] * s).ceil().min(s) as i64, (ref_box[3] * s).ceil().min(s) as i64);
    let (w, h) = ((x1 - x0).max(1), (y1 - y0).max(1));
    let r = (radius * s).round() as i64;
    let px = |img: &[u8], x: i64, y: i64, c: usize| img[((y as usize) * size + x as usize) * 3 + c] as f32;
    let mut best = (f32::INFINITY, x0, y0);
    for oy in (y0 - r).max(0)..=(y0 + r).min(size as i64 - h) {
        for ox in (x0 - r).max(0)..=(x0 + r).min(size as i64 - w) {
            let mut d = 0.0;
            for y in 0..h {
                for x in 0..w {
                    if y0 + y < 0 || x0 + x < 0 || y0 + y >= size as i64 || x0 + x >= size as i64 {
                        continue;
                    }
                    for c in 0..3 {
                        let e = px(frame, ox + x, oy + y, c) - px(reference, x0 + x, y0 + y, c);
                        d += e * e;
                    }
                }
            }
            if d < best.0 {
                best = (d, ox, oy);
            }
        }
    }
    (((best.1 as f32) + w as f32 / 2.0) / s, ((best.2 as f32) + h as f32 / 2.0) / s)
}

/// The steering test: per shift, the mean displacement of the drawn
/// gripper at t = 2 from where the unshifted run drew it, and the share of
/// windows where it moved at least half the commanded shift that way.
#[derive(Debug, Clone)]
pub struct Steering {
    pub windows: usize,
    /// (commanded shift, mean found shift, share followed)
    pub rows: Vec<([f32; 2], [f64; 2], f64)>,
    /// The locator on the true t = 2 frame: mean distance of its answer from
    /// the true box centre (its own error, for scale).
    pub locator_error: f64,
    /// Rows of panels: the last frame, then the drawn t = 2 of each shift
    /// (the commanded box drawn), for the first windows.
    pub sheet: image::RgbImage,
}

impl fmt::Display for Steering {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{} windows; the locator's own error on true frames: {:.3} (normalized)", self.windows, self.locator_error)?;
        writeln!(f, "{:>16} {:>20} {:>9}", "commanded dx,dy", "drawn gripper dx,dy", "followed")?;
        for (s, m, p) in &self.rows {
            writeln!(f, "{:>7.2},{:<8.2} {:>9.3},{:<10.3} {:>8.1}%", s[0], s[1], m[0], m[1], 100.0 * p)?;
        }
        Ok(())
    }
}

/// Runs the steering test on `n` windows (seeded) with `shifts`.
#[allow(clippy::too_many_arguments)]
pub fn steering(
    s1: &crate::model::stage1::StageOne,
    s2: &crate::model::stage2::StageTwo,
    steps: usize,
    tok: &TextTokenizer,
    ds: &Dataset,
    split: &str,
    spec: crate::data::WindowSpec,
    n: usize,
    shifts: &[[f32; 2]],
    sheet_rows: usize,
) -> Result<Steering> {
    use crate::pipeline::tensor_to_rgb;
    let size = s2.cfg.vae.image_size;
    let windows = full_windows(ds, split, spec, n)?;
    let mut sums = vec![([0f64; 2], 0usize); shifts.len()];
    let (mut loc_err, mut used) = (0.0, 0usize);
    let factor = (256 / size as u32).max(1);
    let ps = size as u32 * factor;
    let cols = 1 + shifts.len() as u32;
    let rows = sheet_rows.min(windows.len()) as u32;
    let mut sheet = image::RgbImage::from_pixel(cols * (ps + 4), rows * (ps + 4) + 14, crate::render::draw::BLACK);
    for (k, s) in shifts.iter().enumerate() {
        let x = ((k as u32 + 1) * (ps + 4)) as i64;
        crate::render::draw::draw_text(&mut sheet, x, 2, &format!("shift {:+.2},{:+.2}", s[0], s[1]), 1, crate::render::draw::WHITE);
    }
    crate::render::draw::draw_text(&mut sheet, 0, 2, "t=1 (input)", 1, crate::render::draw::WHITE);
    let mut shard_cache: Option<(usize, crate::data::shard::Shard)> = None;
    for (wi, (si, w)) in windows.iter().enumerate() {
        if shard_cache.as_ref().map(|c| c.0) != Some(*si) {
            shard_cache = Some((*si, ds.load_shard(*si)?));
        }
        let shard = &shard_cache.as_ref().unwrap().1;
        let [Some(f0), Some(f1), Some(f2), Some(_)] = w.frames else { continue };
        let first = |f: usize| shard.frame_boxes(f).first().map(|b| b.map(|v| v.clamp(0.0, 1.0)));
        let (Some(b0), Some(b1), Some(b2)) = (first(f0), first(f1), first(f2)) else { continue };
        let ep = &shard.episodes[w.episode];
        let (prev, last, truth2) = (shard.frame(size as u32, f0)?, shard.frame(size as u32, f1)?, shard.frame(size as u32, f2)?);
        let (gx, gy) = locate(truth2, last, &b1, size, 0.3);
        loc_err += (((gx - (b2[0] + b2[2]) / 2.0).powi(2) + (gy - (b2[1] + b2[3]) / 2.0).powi(2)) as f64).sqrt();
        used += 1;
        let row = wi as u32;
        if row < rows {
            let mut p = crate::render::draw::frame_image(last, size as u32, factor)?;
            crate::render::draw::draw_box(&mut p, &b1, 0, 0, ps, 2, crate::render::draw::WHITE);
            image::imageops::overlay(&mut sheet, &p, 0, (14 + row * (ps + 4)) as i64);
        }
        let mut base = None;
        for (k, shift) in shifts.iter().enumerate() {
            let mut run = window_run(s1, s2, tok, &ep.instruction, Some((prev, b0)), (last, b1), steps, wi as u64, false)?;
            run.steer(*shift);
            // Stage I, t = 2's denoising, its decode: stop once t = 2 is drawn
            while run.frames().is_empty() {
                if run.next(s1, Some(s2))?.is_none() {
                    break;
                }
            }
            let drawn = tensor_to_rgb(&run.frames()[0])?;
            let commanded = crate::model::stage1::first_box(&run.outputs()[0].action);
            let c = locate(&drawn, last, &b1, size, 0.3);
            if k == 0 {
                base = Some(c);
            }
            let b = base.unwrap_or(c);
            let d = [(c.0 - b.0) as f64, (c.1 - b.1) as f64];
            sums[k].0[0] += d[0];
            sums[k].0[1] += d[1];
            let norm = ((shift[0] * shift[0] + shift[1] * shift[1]) as f64).sqrt();
            if norm > 0.0 && (d[0] * shift[0] as f64 + d[1] * shift[1] as f64) / norm >= 0.5 * norm {
                sums[k].1 += 1;
            }
            if row < rows {
                let mut p = crate::render::draw::frame_image(&drawn, size as u32, factor)?;
                crate::render::draw::draw_box(&mut p, &commanded, 0, 0, ps, 2, crate::render::draw::YELLOW);
                image::imageops::overlay(&mut sheet, &p, ((k as u32 + 1) * (ps + 4)) as i64, (14 + row * (ps + 4)) as i64);
            }
        }
    }
    let nw = used.max(1) as f64;
    let rows = shifts.iter().zip(&sums).map(|(s, (d, c))| (*s, [d[0] / nw, d[1] / nw], *c as f64 / nw)).collect();
    Ok(Steering { windows: used, rows, locator_error: loc_err / nw, sheet })
}

/// A contact sheet of Stage II on `n` windows (seeded): the two input frames,
/// the true t = 2 and t = 3 (true boxes white), the drawn t = 2 and t = 3
/// (Stage I's boxes yellow and magenta).
#[allow(clippy::too_many_arguments)]
pub fn stage2_sheet(
    s1: &crate::model::stage1::StageOne,
    s2: &crate::model::stage2::StageTwo,
    steps: usize,
    tok: &TextTokenizer,
    ds: &Dataset,
    split: &str,
    spec: crate::data::WindowSpec,
    n: usize,
) -> Result<image::RgbImage> {
    use crate::render::draw::{draw_box, draw_text, frame_image, BLACK, MAGENTA, WHITE, YELLOW};
    use crate::pipeline::tensor_to_rgb;
    use crate::model::stage1::first_box;
    let size = s2.cfg.vae.image_size;
    let windows = full_windows(ds, split, spec, n)?;
    let factor = (192 / size as u32).max(1); // panels of about 192 px, whatever the frame size
    let ps = size as u32 * factor;
    let heads = ["t=0", "t=1", "true t=2", "true t=3", "drawn t=2", "drawn t=3"];
    let mut sheet = image::RgbImage::from_pixel(6 * (ps + 4) + 170, windows.len() as u32 * (ps + 4) + 14, BLACK);
    for (k, h) in heads.iter().enumerate() {
        draw_text(&mut sheet, (k as u32 * (ps + 4)) as i64, 2, h, 1, WHITE);
    }
    for (wi, (si, w)) in windows.iter().enumerate() {
        let shard = ds.load_shard(*si)?;
        let [Some(f0), Some(f1), Some(f2), Some(f3)] = w.frames else { continue };
        let first = |f: usize| shard.frame_boxes(f).first().map(|b| b.map(|v| v.clamp(0.0, 1.0)));
        let (Some(b0), Some(b1), Some(b2), Some(b3)) = (first(f0), first(f1), first(f2), first(f3)) else { continue };
        let ep = &shard.episodes[w.episode];
        let fr: Vec<&[u8]> = [f0, f1, f2, f3].iter().map(|&f| shard.frame(size as u32, f)).collect::<Result<_>>()?;
        let mut run = window_run(s1, s2, tok, &ep.instruction, Some((fr[0], b0)), (fr[1], b1), steps, wi as u64, false)?;
        run.run_to_end(s1, Some(s2))?;
        let r = run.finish()?;
        let f = r.frames.ok_or_else(|| Error::Invalid("no frames were drawn".into()))?;
        let drawn = [tensor_to_rgb(&f.narrow(0, 0, 1)?)?, tensor_to_rgb(&f.narrow(0, 1, 1)?)?];
        let pred = [first_box(&r.steps[0].action), first_box(&r.steps[1].action)];
        let y = (14 + wi as u32 * (ps + 4)) as i64;
        let panels: [(&[u8], Option<([f32; 4], image::Rgb<u8>)>); 6] = [
            (fr[0], Some((b0, WHITE))), (fr[1], Some((b1, WHITE))), (fr[2], Some((b2, WHITE))), (fr[3], Some((b3, WHITE))),
            (&drawn[0], Some((pred[0], YELLOW))), (&drawn[1], Some((pred[1], MAGENTA))),
        ];
        for (k, (rgb, bx)) in panels.iter().enumerate() {
            let mut p = frame_image(rgb, size as u32, factor)?;
            if let Some((b, c)) = bx {
                draw_box(&mut p, b, 0, 0, ps, 1, *c);
            }
            image::imageops::overlay(&mut sheet, &p, (k as u32 * (ps + 4)) as i64, y);
        }
        draw_text(&mut sheet, (6 * (ps + 4)) as i64, y + 4, &shard.task, 1, WHITE);
    }
    Ok(sheet)
}

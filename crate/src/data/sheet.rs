//! Contact sheets (`egopm data sheet`): episodes or windows drawn with their
//! boxes, phase and narration, so a person can check the labels by eye.

use image::RgbImage;

use crate::data::dataset::Dataset;
use crate::data::shard::Shard;
use crate::data::window::{window_states, Window};
use crate::render::draw::{self, draw_box, draw_line, draw_text, fill_rect, frame_image, wrap, LINE_HEIGHT};
use crate::error::{Error, Result};

/// Tile edge in pixels (frames are scaled up to it, nearest neighbour).
pub const TILE: u32 = 256;
const PAD: u32 = 6;
const TEXT_LINES: u32 = 4;
const CHARS: usize = (TILE / 8) as usize;

fn tile_h() -> u32 {
    TILE + PAD + TEXT_LINES * LINE_HEIGHT + PAD
}

fn best_size(shard: &Shard) -> u32 {
    shard.rgb.keys().copied().max().unwrap_or(64)
}

/// Draws frame `f` of `shard` at (x, y): the frame, its boxes, the box-centre
/// trail of `trail` frames, and under it `label` plus the phase and narration.
fn frame_tile(
    img: &mut RgbImage,
    ds: &Dataset,
    shard: &Shard,
    f: usize,
    trail: &[usize],
    label: &str,
    (x, y): (i64, i64),
) -> Result<()> {
    let size = best_size(shard);
    let frame = frame_image(shard.frame(size, f)?, size, TILE / size)?;
    image::imageops::overlay(img, &frame, x, y);
    let centre = |g: usize| {
        shard
            .frame_boxes(g)
            .first()
            .map(|b| (x as f32 + 0.5 * (b[0] + b[2]) * TILE as f32, y as f32 + 0.5 * (b[1] + b[3]) * TILE as f32))
    };
    let pts: Vec<(f32, f32)> = trail.iter().chain(std::iter::once(&f)).filter_map(|&g| centre(g)).collect();
    for w in pts.windows(2) {
        draw_line(img, w[0], w[1], 2, draw::CYAN);
    }
    for b in shard.frame_boxes(f) {
        draw_box(img, b, x, y, TILE, 2, draw::YELLOW);
    }
    let (e, j) = shard.locate(f).ok_or_else(|| Error::Invalid(format!("frame {f} out of range")))?;
    let phase = ds.manifest.phases.get(shard.phase[f] as usize).map(String::as_str).unwrap_or("?");
    let mut lines = vec![format!("{label} {phase}")];
    lines.extend(wrap(&shard.episodes[e].narrations[j], CHARS));
    text_block(img, x, y + (TILE + PAD) as i64, &lines);
    Ok(())
}

fn text_block(img: &mut RgbImage, x: i64, y: i64, lines: &[String]) {
    for (k, l) in lines.iter().take(TEXT_LINES as usize).enumerate() {
        let c = if k == 0 { draw::YELLOW } else { draw::WHITE };
        draw_text(img, x, y + (k as u32 * LINE_HEIGHT) as i64, l, 1, c);
    }
}

fn header(img: &mut RgbImage, y: i64, lines: &[String]) {
    for (k, l) in lines.iter().enumerate() {
        draw_text(img, PAD as i64, y + (k as u32 * LINE_HEIGHT) as i64, l, 1, draw::WHITE);
    }
}

/// A sheet of one whole episode, `cols` frames a row.
pub fn episode_sheet(ds: &Dataset, shard: &Shard, episode: usize, cols: u32) -> Result<RgbImage> {
    let ep = shard
        .episodes
        .get(episode)
        .ok_or_else(|| Error::Invalid(format!("{}: no episode {episode}", shard.name)))?;
    let cols = cols.clamp(1, 16);
    let n = ep.n_frames as u32;
    let rows = n.div_ceil(cols);
    let head = 3 * LINE_HEIGHT + PAD;
    let w = cols * (TILE + PAD) + PAD;
    let h = head + rows * tile_h() + PAD;
    let mut img = RgbImage::from_pixel(w, h, image::Rgb([24, 24, 28]));
    header(
        &mut img,
        PAD as i64,
        &[
            format!("{}  ({} frames, {} env steps, success: {})", ep.id, ep.n_frames, ep.env_steps, ep.success),
            format!("prompt: \"{}\"", ep.instruction),
            "yellow: gripper box   cyan: box-centre trail".into(),
        ],
    );
    for k in 0..n {
        let f = ep.frame_start + k as usize;
        let (x, y) = ((PAD + (k % cols) * (TILE + PAD)) as i64, (head + (k / cols) * tile_h()) as i64);
        let trail: Vec<usize> = (ep.frame_start..f).collect();
        let label = format!("#{k} step {}", shard.env_step[f]);
        frame_tile(&mut img, ds, shard, f, &trail, &label, (x, y))?;
    }
    Ok(img)
}

/// A sheet of windows, one row each: t = 0 ([MASK] or a frame), t = 1, 2, 3.
/// `shards[w.shard]` must hold each window's shard.
pub fn window_sheet(ds: &Dataset, shards: &[(usize, Shard)], windows: &[Window]) -> Result<RgbImage> {
    let head = 2 * LINE_HEIGHT + PAD;
    let row_h = LINE_HEIGHT + tile_h();
    let w = 4 * (TILE + PAD) + PAD;
    let h = head + windows.len().max(1) as u32 * row_h + PAD;
    let mut img = RgbImage::from_pixel(w, h, image::Rgb([24, 24, 28]));
    header(
        &mut img,
        PAD as i64,
        &[
            format!("{} windows: states t=0..3, {} env steps apart", windows.len(), ds_stride(windows, shards)),
            "t=0 is [MASK] where the window starts the episode; yellow: box, cyan: trail".into(),
        ],
    );
    for (r, win) in windows.iter().enumerate() {
        let shard = &shards
            .iter()
            .find(|(i, _)| *i == win.shard)
            .ok_or_else(|| Error::Invalid(format!("window names shard {}, which was not loaded", win.shard)))?
            .1;
        let ep = &shard.episodes[win.episode];
        let y = (head + r as u32 * row_h) as i64;
        draw_text(&mut img, PAD as i64, y, &format!("{}  \"{}\"", ep.id, ep.instruction), 1, draw::WHITE);
        let states = window_states(shard, win, best_size(shard))?;
        for (t, (f, st)) in win.frames.iter().zip(states.iter()).enumerate() {
            let x = (PAD + t as u32 * (TILE + PAD)) as i64;
            let ty = y + LINE_HEIGHT as i64;
            match f {
                None => {
                    fill_rect(&mut img, x, ty, x + TILE as i64, ty + TILE as i64, image::Rgb([0, 0, 0]));
                    draw_text(&mut img, x + 72, ty + 120, "[MASK]", 3, draw::GRAY);
                    debug_assert!(st.masked);
                    text_block(&mut img, x, ty + (TILE + PAD) as i64, &[format!("t={t} [MASK]"), "zero state".into()]);
                }
                Some(f) => {
                    let trail: Vec<usize> = win.frames[..t].iter().flatten().copied().collect();
                    let label = format!("t={t} step {}", shard.env_step[*f]);
                    frame_tile(&mut img, ds, shard, *f, &trail, &label, (x, ty))?;
                }
            }
        }
    }
    Ok(img)
}

fn ds_stride(windows: &[Window], shards: &[(usize, Shard)]) -> String {
    let Some(w) = windows.first() else { return "?".into() };
    let Some((_, s)) = shards.iter().find(|(i, _)| *i == w.shard) else { return "?".into() };
    match (w.frames[1], w.frames[2]) {
        (Some(a), Some(b)) => (s.env_step[b] as i64 - s.env_step[a] as i64).to_string(),
        _ => "?".into(),
    }
}

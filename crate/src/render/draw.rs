//! CPU drawing on RGB images: frames, boxes, trajectories and 8x8 text.
//!
//! Used for contact sheets and the CLI's overlay images; everything clips to
//! the image, so no coordinate can panic.

use font8x8::{UnicodeFonts, BASIC_FONTS};
use image::{Rgb, RgbImage};

use crate::geometry::BBox;
use crate::error::{Error, Result};
use crate::render::scene::{Image, Overlay};

/// The viewer's palette ([`crate::render::scene`]) as RGB.
const fn rgb(c: crate::render::scene::Rgba) -> Rgb<u8> {
    Rgb([c[0], c[1], c[2]])
}

pub const WHITE: Rgb<u8> = rgb(crate::render::scene::WHITE);
pub const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
pub const YELLOW: Rgb<u8> = rgb(crate::render::scene::YELLOW);
pub const CYAN: Rgb<u8> = rgb(crate::render::scene::CYAN);
pub const MAGENTA: Rgb<u8> = rgb(crate::render::scene::MAGENTA);
pub const GRAY: Rgb<u8> = rgb(crate::render::scene::GRAY);
pub use crate::render::scene::LINE_HEIGHT;

/// A (size, size, 3) u8 frame as an image, scaled up `factor` times (nearest).
pub fn frame_image(rgb: &[u8], size: u32, factor: u32) -> Result<RgbImage> {
    if rgb.len() != (size * size * 3) as usize || factor == 0 {
        return Err(Error::Invalid(format!(
            "frame has {} bytes, expected {size}x{size}x3 = {}",
            rgb.len(),
            size * size * 3
        )));
    }
    let s = size * factor;
    Ok(RgbImage::from_fn(s, s, |x, y| {
        let i = (((y / factor) * size + x / factor) * 3) as usize;
        Rgb([rgb[i], rgb[i + 1], rgb[i + 2]])
    }))
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Fills the rectangle `[x0, x1) x [y0, y1)` (pixels, clipped).
pub fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

/// Draws a normalized xyxy box on the image region `(ox, oy, size)` with a
/// `thickness`-pixel outline.
pub fn draw_box(img: &mut RgbImage, b: &BBox, ox: i64, oy: i64, size: u32, thickness: i64, c: Rgb<u8>) {
    let s = size as f32;
    let px = |v: f32| (v.clamp(0.0, 1.0) * s).round() as i64;
    let (x0, y0, x1, y1) = (ox + px(b[0]), oy + px(b[1]), ox + px(b[2]), oy + px(b[3]));
    let t = thickness.max(1);
    fill_rect(img, x0, y0, x1 + t, y0 + t, c);
    fill_rect(img, x0, y1, x1 + t, y1 + t, c);
    fill_rect(img, x0, y0, x0 + t, y1 + t, c);
    fill_rect(img, x1, y0, x1 + t, y1 + t, c);
}

/// Draws a line between two pixel points, `thickness` pixels wide.
pub fn draw_line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), thickness: i64, c: Rgb<u8>) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    let r = thickness.max(1) / 2;
    for i in 0..=n {
        let t = i as f32 / n as f32;
        let (x, y) = ((a.0 + (b.0 - a.0) * t).round() as i64, (a.1 + (b.1 - a.1) * t).round() as i64);
        fill_rect(img, x - r, y - r, x - r + thickness.max(1), y - r + thickness.max(1), c);
    }
}

/// Draws `text` with the 8x8 font, top-left at (x, y), each glyph pixel a
/// `scale` x `scale` block. Characters the font lacks are drawn as `?`.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, c: Rgb<u8>) {
    let s = scale.max(1) as i64;
    for (k, ch) in text.chars().enumerate() {
        let glyph = BASIC_FONTS.get(ch).or_else(|| BASIC_FONTS.get('?')).unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits & (1 << col) != 0 {
                    let (gx, gy) = (x + (k as i64 * 8 + col) * s, y + row as i64 * s);
                    for dy in 0..s {
                        for dx in 0..s {
                            put(img, gx + dx, gy + dy, c);
                        }
                    }
                }
            }
        }
    }
}

pub use crate::render::scene::wrap;

/// A rollout's frames as pictures: each state's frame scaled `factor` times
/// with its predicted hand boxes (magenta) and its label (`t=4`, …) in the
/// corner. `frames[k]` is (size, size, 3) RGB; `boxes[k]` its boxes.
pub fn rollout_frames(frames: &[&[u8]], boxes: &[Vec<BBox>], labels: &[String], size: u32, factor: u32) -> Result<Vec<RgbImage>> {
    let mut out = Vec::with_capacity(frames.len());
    for (k, f) in frames.iter().enumerate() {
        let mut img = frame_image(f, size, factor)?;
        for b in boxes.get(k).map(|v| v.as_slice()).unwrap_or(&[]) {
            draw_box(&mut img, b, 0, 0, size * factor, 1, MAGENTA);
        }
        if let Some(l) = labels.get(k) {
            fill_rect(&mut img, 0, 0, 8 * l.chars().count() as i64 + 4, 11, Rgb([0, 0, 0]));
            draw_text(&mut img, 2, 2, l, 1, Rgb([255, 255, 255]));
        }
        out.push(img);
    }
    Ok(out)
}

/// Pictures side by side, `gap` white pixels apart (all of one height).
pub fn strip(images: &[RgbImage], gap: u32) -> RgbImage {
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let w = images.iter().map(|i| i.width()).sum::<u32>() + gap * images.len().saturating_sub(1) as u32;
    let mut out = RgbImage::from_pixel(w.max(1), h.max(1), Rgb([255, 255, 255]));
    let mut x = 0;
    for i in images {
        image::imageops::replace(&mut out, i, x as i64, 0);
        x += i.width() + gap;
    }
    out
}

/// A rollout's files, the same from the CLI (`--rollout`) and the page's
/// export: an animated GIF of every state (t = 1, the last input, then each
/// predicted frame, half a second each, looping) and the same pictures as
/// one PNG strip. `last` is the last input frame and `drawn[k]` the frame of
/// `states[k]` (t = k + 2), each (size, size, 3) RGB.
pub struct RolloutFiles {
    pub gif: Vec<u8>,
    pub strip_png: Vec<u8>,
}

pub fn rollout_files(last: &[u8], drawn: &[&[u8]], states: &[crate::model::stage1::StatePrediction], size: u32) -> Result<RolloutFiles> {
    if drawn.len() != states.len() {
        return Err(crate::Error::Invalid(format!("{} frames for {} states", drawn.len(), states.len())));
    }
    let mut frames: Vec<&[u8]> = vec![last];
    frames.extend_from_slice(drawn);
    let mut boxes = vec![Vec::new()];
    boxes.extend(states.iter().map(|s| s.boxes.clone()));
    let labels: Vec<String> = (0..frames.len()).map(|k| format!("t={}", k + 1)).collect();
    let factor = (192 / size).max(1);
    let pics = rollout_frames(&frames, &boxes, &labels, size, factor)?;
    let strip_png = png_bytes(&strip(&pics, 4))?;
    let mut gif = Vec::new();
    {
        let mut enc = image::codecs::gif::GifEncoder::new(&mut gif);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite)?;
        let delay = image::Delay::from_numer_denom_ms(500, 1);
        for p in &pics {
            let rgba = image::DynamicImage::ImageRgb8(p.clone()).to_rgba8();
            enc.encode_frame(image::Frame::from_parts(rgba, 0, 0, delay))?;
        }
    }
    Ok(RolloutFiles { gif, strip_png })
}

/// Encodes an image as PNG bytes.
pub fn png_bytes(img: &RgbImage) -> Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_outline_lands_on_the_right_pixels_and_clips() {
        let mut img = RgbImage::new(20, 20);
        draw_box(&mut img, &[0.25, 0.5, 0.75, 1.0], 0, 0, 20, 1, WHITE);
        assert_eq!(*img.get_pixel(5, 10), WHITE); // top-left corner
        assert_eq!(*img.get_pixel(15, 15), WHITE); // right edge
        assert_eq!(*img.get_pixel(10, 15), BLACK); // inside stays empty
        assert_eq!(*img.get_pixel(4, 10), BLACK);
        // far outside: clipped, no panic
        draw_box(&mut img, &[-5.0, -5.0, 9.0, 9.0], -100, 300, 20, 3, WHITE);
        draw_line(&mut img, (-50.0, -50.0), (100.0, 100.0), 2, CYAN);
        draw_text(&mut img, 15, 15, "éé??", 2, YELLOW);
    }

    #[test]
    fn text_draws_glyph_pixels() {
        let mut img = RgbImage::new(16, 8);
        draw_text(&mut img, 0, 0, "I", 1, WHITE);
        let lit = img.pixels().filter(|p| **p == WHITE).count();
        assert!(lit > 6 && lit < 40, "{lit}");
    }

    #[test]
    fn frame_image_scales_nearest_and_rejects_bad_sizes() {
        let rgb: Vec<u8> = (0..2 * 2 * 3).map(|i| i as u8 * 10).collect();
        let img = frame_image(&rgb, 2, 3).unwrap();
        assert_eq!(img.dimensions(), (6, 6));
        assert_eq!(img.get_pixel(5, 5).0, [90, 100, 110]);
        assert!(frame_image(&rgb, 3, 1).is_err());
    }
}

/// What `overlay.png` shows, as a [`crate::render::scene::Overlay`]: the last input
/// frame, the predicted frames if any, the boxes, and "t=2: …" narrations.
pub fn overlay(
    last_frame: &[u8],
    predicted_frames: Option<[&[u8]; 2]>,
    size: u32,
    inputs: &[Vec<BBox>; 2],
    predicted: &[Vec<BBox>],
    narrations: &[String],
) -> Result<Overlay> {
    let mut o = Overlay::new(size, predicted_frames.is_some())?;
    o.input = Some(Image::from_rgb(size, size, last_frame)?);
    if let Some(f) = predicted_frames {
        o.frames = [Some(Image::from_rgb(size, size, f[0])?), Some(Image::from_rgb(size, size, f[1])?)];
    }
    o.inputs = inputs.clone();
    o.predicted = predicted.to_vec();
    o.narrations = narrations.iter().enumerate().map(|(k, n)| format!("t={}: {n}", k + 2)).collect();
    Ok(o)
}

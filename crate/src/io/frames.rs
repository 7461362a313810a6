//! Input frames from image files: decoded from bytes (PNG or JPEG), checked,
//! converted to RGB and resized to the model's resolution. Shared by the CLI
//! and the browser bindings.

use std::io::Cursor;

use image::imageops::FilterType;
use image::{DynamicImage, ImageReader};

use crate::error::{Error, Result};

/// Images above this many pixels are refused before their pixels are decoded.
pub const MAX_PIXELS: u64 = 20_000_000;

/// A frame ready for the model: (size, size, 3) RGB bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub rgb: Vec<u8>,
    pub size: u32,
    /// Width and height of the file.
    pub original: (u32, u32),
    /// What was changed on the way (resize, colour conversion), for the user.
    pub notes: Vec<String>,
}

/// Decodes an image file's bytes to a `size` x `size` RGB frame: grayscale
/// is expanded to RGB, translucent pixels are composited on black, and the
/// image is resized to the square with a triangle (bilinear) filter,
/// ignoring its aspect ratio (frames of other aspect ratios are stretched);
/// each of those is noted. A truncated file is refused.
pub fn decode_frame(bytes: &[u8], name: &str, size: u32) -> Result<Frame> {
    if bytes.is_empty() {
        return Err(Error::Invalid(format!("{name}: the file is empty")));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::Invalid(format!("{name}: cannot read: {e}")))?;
    if reader.format().is_none() {
        return Err(Error::Invalid(format!("{name}: not an image this tool reads (PNG or JPEG)")));
    }
    // PNG and JPEG sizes from their headers here, so an oversized image is
    // refused by its megapixels below, on every target, and not by a
    // decoder's allocation limit (which differs between wasm32 and native)
    let (w, h) = match header_size(bytes) {
        Some(wh) => wh,
        None => reader.into_dimensions().map_err(|e| Error::Invalid(format!("{name}: not a readable image ({e})")))?,
    };
    if w as u64 * h as u64 > MAX_PIXELS {
        return Err(Error::Invalid(format!(
            "{name}: {w}x{h} is {:.1} megapixels; images over {} megapixels are refused",
            w as f64 * h as f64 / 1e6,
            MAX_PIXELS / 1_000_000
        )));
    }
    if w == 0 || h == 0 {
        return Err(Error::Invalid(format!("{name}: the image has no pixels")));
    }
    if image::guess_format(bytes).ok() == Some(image::ImageFormat::Jpeg) && !jpeg_complete(bytes) {
        // the JPEG decoder paints a cut-off file's missing rows grey without an error
        return Err(Error::Invalid(format!("{name}: the JPEG is truncated (it has no end-of-image marker); the file is incomplete")));
    }
    let img = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::Invalid(format!("{name}: cannot read: {e}")))?
        .decode()
        .map_err(|e| Error::Invalid(format!("{name}: corrupt or unsupported image ({e})")))?;
    from_image(img, size).map_err(|e| match e {
        Error::Invalid(m) => Error::Invalid(format!("{name}: {m}")),
        e => e,
    })
}

/// A JPEG ends with its end-of-image marker (FF D9), perhaps followed by padding zeros.
/// Width and height from a PNG's IHDR or a JPEG's start-of-frame segment;
/// `None` for other formats or a header this does not find.
fn header_size(b: &[u8]) -> Option<(u32, u32)> {
    let be16 = |i: usize| b.get(i..i + 2).map(|x| u16::from_be_bytes([x[0], x[1]]) as u32);
    let be32 = |i: usize| b.get(i..i + 4).map(|x| u32::from_be_bytes([x[0], x[1], x[2], x[3]]));
    if b.starts_with(b"\x89PNG\r\n\x1a\n") && b.get(12..16) == Some(&b"IHDR"[..]) {
        return Some((be32(16)?, be32(20)?));
    }
    if b.starts_with(&[0xFF, 0xD8]) {
        let mut i = 2;
        while i + 4 <= b.len() {
            if b[i] != 0xFF {
                return None;
            }
            let m = b[i + 1];
            if m == 0xFF {
                i += 1; // fill byte
                continue;
            }
            if matches!(m, 0xD0..=0xD9 | 0x01) {
                i += 2; // markers without a length
                continue;
            }
            let len = be16(i + 2)? as usize;
            if matches!(m, 0xC0..=0xCF) && !matches!(m, 0xC4 | 0xC8 | 0xCC) {
                return Some((be16(i + 7)?, be16(i + 5)?));
            }
            i += 2 + len;
        }
    }
    None
}

fn jpeg_complete(bytes: &[u8]) -> bool {
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    end >= 2 && bytes[end - 2..end] == [0xFF, 0xD9]
}

/// A decoded image to a model frame (see [`decode_frame`]); an image with
/// no visible pixel (fully transparent) is refused.
pub fn from_image(img: DynamicImage, size: u32) -> Result<Frame> {
    let mut notes = Vec::new();
    let (w, h) = (img.width(), img.height());
    let color = img.color();
    if !color.has_color() {
        notes.push("grayscale converted to RGB".to_string());
    }
    // the RGBA pixels once, where there is an alpha channel (checked, then composited)
    let rgba = color.has_alpha().then(|| img.to_rgba8());
    let translucent = rgba.as_ref().is_some_and(|r| r.pixels().any(|p| p[3] < 255));
    if translucent {
        if rgba.as_ref().is_some_and(|r| r.pixels().all(|p| p[3] == 0)) {
            return Err(Error::Invalid("the image is fully transparent: there is nothing to see".into()));
        }
        notes.push("transparent pixels composited on black".to_string());
    }
    if w != h {
        notes.push(format!("stretched to a square: the {w}x{h} frame's aspect ratio ({:.2}) is not kept", w as f64 / h as f64));
    }
    let rgb = if let (true, Some(rgba)) = (translucent, &rgba) {
        // composite on black, so transparent pixels do not keep hidden colours
        let mut out = image::RgbImage::new(w, h);
        for (p, q) in rgba.pixels().zip(out.pixels_mut()) {
            let a = p[3] as u32;
            *q = image::Rgb([0, 1, 2].map(|c| ((p[c] as u32 * a + 127) / 255) as u8));
        }
        out
    } else {
        img.to_rgb8()
    };
    let rgb = if (w, h) != (size, size) {
        notes.push(format!("resized from {w}x{h} to {size}x{size}"));
        image::imageops::resize(&rgb, size, size, FilterType::Triangle)
    } else {
        rgb
    };
    Ok(Frame { rgb: rgb.into_raw(), size, original: (w, h), notes })
}

/// A frame from raw RGBA pixels (a canvas's `ImageData`): the same checks
/// and conversion as [`decode_frame`]; fully opaque pixels are taken as RGB.
pub fn from_rgba(data: Vec<u8>, width: u32, height: u32, name: &str, size: u32) -> Result<Frame> {
    from_pixels(data, width, height, 4, name, size)
}

/// A frame from raw interleaved pixels, `channels` 3 (RGB) or 4 (RGBA; fully
/// opaque pixels are taken as RGB), rows top first: the same checks and
/// conversion as [`decode_frame`].
pub fn from_pixels(data: Vec<u8>, width: u32, height: u32, channels: u32, name: &str, size: u32) -> Result<Frame> {
    if width == 0 || height == 0 {
        return Err(Error::Invalid(format!("{name}: the image has no pixels")));
    }
    if !(channels == 3 || channels == 4) {
        return Err(Error::Invalid(format!("{name}: {channels} channels; give RGB (3) or RGBA (4) pixels")));
    }
    if width as u64 * height as u64 > MAX_PIXELS {
        return Err(Error::Invalid(format!(
            "{name}: {width}x{height} is {:.1} megapixels; images over {} megapixels are refused",
            width as f64 * height as f64 / 1e6,
            MAX_PIXELS / 1_000_000
        )));
    }
    let want = width as u64 * height as u64 * channels as u64;
    if data.len() as u64 != want {
        return Err(Error::Invalid(format!(
            "{name}: {} bytes of pixels for a {width}x{height} image of {channels} channels (expected {want})",
            data.len()
        )));
    }
    let img = if channels == 3 {
        image::RgbImage::from_raw(width, height, data).map(DynamicImage::ImageRgb8)
    } else if data.chunks_exact(4).all(|p| p[3] == 255) {
        image::RgbaImage::from_raw(width, height, data).map(|r| DynamicImage::ImageRgb8(DynamicImage::ImageRgba8(r).to_rgb8()))
    } else {
        image::RgbaImage::from_raw(width, height, data).map(DynamicImage::ImageRgba8)
    }
    .ok_or_else(|| Error::Invalid(format!("{name}: the pixel buffer does not fit {width}x{height}")))?;
    from_image(img, size).map_err(|e| match e {
        Error::Invalid(m) => Error::Invalid(format!("{name}: {m}")),
        e => e,
    })
}

/// Adds a note to the second frame when the two frames' sizes differ.
pub fn note_sizes(frames: &mut [Frame; 2]) {
    let (a, b) = (frames[0].original, frames[1].original);
    if a != b {
        let size = frames[1].size;
        frames[1].notes.push(format!(
            "the two frames differ in size ({}x{} and {}x{}); both were resized to {size}x{size}",
            a.0, a.1, b.0, b.1
        ));
    }
}

/// Decodes the two input frames; notes when their sizes differ.
pub fn decode_pair(a: (&[u8], &str), b: (&[u8], &str), size: u32) -> Result<[Frame; 2]> {
    let mut frames = [decode_frame(a.0, a.1, size)?, decode_frame(b.0, b.1, size)?];
    note_sizes(&mut frames);
    Ok(frames)
}

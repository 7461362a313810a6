//! Input frames from image files: sizes, colour conversion and refusals.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

use egopm::io::frames::{decode_frame, decode_pair, MAX_PIXELS};

fn png(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

#[test]
fn frames_of_any_size_and_colour_become_rgb_squares() {
    let rgb = image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(64, 64, image::Rgb([10, 20, 30])));
    let f = decode_frame(&png(&rgb), "a.png", 64).unwrap();
    assert_eq!(f.rgb.len(), 64 * 64 * 3);
    assert_eq!(&f.rgb[..3], &[10, 20, 30]);
    assert!(f.notes.is_empty(), "{:?}", f.notes);
    let gray = image::DynamicImage::ImageLuma8(image::GrayImage::from_pixel(30, 50, image::Luma([77])));
    let f = decode_frame(&png(&gray), "g.png", 64).unwrap();
    assert_eq!(&f.rgb[..3], &[77, 77, 77]);
    assert!(f.notes.iter().any(|n| n.contains("grayscale")) && f.notes.iter().any(|n| n.contains("resized from 30x50")));
    // translucent pixels are composited on black, and the note says so; a frame with nothing visible is refused
    let mut half = image::RgbaImage::from_pixel(64, 64, image::Rgba([200, 100, 50, 0]));
    half.put_pixel(5, 0, image::Rgba([200, 100, 50, 255]));
    let f = decode_frame(&png(&image::DynamicImage::ImageRgba8(half)), "t.png", 64).unwrap();
    assert_eq!((&f.rgb[..3], &f.rgb[15..18]), (&[0u8, 0, 0][..], &[200u8, 100, 50][..]));
    assert!(f.notes.iter().any(|n| n.contains("composited on black")), "{:?}", f.notes);
    let clear = image::DynamicImage::ImageRgba8(image::RgbaImage::from_pixel(64, 64, image::Rgba([200, 100, 50, 0])));
    let e = decode_frame(&png(&clear), "clear.png", 64).unwrap_err().to_string();
    assert!(e.contains("clear.png") && e.contains("fully transparent"), "{e}");
    // an opaque RGBA image needs no note
    let opaque = image::DynamicImage::ImageRgba8(image::RgbaImage::from_pixel(64, 64, image::Rgba([1, 2, 3, 255])));
    assert!(decode_frame(&png(&opaque), "o.png", 64).unwrap().notes.is_empty());
    // another aspect ratio is stretched, and the note says so
    let wide = image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(720, 477, image::Rgb([9, 9, 9])));
    let f = decode_frame(&png(&wide), "w.png", 64).unwrap();
    assert!(f.notes.iter().any(|n| n.contains("720x477") && n.contains("aspect ratio (1.51)")), "{:?}", f.notes);
    let [_, b] = decode_pair((&png(&rgb), "a"), (&png(&gray), "g"), 64).unwrap();
    assert!(b.notes.iter().any(|n| n.contains("differ in size")), "{:?}", b.notes);
}

#[test]
fn huge_images_are_refused_before_decoding() {
    // PNG headers claiming 5000x5000 and 30000x30000 (900 megapixels, past the
    // decoder's own allocation limit) with no pixel data: refused from the
    // header alone, named by their megapixels
    for (side, mp) in [(5000u32, "25.0"), (30000, "900.0")] {
        let mut bytes = png(&image::DynamicImage::ImageRgb8(image::RgbImage::new(1, 1)));
        bytes[16..20].copy_from_slice(&side.to_be_bytes());
        bytes[20..24].copy_from_slice(&side.to_be_bytes());
        // fix the IHDR CRC so the header reads as valid
        let crc = crc32(&bytes[12..29]);
        bytes[29..33].copy_from_slice(&crc.to_be_bytes());
        let e = decode_frame(&bytes, "huge.png", 64).unwrap_err().to_string();
        assert!(e.contains(&format!("{mp} megapixels")) && e.contains(&(MAX_PIXELS / 1_000_000).to_string()), "{e}");
    }
    // a JPEG whose start-of-frame claims 30000x30000: the same wording
    let mut jpg = Vec::new();
    image::DynamicImage::ImageRgb8(image::RgbImage::new(8, 8))
        .write_to(&mut std::io::Cursor::new(&mut jpg), image::ImageFormat::Jpeg)
        .unwrap();
    let sof = jpg.windows(2).position(|w| w == [0xFF, 0xC0]).expect("a baseline JPEG");
    jpg[sof + 5..sof + 7].copy_from_slice(&30000u16.to_be_bytes());
    jpg[sof + 7..sof + 9].copy_from_slice(&30000u16.to_be_bytes());
    let e = decode_frame(&jpg, "huge.jpg", 64).unwrap_err().to_string();
    assert!(e.contains("30000x30000 is 900.0 megapixels"), "{e}");
    // and ordinary files keep their sizes
    let f = decode_frame(&std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/examples/push-t0.png")).unwrap(), "p.png", 64).unwrap();
    assert_eq!(f.original, (64, 64));
    let mut small = Vec::new();
    image::DynamicImage::ImageRgb8(image::RgbImage::new(40, 24))
        .write_to(&mut std::io::Cursor::new(&mut small), image::ImageFormat::Jpeg)
        .unwrap();
    assert_eq!(decode_frame(&small, "s.jpg", 64).unwrap().original, (40, 24));
}

#[test]
fn not_images_and_corrupt_images_are_clear_errors() {
    let e = decode_frame(b"hello", "x.png", 64).unwrap_err().to_string();
    assert!(e.contains("x.png") && e.contains("not an image"), "{e}");
    let e = decode_frame(b"", "empty.png", 64).unwrap_err().to_string();
    assert!(e.contains("empty"), "{e}");
    let good = png(&image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(64, 64, image::Rgb([1, 2, 3]))));
    let e = decode_frame(&good[..good.len() - 20], "cut.png", 64).unwrap_err().to_string();
    assert!(e.contains("cut.png") && e.contains("corrupt"), "{e}");
    // a cut-off JPEG is refused too (its decoder would paint the missing rows grey)
    let mut jpg = std::io::Cursor::new(Vec::new());
    let noisy = image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([(x * 4) as u8, (y * 4) as u8, ((x + y) * 2) as u8]));
    image::DynamicImage::ImageRgb8(noisy).write_to(&mut jpg, image::ImageFormat::Jpeg).unwrap();
    let jpg = jpg.into_inner();
    assert!(decode_frame(&jpg, "whole.jpg", 64).is_ok());
    let e = decode_frame(&jpg[..jpg.len() - 200], "cut.jpg", 64).unwrap_err().to_string();
    assert!(e.contains("cut.jpg") && e.contains("truncated"), "{e}");
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

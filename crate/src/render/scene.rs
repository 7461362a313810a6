//! The viewer's picture as a list of axis-aligned quads, drawn three ways
//! from the same [`Scene`]: on the CPU ([`Scene::rasterize`], the CLI's
//! `overlay.png` and the browser's 2D-canvas fallback) and on the GPU by
//! [`crate::render::gpu`] (WebGPU or WebGL2 in the browser, Vulkan or GL natively).
//!
//! [`Overlay`] is what there is to show — the last input frame, its boxes,
//! the predicted boxes and frames, labels and narrations — and
//! [`Overlay::scene`] lays it out: the frame panels side by side (the input
//! frame, then t = 2 and t = 3 as they form), a label above each, the
//! narrations underneath. Colours: input boxes t = 0 gray and t = 1 white,
//! predicted boxes t = 2 yellow and t = 3 magenta, the trajectory through
//! the first hand's box centres cyan, a second hand's orange.
//!
//! Coverage rule, shared by both rasterizers: a quad `[x0, y0, x1, y1]`
//! covers the pixels whose centres lie in `[x0, x1) × [y0, y1)`, and an image
//! quad samples its image at the nearest texel to each pixel centre. Layout
//! keeps every edge on whole pixels, so a GPU's rasterization rules give the
//! same pixels as the CPU (tests/gpu.rs checks this).

use font8x8::{UnicodeFonts, BASIC_FONTS};

use crate::geometry::BBox;
use crate::error::{Error, Result};

pub type Rgba = [u8; 4];

pub const BACKGROUND: Rgba = [17, 17, 17, 255];
pub const PANEL: Rgba = [34, 34, 34, 255];
pub const WHITE: Rgba = [255, 255, 255, 255];
pub const GRAY: Rgba = [150, 150, 150, 255];
pub const LABEL: Rgba = [210, 210, 210, 255];
pub const YELLOW: Rgba = [255, 220, 0, 255];
pub const MAGENTA: Rgba = [255, 60, 200, 255];
pub const CYAN: Rgba = [0, 230, 255, 255];
/// The second hand's trajectory (the first hand's is [`CYAN`]).
pub const ORANGE: Rgba = [255, 140, 0, 255];

/// Height of one 8x8-font text line in pixels (glyph + 2 px gap).
pub const LINE_HEIGHT: u32 = 10;
/// Gap between panels, pixels.
pub const GAP: u32 = 6;
/// The label row above the panels, pixels.
pub const LABEL_ROW: u32 = 14;
/// Largest picture a scene may have (a 4096 x 4096 canvas).
pub const MAX_SIDE: u32 = 4096;

/// An RGBA8 image a quad can show.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
}

impl Image {
    pub fn new(width: u32, height: u32, rgba: Vec<u8>) -> Result<Self> {
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(Error::Invalid(format!("an image to show is {width}x{height}; each side must be 1..={MAX_SIDE}")));
        }
        if rgba.len() != (width * height * 4) as usize {
            return Err(Error::Invalid(format!(
                "an image to show has {} bytes; {width}x{height} RGBA needs {}",
                rgba.len(),
                width * height * 4
            )));
        }
        Ok(Self { width, height, rgba })
    }

    /// From packed RGB bytes (the model's frames).
    pub fn from_rgb(width: u32, height: u32, rgb: &[u8]) -> Result<Self> {
        if rgb.len() != (width * height * 3) as usize {
            return Err(Error::Invalid(format!(
                "a frame has {} bytes; {width}x{height} RGB needs {}",
                rgb.len(),
                width * height * 3
            )));
        }
        Self::new(width, height, rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect())
    }
}

/// What a quad is filled with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Paint {
    Color(Rgba),
    /// The whole of `Scene::images[i]`, stretched over the quad.
    Image(usize),
}

/// An axis-aligned rectangle `[x0, y0, x1, y1]` in picture pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quad {
    pub rect: [f32; 4],
    pub paint: Paint,
}

/// A picture: a background colour, then quads painted in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub width: u32,
    pub height: u32,
    pub background: Rgba,
    pub images: Vec<Image>,
    pub quads: Vec<Quad>,
}

impl Scene {
    pub fn new(width: u32, height: u32, background: Rgba) -> Result<Self> {
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(Error::Invalid(format!("a picture is {width}x{height}; each side must be 1..={MAX_SIDE}")));
        }
        Ok(Self { width, height, background, images: Vec::new(), quads: Vec::new() })
    }

    pub fn fill(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, c: Rgba) {
        if x1 > x0 && y1 > y0 {
            self.quads.push(Quad { rect: [x0, y0, x1, y1], paint: Paint::Color(c) });
        }
    }

    /// Shows `img` stretched over `[x0, x0 + w) × [y0, y0 + h)`.
    pub fn image(&mut self, img: Image, x0: f32, y0: f32, w: f32, h: f32) {
        self.images.push(img);
        self.quads.push(Quad { rect: [x0, y0, x0 + w, y0 + h], paint: Paint::Image(self.images.len() - 1) });
    }

    /// A normalized xyxy box on the panel at `(ox, oy)` of side `side`,
    /// outlined `t` pixels wide (edges rounded to whole pixels).
    pub fn outline(&mut self, b: &BBox, ox: f32, oy: f32, side: f32, t: f32, c: Rgba) {
        let px = |v: f32| (v.clamp(0.0, 1.0) * side).round();
        let (x0, y0, x1, y1) = (ox + px(b[0]), oy + px(b[1]), ox + px(b[2]), oy + px(b[3]));
        self.fill(x0, y0, x1 + t, y0 + t, c);
        self.fill(x0, y1, x1 + t, y1 + t, c);
        self.fill(x0, y0, x0 + t, y1 + t, c);
        self.fill(x1, y0, x1 + t, y1 + t, c);
    }

    /// A line between two points as `t`-pixel squares along it (on whole
    /// pixels, so every rasterizer agrees).
    pub fn line(&mut self, a: (f32, f32), b: (f32, f32), t: f32, c: Rgba) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        let r = (t / 2.0).floor();
        for i in 0..=n {
            let s = i as f32 / n as f32;
            let (x, y) = ((a.0 + (b.0 - a.0) * s).round() - r, (a.1 + (b.1 - a.1) * s).round() - r);
            self.fill(x, y, x + t, y + t, c);
        }
    }

    /// `text` in the 8x8 font, top-left at `(x, y)`; each row of a glyph's
    /// lit pixels becomes one quad per run. Characters the font lacks are
    /// drawn as `?`.
    pub fn text(&mut self, x: f32, y: f32, text: &str, c: Rgba) {
        for (i, ch) in text.chars().enumerate() {
            let glyph = BASIC_FONTS.get(ch).or_else(|| BASIC_FONTS.get('?')).unwrap_or([0; 8]);
            let gx = x + 8.0 * i as f32;
            for (row, bits) in glyph.iter().enumerate() {
                let mut col = 0;
                while col < 8 {
                    if bits & (1 << col) == 0 {
                        col += 1;
                        continue;
                    }
                    let start = col;
                    while col < 8 && bits & (1 << col) != 0 {
                        col += 1;
                    }
                    let yy = y + row as f32;
                    self.fill(gx + start as f32, yy, gx + col as f32, yy + 1.0, c);
                }
            }
        }
    }

    /// The picture on the CPU: `width * height * 4` RGBA bytes, row-major.
    pub fn rasterize(&self) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut out: Vec<u8> = std::iter::repeat_n(self.background, w * h).flatten().collect();
        // pixels whose centre lies in [lo, hi)
        let span = |lo: f32, hi: f32, n: usize| {
            let a = (lo - 0.5).ceil().max(0.0) as usize;
            let b = ((hi - 0.5).ceil().max(0.0) as usize).min(n);
            a..b.max(a)
        };
        for q in &self.quads {
            let [x0, y0, x1, y1] = q.rect;
            for py in span(y0, y1, h) {
                for px in span(x0, x1, w) {
                    let c = match q.paint {
                        Paint::Color(c) => c,
                        Paint::Image(i) => {
                            let img = &self.images[i];
                            let u = ((px as f32 + 0.5 - x0) / (x1 - x0) * img.width as f32) as usize;
                            let v = ((py as f32 + 0.5 - y0) / (y1 - y0) * img.height as f32) as usize;
                            let k = (v.min(img.height as usize - 1) * img.width as usize + u.min(img.width as usize - 1)) * 4;
                            [img.rgba[k], img.rgba[k + 1], img.rgba[k + 2], img.rgba[k + 3]]
                        }
                    };
                    out[(py * w + px) * 4..][..4].copy_from_slice(&c);
                }
            }
        }
        out
    }
}

/// Splits `text` into lines of at most `width` characters at spaces
/// (words longer than a line are cut).
pub fn wrap(text: &str, width: usize) -> Vec<String> {
    let width = width.max(1);
    let mut lines = Vec::new();
    let mut cur = String::new();
    for word in text.split_whitespace() {
        let mut word = word.to_string();
        while word.chars().count() > width {
            if !cur.is_empty() {
                lines.push(std::mem::take(&mut cur));
            }
            let head: String = word.chars().take(width).collect();
            word = word.chars().skip(width).collect();
            lines.push(head);
        }
        if cur.is_empty() {
            cur = word;
        } else if cur.chars().count() + 1 + word.chars().count() <= width {
            cur.push(' ');
            cur.push_str(&word);
        } else {
            lines.push(std::mem::replace(&mut cur, word));
        }
    }
    if !cur.is_empty() {
        lines.push(cur);
    }
    lines
}

/// A point of the viewer's picture ([`Overlay::pick`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Pick {
    /// 0: the input frame, 1: t = 2, 2: t = 3.
    pub panel: usize,
    /// Normalized position on the panel, in [0, 1).
    pub x: f32,
    pub y: f32,
    /// The predicted state (0: t = 2) whose box holds the point, and which of its boxes.
    pub state: Option<usize>,
    pub index: Option<usize>,
}

/// What the viewer shows; [`Overlay::scene`] lays it out.
#[derive(Debug, Clone, PartialEq)]
pub struct Overlay {
    /// The model's frame resolution: panels are its integer scale-up to
    /// about 256 pixels.
    pub size: u32,
    /// Panels for t = 2 and t = 3 (a Stage II model is loaded).
    pub has_frames: bool,
    /// The last input frame (any size; stretched to the panel).
    pub input: Option<Image>,
    /// The input hand boxes of t = 0 and t = 1.
    pub inputs: [Vec<BBox>; 2],
    /// The predicted hand boxes of t = 2 and t = 3 (as many as known).
    pub predicted: Vec<Vec<BBox>>,
    /// The predicted frames (or the latest denoising step's preview).
    pub frames: [Option<Image>; 2],
    /// The labels above the panels.
    pub labels: [String; 3],
    /// Lines under the panels (the CLI's narrations; empty in the widget,
    /// which shows the narration as page text).
    pub narrations: Vec<String>,
}

impl Overlay {
    pub fn new(size: u32, has_frames: bool) -> Result<Self> {
        if size == 0 || size > 1024 {
            return Err(Error::Invalid(format!("a frame size of {size} pixels cannot be shown (1..=1024)")));
        }
        Ok(Self {
            size,
            has_frames,
            input: None,
            inputs: [Vec::new(), Vec::new()],
            predicted: Vec::new(),
            frames: [None, None],
            labels: ["t=1 (input)".into(), "t=2".into(), "t=3".into()],
            narrations: Vec::new(),
        })
    }

    /// The side of one panel: the largest integer scale-up of `size` up to
    /// 256 pixels (at least 1x).
    pub fn panel(&self) -> u32 {
        self.size * (256 / self.size).max(1)
    }

    fn panels(&self) -> u32 {
        if self.has_frames {
            3
        } else {
            1
        }
    }

    fn lines(&self) -> Vec<String> {
        let w = self.panels() * self.panel() + (self.panels() - 1) * GAP;
        self.narrations.iter().flat_map(|n| wrap(n, (w / 8) as usize)).collect()
    }

    /// The picture's size in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        let (n, s) = (self.panels(), self.panel());
        let lines = self.lines().len() as u32;
        let text = if lines == 0 { 0 } else { 6 + LINE_HEIGHT * lines };
        (n * s + (n - 1) * GAP, LABEL_ROW + s + text)
    }

    /// What lies under the picture's pixel `(x, y)` (the inverse of
    /// [`Overlay::scene`]'s layout): the panel, the normalized position on it
    /// and the predicted box there, if any — on a predicted frame's panel its
    /// own state's boxes, on the input panel every state's (t = 2 first).
    pub fn pick(&self, x: f32, y: f32) -> Option<Pick> {
        let (s, step) = (self.panel() as f32, (self.panel() + GAP) as f32);
        let panel = (x / step).floor();
        let (px, py) = ((x - panel * step) / s, (y - LABEL_ROW as f32) / s);
        if !(0.0..self.panels() as f32).contains(&panel) || !(0.0..1.0).contains(&px) || !(0.0..1.0).contains(&py) {
            return None;
        }
        let panel = panel as usize;
        // a box's outline is 2 px wide on either side of its edge: grab it there too
        let m = 2.0 / s;
        let inside = |b: &BBox| px >= b[0] - m && px <= b[2] + m && py >= b[1] - m && py <= b[3] + m;
        let states: Vec<usize> = if panel == 0 { (0..self.predicted.len()).collect() } else { vec![panel - 1] };
        let hit = states.into_iter().find_map(|st| {
            self.predicted.get(st)?.iter().position(inside).map(|k| (st, k))
        });
        Some(Pick { panel, x: px, y: py, state: hit.map(|h| h.0), index: hit.map(|h| h.1) })
    }

    pub fn scene(&self) -> Result<Scene> {
        let (w, h) = self.dimensions();
        let s = self.panel() as f32;
        let top = LABEL_ROW as f32;
        let x_of = |k: u32| (k * (self.panel() + GAP)) as f32;
        let mut sc = Scene::new(w, h, BACKGROUND)?;
        for k in 0..self.panels() {
            let x = x_of(k);
            sc.text(x + 1.0, 3.0, &self.labels[k as usize], LABEL);
            let img = if k == 0 { self.input.as_ref() } else { self.frames[k as usize - 1].as_ref() };
            match img {
                Some(img) => sc.image(img.clone(), x, top, s, s),
                None => sc.fill(x, top, x + s, top + s, PANEL),
            }
        }
        // a trajectory under the boxes for each hand: its box of each time step (the second hand's where
        // the inputs or the predictions have one: two hands, two tracks)
        let centre = |b: &BBox| (((b[0] + b[2]) * 0.5 * s).round(), top + ((b[1] + b[3]) * 0.5 * s).round());
        for (hand, colour) in [CYAN, ORANGE].into_iter().enumerate() {
            let path: Vec<(f32, f32)> =
                self.inputs.iter().chain(self.predicted.iter()).filter_map(|v| v.get(hand).map(centre)).collect();
            for p in path.windows(2) {
                sc.line(p[0], p[1], 2.0, colour);
            }
        }
        for (boxes, c) in self.inputs.iter().zip([GRAY, WHITE]) {
            for b in boxes {
                sc.outline(b, 0.0, top, s, 2.0, c);
            }
        }
        for (k, (boxes, c)) in self.predicted.iter().zip([YELLOW, MAGENTA]).enumerate() {
            for b in boxes {
                sc.outline(b, 0.0, top, s, 2.0, c);
                if self.has_frames {
                    sc.outline(b, x_of(k as u32 + 1), top, s, 2.0, c);
                }
            }
        }
        for (i, l) in self.lines().iter().enumerate() {
            sc.text(0.0, top + s + 6.0 + (LINE_HEIGHT * i as u32) as f32, l, WHITE);
        }
        Ok(sc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn px(sc: &Scene, raster: &[u8], x: u32, y: u32) -> Rgba {
        let k = ((y * sc.width + x) * 4) as usize;
        [raster[k], raster[k + 1], raster[k + 2], raster[k + 3]]
    }

    #[test]
    fn quads_cover_the_pixels_whose_centres_they_hold() {
        let mut sc = Scene::new(10, 10, [0, 0, 0, 255]).unwrap();
        sc.fill(2.0, 3.0, 5.0, 4.0, WHITE);
        sc.fill(-5.0, -5.0, 1.0, 1.0, CYAN); // clipped
        sc.fill(8.0, 8.0, 40.0, 40.0, YELLOW);
        let r = sc.rasterize();
        let lit: Vec<(u32, u32)> =
            (0..10).flat_map(|y| (0..10).map(move |x| (x, y))).filter(|&(x, y)| px(&sc, &r, x, y) == WHITE).collect();
        assert_eq!(lit, [(2, 3), (3, 3), (4, 3)]);
        assert_eq!(px(&sc, &r, 0, 0), CYAN);
        assert_eq!(px(&sc, &r, 9, 9), YELLOW);
        assert_eq!(px(&sc, &r, 7, 7), [0, 0, 0, 255]);
    }

    #[test]
    fn images_are_sampled_nearest() {
        let mut sc = Scene::new(8, 4, [0, 0, 0, 255]).unwrap();
        let img = Image::new(2, 1, vec![10, 20, 30, 255, 40, 50, 60, 255]).unwrap();
        sc.image(img, 0.0, 0.0, 8.0, 4.0);
        let r = sc.rasterize();
        assert_eq!(px(&sc, &r, 3, 2), [10, 20, 30, 255]);
        assert_eq!(px(&sc, &r, 4, 0), [40, 50, 60, 255]);
        assert!(Image::new(2, 2, vec![0; 3]).is_err());
        assert!(Image::from_rgb(1, 1, &[1, 2]).is_err());
        assert!(Scene::new(0, 5, WHITE).is_err());
    }

    #[test]
    fn two_hands_draw_two_tracks() {
        let mut o = Overlay::new(64, false).unwrap();
        let lit = |o: &Overlay, c: Rgba| {
            let sc = o.scene().unwrap();
            let r = sc.rasterize();
            r.chunks(4).filter(|p| *p == c).count()
        };
        o.inputs = [vec![[0.1, 0.1, 0.2, 0.2]], vec![[0.3, 0.1, 0.4, 0.2]]];
        o.predicted = vec![vec![[0.5, 0.1, 0.6, 0.2]]];
        assert!(lit(&o, CYAN) > 0);
        assert_eq!(lit(&o, ORANGE), 0, "one hand: one track");
        o.inputs = [vec![[0.1, 0.1, 0.2, 0.2], [0.1, 0.6, 0.2, 0.7]], vec![[0.3, 0.1, 0.4, 0.2], [0.3, 0.6, 0.4, 0.7]]];
        let one = lit(&o, ORANGE);
        assert!(one > 0, "the second hand's inputs: its track");
        o.predicted = vec![vec![[0.5, 0.1, 0.6, 0.2], [0.5, 0.6, 0.6, 0.7]]];
        assert!(lit(&o, ORANGE) > one, "and on through its predicted box");
    }

    #[test]
    fn overlay_lays_out_panels_boxes_and_text() {
        let mut o = Overlay::new(64, true).unwrap();
        o.input = Some(Image::from_rgb(64, 64, &[0; 64 * 64 * 3]).unwrap());
        o.inputs = [vec![[0.1, 0.1, 0.2, 0.2]], vec![[0.2, 0.2, 0.3, 0.3]]];
        o.predicted = vec![vec![[0.5, 0.5, 0.75, 0.75]]];
        o.narrations = vec!["t=2: reach the puck".into()];
        let (w, h) = o.dimensions();
        assert_eq!((w, h), (3 * 256 + 2 * GAP, LABEL_ROW + 256 + 6 + LINE_HEIGHT));
        let sc = o.scene().unwrap();
        let r = sc.rasterize();
        let top = LABEL_ROW;
        // predicted t=2 box: top-left corner on the input panel and on the t=2 panel
        assert_eq!(px(&sc, &r, 128, top + 128), YELLOW);
        assert_eq!(px(&sc, &r, 256 + GAP + 128, top + 128), YELLOW);
        // t=3 panel is empty (no frame yet, no box)
        assert_eq!(px(&sc, &r, 2 * (256 + GAP) + 128, top + 128), PANEL);
        // input boxes
        assert_eq!(px(&sc, &r, 26, top + 26), GRAY);
        assert_eq!(px(&sc, &r, 51, top + 51), WHITE);
        // the label and the narration have lit pixels
        let lit = |y0: u32, y1: u32, c: Rgba| (y0..y1).flat_map(|y| (0..w).map(move |x| (x, y))).filter(|&(x, y)| px(&sc, &r, x, y) == c).count();
        assert!(lit(0, top, LABEL) > 20);
        assert!(lit(top + 256, h, WHITE) > 20);
        // one panel without a frame model; bad sizes refused
        assert_eq!(Overlay::new(64, false).unwrap().dimensions(), (256, LABEL_ROW + 256));
        assert!(Overlay::new(0, true).is_err());
    }

    #[test]
    fn pick_inverts_the_layout_and_finds_the_predicted_boxes() {
        let mut o = Overlay::new(64, true).unwrap();
        o.predicted = vec![vec![[0.5, 0.5, 0.75, 0.75]], vec![[0.1, 0.1, 0.3, 0.3]]];
        let top = LABEL_ROW as f32;
        let on = |panel: u32, x: f32, y: f32| ((panel * (256 + GAP)) as f32 + x * 256.0, top + y * 256.0);
        // t=2's box on its own panel and on the input panel; t=3's only on the input panel and its own
        let (x, y) = on(1, 0.6, 0.6);
        let p = o.pick(x, y).unwrap();
        assert_eq!((p.panel, p.state, p.index), (1, Some(0), Some(0)));
        assert!((p.x - 0.6).abs() < 1e-6 && (p.y - 0.6).abs() < 1e-6);
        let (x, y) = on(0, 0.2, 0.2);
        assert_eq!(o.pick(x, y).unwrap().state, Some(1));
        let (x, y) = on(1, 0.2, 0.2);
        assert_eq!(o.pick(x, y).unwrap().state, None, "t=3's box is not on t=2's panel");
        let (x, y) = on(2, 0.2, 0.2);
        assert_eq!(o.pick(x, y).unwrap().state, Some(1));
        // the outline just outside the box edge counts; the gap between panels and the label row are nothing
        let (x, y) = on(1, 0.75 + 1.5 / 256.0, 0.6);
        assert_eq!(o.pick(x, y).unwrap().state, Some(0));
        assert_eq!(o.pick(256.0 + 2.0, top + 10.0), None);
        assert_eq!(o.pick(10.0, 5.0), None);
        assert_eq!(o.pick(3.0 * (256 + GAP) as f32, top + 10.0), None);
    }

    #[test]
    fn wrap_breaks_at_spaces_and_cuts_long_words() {
        assert_eq!(wrap("the gripper lowers onto the red puck", 12), ["the gripper", "lowers onto", "the red puck"]);
        assert_eq!(wrap("abcdefghij", 4), ["abcd", "efgh", "ij"]);
        assert!(wrap("   ", 5).is_empty());
    }
}

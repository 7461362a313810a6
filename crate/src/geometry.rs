//! Boxes: the normalized xyxy box every stage and the dataset share, and
//! the overlap scores Stage I is trained and evaluated with.

/// A normalized xyxy box: `[x0, y0, x1, y1]` in [0, 1], (0, 0) top-left.
pub type BBox = [f32; 4];

/// Box IoU of two xyxy boxes.
pub fn box_iou(a: &BBox, b: &BBox) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |x: &BBox| (x[2] - x[0]).max(0.0) * (x[3] - x[1]).max(0.0);
    inter / (area(a) + area(b) - inter).max(1e-9)
}

/// Generalized IoU of two xyxy boxes (1 for equal boxes, in (-1, 1]).
pub fn box_giou(a: &BBox, b: &BBox) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |x: &BBox| (x[2] - x[0]).max(0.0) * (x[3] - x[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    let hull = (a[2].max(b[2]) - a[0].min(b[0])) * (a[3].max(b[3]) - a[1].min(b[1]));
    inter / (union + 1e-7) - (hull - union) / (hull + 1e-7)
}

//! Frame metrics for Stage II's evaluation, on (S, S, 3) RGB u8 frames:
//! PSNR and SSIM (whole frame or inside a region), the moving region (the
//! union of gripper boxes, where copying the last frame is wrong), the
//! sharpness ratio (mean absolute image gradient of a prediction over the
//! ground truth's: below 1 is blur, above 1 noise) and a Fréchet distance
//! between two sets of feature vectors. SSIM mirrors `train/model/stage2/vae_train.py`'s
//! (7x7 uniform windows, K1 = 0.01, K2 = 0.03, channel mean).

use crate::error::{Error, Result};

fn check(a: &[u8], b: &[u8], size: usize) -> Result<()> {
    let n = size * size * 3;
    if a.len() != n || b.len() != n {
        return Err(Error::Invalid(format!("frames of {} and {} bytes, expected {size}x{size}x3 = {n}", a.len(), b.len())));
    }
    Ok(())
}

/// A region of a frame as a per-pixel mask (size * size).
pub type Mask = Vec<bool>;

/// The pixels inside any of `boxes` (normalized xyxy), grown by `margin` pixels.
pub fn box_mask(boxes: &[[f32; 4]], size: usize, margin: f32) -> Mask {
    let s = size as f32;
    let mut m = vec![false; size * size];
    for b in boxes {
        let (x0, y0) = ((b[0] * s - margin).floor().max(0.0) as usize, (b[1] * s - margin).floor().max(0.0) as usize);
        let (x1, y1) = ((b[2] * s + margin).ceil().min(s) as usize, (b[3] * s + margin).ceil().min(s) as usize);
        for y in y0..y1 {
            for x in x0..x1 {
                m[y * size + x] = true;
            }
        }
    }
    m
}

/// The changed region between two frames: pixels whose value moves by
/// more than `threshold` (of 255) in any channel, dilated by `dilate`
/// pixels (a square neighbourhood), united with `also` where given. The
/// region the next frame has to get right: the arm, doors and drawers
/// besides the hand.
pub fn changed_mask(before: &[u8], after: &[u8], size: usize, threshold: u8, dilate: usize, also: Option<&Mask>) -> Result<Mask> {
    check(before, after, size)?;
    let moved: Vec<bool> = (0..size * size)
        .map(|p| (0..3).any(|c| before[3 * p + c].abs_diff(after[3 * p + c]) > threshold))
        .collect();
    let mut m = vec![false; size * size];
    for y in 0..size {
        for x in 0..size {
            if moved[y * size + x] {
                for yy in y.saturating_sub(dilate)..(y + dilate + 1).min(size) {
                    for xx in x.saturating_sub(dilate)..(x + dilate + 1).min(size) {
                        m[yy * size + xx] = true;
                    }
                }
            }
        }
    }
    if let Some(a) = also {
        for (v, &b) in m.iter_mut().zip(a) {
            *v |= b;
        }
    }
    Ok(m)
}

/// PSNR in dB over the pixels of `mask` (all pixels for `None`), values in [0, 255].
pub fn psnr(a: &[u8], b: &[u8], size: usize, mask: Option<&Mask>) -> Result<f64> {
    check(a, b, size)?;
    let (mut se, mut n) = (0f64, 0usize);
    for p in 0..size * size {
        if mask.is_none_or(|m| m[p]) {
            for c in 0..3 {
                let d = (a[3 * p + c] as f64 - b[3 * p + c] as f64) / 255.0;
                se += d * d;
            }
            n += 3;
        }
    }
    if n == 0 {
        return Err(Error::Invalid("the region is empty".into()));
    }
    Ok(10.0 * (1.0 / (se / n as f64).max(1e-10)).log10())
}

/// Mean SSIM over 7x7 windows (valid positions only), averaged over the
/// channels; with a mask, over the windows whose centre is in it.
pub fn ssim(a: &[u8], b: &[u8], size: usize, mask: Option<&Mask>) -> Result<f64> {
    check(a, b, size)?;
    const W: usize = 7;
    if size < W {
        return Err(Error::Invalid(format!("frames of {size}x{size} are smaller than the SSIM window")));
    }
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let (mut total, mut n) = (0f64, 0usize);
    for c in 0..3 {
        let px = |img: &[u8], x: usize, y: usize| img[3 * (y * size + x) + c] as f64 / 255.0;
        for y0 in 0..=size - W {
            for x0 in 0..=size - W {
                if mask.is_some_and(|m| !m[(y0 + W / 2) * size + x0 + W / 2]) {
                    continue;
                }
                let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0f64, 0f64, 0f64, 0f64, 0f64);
                for y in y0..y0 + W {
                    for x in x0..x0 + W {
                        let (p, q) = (px(a, x, y), px(b, x, y));
                        sa += p;
                        sb += q;
                        saa += p * p;
                        sbb += q * q;
                        sab += p * q;
                    }
                }
                let k = (W * W) as f64;
                let (ma, mb) = (sa / k, sb / k);
                let (va, vb, cov) = (saa / k - ma * ma, sbb / k - mb * mb, sab / k - ma * mb);
                total += ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2));
                n += 1;
            }
        }
    }
    if n == 0 {
        return Err(Error::Invalid("no SSIM window is centred in the region".into()));
    }
    Ok(total / n as f64)
}

/// Mean absolute horizontal and vertical difference of neighbouring pixels
/// (all channels), over pixels of `mask`.
pub fn mean_gradient(a: &[u8], size: usize, mask: Option<&Mask>) -> Result<f64> {
    check(a, a, size)?;
    let (mut g, mut n) = (0f64, 0usize);
    for y in 0..size {
        for x in 0..size {
            if mask.is_some_and(|m| !m[y * size + x]) {
                continue;
            }
            for c in 0..3 {
                let v = a[3 * (y * size + x) + c] as f64;
                if x + 1 < size {
                    g += (a[3 * (y * size + x + 1) + c] as f64 - v).abs();
                    n += 1;
                }
                if y + 1 < size {
                    g += (a[3 * ((y + 1) * size + x) + c] as f64 - v).abs();
                    n += 1;
                }
            }
        }
    }
    Ok(if n == 0 { 0.0 } else { g / n as f64 / 255.0 })
}

/// Sharpness ratio: the prediction's mean gradient over the ground truth's.
pub fn sharpness_ratio(pred: &[u8], truth: &[u8], size: usize, mask: Option<&Mask>) -> Result<f64> {
    let t = mean_gradient(truth, size, mask)?;
    if t == 0.0 {
        return Err(Error::Invalid("the ground truth is flat in the region; the ratio is undefined".into()));
    }
    Ok(mean_gradient(pred, size, mask)? / t)
}

/// Eigen-decomposition of a symmetric matrix (cyclic Jacobi), row-major n x n:
/// (eigenvalues, eigenvectors as columns).
pub fn sym_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = a.to_vec();
    let mut v = vec![0f64; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..n).flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j))).map(|(i, j)| a[i * n + j].powi(2)).sum();
        if off < 1e-22 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| a[i * n + i]).collect(), v)
}

/// The mean and the (n − 1)-normalized covariance, row-major d x d, of feature vectors of one length.
pub fn mean_cov(x: &[Vec<f32>]) -> Result<(Vec<f64>, Vec<f64>)> {
    let n = x.len();
    let d = x.first().map_or(0, |r| r.len());
    if n < 2 || d == 0 || x.iter().any(|r| r.len() != d) {
        return Err(Error::Invalid("need at least two feature vectors of one length".into()));
    }
    let mut mu = vec![0f64; d];
    for r in x {
        for (m, &v) in mu.iter_mut().zip(r) {
            *m += v as f64 / n as f64;
        }
    }
    let mut cov = vec![0f64; d * d];
    for r in x {
        for i in 0..d {
            let di = r[i] as f64 - mu[i];
            for j in 0..d {
                cov[i * d + j] += di * (r[j] as f64 - mu[j]) / (n - 1) as f64;
            }
        }
    }
    Ok((mu, cov))
}

/// Fréchet distance between Gaussians fitted to two feature sets:
/// |μ1 − μ2|² + tr(Σ1 + Σ2 − 2 (Σ1^½ Σ2 Σ1^½)^½). (FID is this on Inception
/// features; on other features it is not FID.)
pub fn frechet_distance(a: &[Vec<f32>], b: &[Vec<f32>]) -> Result<f64> {
    let (m1, s1) = mean_cov(a)?;
    let (m2, s2) = mean_cov(b)?;
    let d = m1.len();
    if m2.len() != d {
        return Err(Error::Invalid("feature sets of different widths".into()));
    }
    let mm = |x: &[f64], y: &[f64]| -> Vec<f64> {
        let mut o = vec![0f64; d * d];
        for i in 0..d {
            for k in 0..d {
                let xik = x[i * d + k];
                for j in 0..d {
                    o[i * d + j] += xik * y[k * d + j];
                }
            }
        }
        o
    };
    let (w1, v1) = sym_eigen(&s1, d);
    let mut root = vec![0f64; d * d]; // Σ1^½
    for i in 0..d {
        for j in 0..d {
            root[i * d + j] = (0..d).map(|k| v1[i * d + k] * w1[k].max(0.0).sqrt() * v1[j * d + k]).sum();
        }
    }
    let inner = mm(&mm(&root, &s2), &root);
    let sym: Vec<f64> = (0..d * d).map(|k| 0.5 * (inner[k] + inner[(k % d) * d + k / d])).collect();
    let (w, _) = sym_eigen(&sym, d);
    let tr_sqrt: f64 = w.iter().map(|&x| x.max(0.0).sqrt()).sum();
    let dm: f64 = m1.iter().zip(&m2).map(|(x, y)| (x - y).powi(2)).sum();
    let tr: f64 = (0..d).map(|i| s1[i * d + i] + s2[i * d + i]).sum();
    Ok(dm + tr - 2.0 * tr_sqrt)
}

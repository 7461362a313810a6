//! The out-of-domain check: how unlike every training domain an input frame
//! looks, by its Φ_V features. A frame is described by Stage I's own vision
//! features (the class token and the mean of the patch tokens, so the
//! description is the same at any pooling), each training domain by the
//! mean, the principal directions and the variances of those descriptions
//! over its training frames (a probabilistic PCA: the variance along each
//! kept direction, one mean variance for the rest), and a frame's score is
//! the smallest, over the domains, mean squared standardized distance
//! (about 1 for a frame like the domain's).
//! A prediction is flagged when an input frame scores above the threshold,
//! which is chosen on the val split (`egopm ood fit`) and checked on the
//! test split and on photographs (`egopm ood check`).

use candle_core::{Tensor, D};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

pub const FORMAT: &str = "egopm-ood";
pub const VERSION: u32 = 1;

/// One training domain's feature statistics: the mean of its frames'
/// descriptions, their principal directions with the variance along each,
/// and the mean variance along the rest (a probabilistic PCA).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DomainStats {
    pub name: String,
    /// Training frames the statistics are over.
    pub frames: usize,
    pub mean: Vec<f32>,
    /// The principal directions (unit vectors, one a row) and their variances.
    pub components: Vec<Vec<f32>>,
    pub variances: Vec<f32>,
    /// The mean variance a dimension outside the principal directions.
    pub residual: f32,
}

/// How many principal directions a domain's statistics keep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Keep {
    /// This many (or fewer for small dimensions or few frames).
    Directions(usize),
    /// The fewest that explain this fraction of the training variance (in (0, 1]).
    Variance(f64),
}

impl DomainStats {
    /// The statistics of `name` over its frames' descriptions, keeping the principal directions `keep` says.
    pub fn fit(name: &str, descriptions: &[Vec<f32>], keep: Keep) -> Result<Self> {
        let n = descriptions.len();
        let dim = descriptions.first().map_or(0, |d| d.len());
        if n < 2 || dim == 0 || descriptions.iter().any(|d| d.len() != dim) {
            return Err(Error::Invalid(format!("{name}: statistics need two or more descriptions of one size, got {n}")));
        }
        if let Keep::Variance(f) = keep {
            if !(f > 0.0 && f <= 1.0) {
                return Err(Error::Invalid(format!("the variance to keep is a fraction in (0, 1], got {f}")));
            }
        }
        let (mean, cov) = crate::eval::metrics::mean_cov(descriptions)?;
        let total: f64 = (0..dim).map(|i| cov[i * dim + i]).sum();
        let (vals, vecs) = crate::eval::metrics::sym_eigen(&cov, dim);
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by(|&a, &b| vals[b].total_cmp(&vals[a]));
        let k = match keep {
            Keep::Directions(k) => k,
            Keep::Variance(f) => {
                let mut acc = 0.0;
                1 + order.iter().take_while(|&&i| {
                    acc += vals[i].max(0.0);
                    acc < f * total
                }).count()
            }
        }
        .min(dim - 1)
        .min(n - 1);
        // a floor on every variance: a direction that never varied in training must not make any change infinite
        let floor = total / dim as f64 * 1e-3 + 1e-12;
        let top: Vec<usize> = order[..k].to_vec();
        let kept: f64 = top.iter().map(|&i| vals[i].max(0.0)).sum();
        let residual = ((total - kept).max(0.0) / (dim - k) as f64).max(floor);
        Ok(DomainStats {
            name: name.into(),
            frames: n,
            mean: mean.iter().map(|&m| m as f32).collect(),
            components: top.iter().map(|&i| (0..dim).map(|r| vecs[r * dim + i] as f32).collect()).collect(),
            variances: top.iter().map(|&i| vals[i].max(floor) as f32).collect(),
            residual: residual as f32,
        })
    }

    /// The description's mean squared standardized distance from the
    /// domain: along each principal direction by its variance, the rest by
    /// the residual one (about 1 for a frame like the training frames).
    pub fn distance(&self, d: &[f32]) -> f32 {
        let c: Vec<f64> = d.iter().zip(&self.mean).map(|(&v, &m)| (v - m) as f64).collect();
        let norm2: f64 = c.iter().map(|x| x * x).sum();
        let (mut along, mut s) = (0f64, 0f64);
        for (u, &var) in self.components.iter().zip(&self.variances) {
            let p: f64 = u.iter().zip(&c).map(|(&a, &b)| a as f64 * b).sum();
            along += p * p;
            s += p * p / var as f64;
        }
        s += (norm2 - along).max(0.0) / self.residual as f64;
        (s / d.len().max(1) as f64) as f32
    }
}

/// The statistics file (`assets/ood.json`): the domains, the threshold and
/// how it was chosen, for the Stage I whose Φ_V made them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OodStats {
    pub format: String,
    pub version: u32,
    /// SHA-256 of the Stage I file whose Φ_V features these are.
    pub stage1_sha256: String,
    pub domains: Vec<DomainStats>,
    pub threshold: f32,
    /// How the threshold was chosen (split, quantile, rates), as `egopm ood fit` wrote it.
    #[serde(default)]
    pub calibration: serde_json::Value,
}

/// The check of one prediction's input frames.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OodCheck {
    /// The highest score of the input frames.
    pub score: f32,
    pub threshold: f32,
    pub flagged: bool,
    /// The domain the highest-scoring frame is nearest to.
    pub nearest: String,
}

/// The descriptions of a batch's frames from their pooled Φ_V features
/// (N, K, C) (the class token first): N vectors of 2C, the class token and
/// the mean of the other K - 1.
pub fn describe(features: &Tensor) -> Result<Vec<Vec<f32>>> {
    let (_, k, _) = features.dims3()?;
    if k < 2 {
        return Err(Error::Invalid(format!("Φ_V features of {k} tokens: a class token and patch tokens are needed")));
    }
    let cls = features.narrow(1, 0, 1)?.squeeze(1)?;
    let grid = features.narrow(1, 1, k - 1)?.mean(1)?;
    Ok(Tensor::cat(&[&cls, &grid], D::Minus1)?.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()?)
}

impl OodStats {
    /// Reads a statistics file (`name` for messages), checking its format and sizes.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let s: OodStats = serde_json::from_slice(bytes).map_err(|e| Error::Invalid(format!("{name}: not an out-of-domain statistics file ({e})")))?;
        if s.format != FORMAT || s.version != VERSION {
            return Err(Error::Invalid(format!("{name}: format {:?} version {}, expected {FORMAT:?} version {VERSION}", s.format, s.version)));
        }
        let dim = s.domains.first().map_or(0, |d| d.mean.len());
        if dim == 0 {
            return Err(Error::Invalid(format!("{name}: no domains")));
        }
        for d in &s.domains {
            let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
            let ok = d.mean.len() == dim && finite(&d.mean) && d.components.len() == d.variances.len() && d.components.len() < dim
                && d.components.iter().all(|c| c.len() == dim && finite(c)) && d.variances.iter().all(|v| v.is_finite() && *v > 0.0)
                && d.residual.is_finite() && d.residual > 0.0;
            if !ok {
                return Err(Error::Invalid(format!("{name}: domain {:?} has statistics of the wrong size or not finite and positive", d.name)));
            }
        }
        if !(s.threshold.is_finite() && s.threshold > 0.0) {
            return Err(Error::Invalid(format!("{name}: the threshold {} is not a positive number", s.threshold)));
        }
        Ok(s)
    }

    /// The description's score (its distance to the nearest domain) and that domain.
    pub fn score(&self, d: &[f32]) -> Result<(f32, &str)> {
        let dim = self.domains[0].mean.len();
        if d.len() != dim {
            return Err(Error::Invalid(format!("a description of {} numbers for statistics of {dim}: another Stage I's features", d.len())));
        }
        let (score, k) = self.domains.iter().enumerate().map(|(k, s)| (s.distance(d), k)).fold((f32::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
        Ok((score, &self.domains[k].name))
    }

    /// The check of a prediction's input frames: flagged when any scores above the threshold.
    pub fn check(&self, descriptions: &[Vec<f32>]) -> Result<OodCheck> {
        let mut worst = (f32::NEG_INFINITY, String::new());
        for d in descriptions {
            let (s, name) = self.score(d)?;
            if s > worst.0 {
                worst = (s, name.to_string());
            }
        }
        if worst.0 == f32::NEG_INFINITY {
            return Err(Error::Invalid("no input frame to check".into()));
        }
        Ok(OodCheck { score: worst.0, threshold: self.threshold, flagged: worst.0 > self.threshold, nearest: worst.1 })
    }
}

/// The value at quantile `q` in [0, 1] of `v` (linear between order statistics).
pub fn quantile(v: &[f32], q: f64) -> f32 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f32::NAN;
    }
    s.sort_by(|a, b| a.total_cmp(b));
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats() -> OodStats {
        let a: Vec<Vec<f32>> = (0..50).map(|i| vec![(i % 5) as f32, 10.0 + (i % 3) as f32]).collect();
        let b: Vec<Vec<f32>> = (0..50).map(|i| vec![100.0 + (i % 7) as f32, -(i % 2) as f32]).collect();
        OodStats {
            format: FORMAT.into(), version: VERSION, stage1_sha256: "x".into(),
            domains: vec![DomainStats::fit("a", &a, Keep::Directions(1)).unwrap(), DomainStats::fit("b", &b, Keep::Directions(1)).unwrap()],
            threshold: 4.0, calibration: serde_json::Value::Null,
        }
    }

    #[test]
    fn frames_like_a_domain_score_near_one_and_unlike_every_domain_far_above() {
        let s = stats();
        let (score, name) = s.score(&[2.0, 11.0]).unwrap();
        assert!(score < 1.0 && name == "a", "{score} {name}");
        let (score, name) = s.score(&[103.0, -0.5]).unwrap();
        assert!(score < 1.0 && name == "b", "{score} {name}");
        let c = s.check(&[vec![2.0, 11.0], vec![50.0, 50.0]]).unwrap();
        assert!(c.flagged && c.score > 100.0, "{c:?}");
        assert!(!s.check(&[vec![2.0, 11.0]]).unwrap().flagged);
        assert!(s.score(&[1.0]).is_err(), "another size");
        assert!(s.check(&[]).is_err());
    }

    #[test]
    fn kept_directions_follow_the_variance_asked_for() {
        // a plane in 4 dimensions: variance 100 and 25 along two directions, 0.01 along the others
        let d: Vec<Vec<f32>> = (0..400).map(|i| {
            let (a, b) = (((i * 7919) % 41) as f32 - 20.0, ((i * 104729) % 23) as f32 - 11.0);
            let e = |k: usize| ((i * 31 + k * 17) % 5) as f32 * 0.05 - 0.1;
            vec![0.5 * a + e(0), 0.5 * a + 0.4 * b + e(1), 0.4 * b + e(2), e(3)]
        }).collect();
        assert_eq!(DomainStats::fit("p", &d, Keep::Variance(0.5)).unwrap().components.len(), 1);
        assert_eq!(DomainStats::fit("p", &d, Keep::Variance(0.99)).unwrap().components.len(), 2);
        assert_eq!(DomainStats::fit("p", &d, Keep::Variance(1.0)).unwrap().components.len(), 3, "at most dim - 1");
        assert_eq!(DomainStats::fit("p", &d, Keep::Directions(1)).unwrap().components.len(), 1);
        for f in [0.0, -1.0, 1.5, f64::NAN] {
            assert!(DomainStats::fit("p", &d, Keep::Variance(f)).is_err(), "{f}");
        }
    }

    #[test]
    fn the_file_round_trips_and_bad_files_are_refused() {
        let s = stats();
        let bytes = serde_json::to_vec(&s).unwrap();
        assert_eq!(OodStats::from_bytes(&bytes, "f").unwrap(), s);
        assert!(OodStats::from_bytes(b"{}", "f").unwrap_err().to_string().contains("not an out-of-domain statistics file"));
        let mut bad = s.clone();
        bad.domains[1].variances[0] = 0.0;
        assert!(OodStats::from_bytes(&serde_json::to_vec(&bad).unwrap(), "f").is_err());
        let mut bad = s.clone();
        bad.threshold = f32::NAN;
        assert!(OodStats::from_bytes(&serde_json::to_vec(&bad).unwrap(), "f").is_err());
        let mut bad = s;
        bad.format = "egopm-model".into();
        assert!(OodStats::from_bytes(&serde_json::to_vec(&bad).unwrap(), "f").is_err());
    }

    #[test]
    fn the_principal_directions_are_the_covariance_eigenvectors() {
        // points along (1, 1) with a little spread across it: the first direction is (1, 1)/√2
        let d: Vec<Vec<f32>> = (0..200).map(|i| { let t = i as f32 / 20.0 - 5.0; let e = if i % 2 == 0 { 0.1 } else { -0.1 }; vec![t + e, t - e, 0.5 * e] }).collect();
        let s = DomainStats::fit("line", &d, Keep::Directions(1)).unwrap();
        let u = &s.components[0];
        assert!((u[0].abs() - 0.7071).abs() < 1e-3 && (u[1].abs() - 0.7071).abs() < 1e-3 && u[2].abs() < 1e-3, "{u:?}");
        // a point far along the line is near; one off it by as much is far
        let on = s.distance(&[3.0, 3.0, 0.0]);
        let off = s.distance(&[3.0, -3.0, 0.0]);
        assert!(off > 100.0 * on, "{on} {off}");
    }

    #[test]
    fn quantiles_interpolate() {
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), 2.0);
        assert_eq!(quantile(&[0.0, 10.0], 0.25), 2.5);
        assert!(quantile(&[], 0.5).is_nan());
    }
}

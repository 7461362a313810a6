//! Evaluation: the image metrics ([`metrics`]: PSNR, SSIM, sharpness, the
//! Fréchet distance; on every target, the browser test uses them) and, with
//! the `native` feature, the evaluations on the dataset's splits that
//! `egopm eval` runs.

pub mod metrics;
#[cfg(feature = "native")]
mod splits;

#[cfg(feature = "native")]
pub use splits::*;

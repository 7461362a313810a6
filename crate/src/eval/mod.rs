//! Evaluation: the image metrics ([`metrics`]: PSNR, SSIM, sharpness, the
//! Fréchet distance; on every target, the browser test uses them) and, with
//! the `native` feature, the evaluations on the dataset's splits that
//! `egopm eval` runs: [`clip`], [`stage1`], [`stage2`], [`steering`] (with
//! Stage II's contact sheet), over the windows of [`windows`]; and [`ood`],
//! the out-of-domain check's statistics (`egopm ood`).

pub mod metrics;
#[cfg(feature = "native")]
pub mod clip;
#[cfg(feature = "native")]
pub mod stage1;
#[cfg(feature = "native")]
pub mod stage2;
#[cfg(feature = "native")]
pub mod ood;
#[cfg(feature = "native")]
pub mod steering;
#[cfg(feature = "native")]
mod windows;

#[cfg(feature = "native")]
pub use {clip::*, stage1::*, stage2::*, steering::*};

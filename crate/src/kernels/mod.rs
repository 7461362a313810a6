//! Compute kernels: plain functions over row-major f32 slices that know no
//! model. The layers in [`crate::model::layers`] hold their weights in the
//! layouts these read and call them from their one `forward`.
//!
//! At this project's sizes (tens of positions, widths of 24–192, one image)
//! candle's ops cost more in dispatch, allocation and strided copies than in
//! arithmetic, so everything here is one packed, register-tiled matrix
//! product ([`gemm`]: AVX2 and FMA picked at run time natively, `simd128`
//! tiles of 8 accumulators in wasm, plain loops elsewhere), the direct
//! convolutions ([`conv`]) and a few passes over rows. One-row products over a quantized file's Q8_0 blocks
//! read them as int8 ([`q8`]). `crate/tests/kernels.rs` checks each kernel
//! against candle's ops on odd sizes; docs/ARCHITECTURE.md says why they
//! exist and how they were measured.

pub mod attention;
pub mod conv;
pub mod gemm;
pub mod math;
pub mod norm;
pub mod q8;
pub mod tail;

pub use conv::{conv1, conv3, Conv3In, ConvWeights, Sample};
pub use gemm::{gemm, Packed};
pub use math::silu;
pub use norm::{group_norm, layer_norm};

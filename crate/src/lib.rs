//! egopm: the Ego-centric Predictive Model (Ego-PM) in Rust.
//!
//! Given two past frames of a first-person or robot scene, a text prompt and
//! the past hand boxes, Ego-PM predicts the next hand boxes, a narration of
//! the next action and the next frames (paper: `shared/seed/ego-pm-paper.tex`).
//! The same code runs natively (CLI, evaluation, tests) and in WebAssembly.
//!
//! - [`model`]: the networks of the paper's Figure 2 (Stage I, Stage II,
//!   the encoders), built of [`model::layers`] over [`kernels`];
//! - [`diffusion`]: the noise schedule and its steps, no network inside;
//! - [`pipeline`]: Algorithm 1 at inference, the one prediction loop that
//!   the CLI, the browser worker, the benchmark and the evaluation drive;
//! - [`io`]: weight files, safetensors, frames; [`render`]: the viewer;
//!   [`web`]: the worker's session and the wasm bindings;
//! - [`eval`]: the image metrics and, with the `native` feature (on by
//!   default, off in the wasm build), the evaluations on the dataset's
//!   splits; the dataset reader ([`data`]) is native only too.

pub mod error;
pub mod geometry;
pub mod render;
pub mod rng;
pub mod web;

#[cfg(feature = "model")]
pub mod bench;
#[cfg(feature = "model")]
pub mod diffusion;
#[cfg(feature = "model")]
pub mod eval;
#[cfg(feature = "model")]
pub mod io;
#[cfg(feature = "model")]
pub mod kernels;
#[cfg(feature = "model")]
pub mod model;
#[cfg(feature = "model")]
pub mod pipeline;

#[cfg(feature = "native")]
pub mod data;

pub use error::{Error, Result};

//! egopm: the Ego-centric Predictive Model (Ego-PM) in Rust.
//!
//! Given two past frames of a first-person or robot scene, a text prompt and
//! the past hand boxes, Ego-PM predicts the next hand boxes, a narration of
//! the next action and the next frames (paper: `shared/seed/ego-pm-paper.tex`).
//! This crate holds the data pipeline ([`data`]), drawing ([`draw`]) and,
//! as they land, the Stage I and Stage II models; the same code runs natively
//! (CLI, evaluation, tests) and in WebAssembly.

pub mod bench;
pub mod blind;
pub mod cca;
pub mod clip;
pub mod data;
pub mod decode;
pub mod draw;
pub mod error;
pub mod eval;
pub mod fast;
pub mod frames;
pub mod gpu;
pub mod metrics;
pub mod nn;
pub mod pipeline;
pub mod scene;
pub mod scheduler;
pub mod stage1;
pub mod stage2;
pub mod tokenizer;
pub mod unet;
pub mod vae;
pub mod weights;
pub mod web;

pub use error::{Error, Result};

//! The diffusion process apart from any network: the noise schedule and
//! its DDPM/DDIM steps ([`scheduler`]), and the seeded starting noise
//! ([`noise`]). The denoising loop that calls the UNet lives in
//! [`crate::pipeline`].

pub mod noise;
pub mod scheduler;

pub use noise::gaussian_noise;
pub use scheduler::{Scheduler, SchedulerConfig};

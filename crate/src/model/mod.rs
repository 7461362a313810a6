//! The networks of the paper's Figure 2, each mirrored by the PyTorch module
//! of the same name under `train/model/` (the module tree is the weight
//! names):
//!
//! - [`clip`]: the vision encoder Φ_V and the text encoder ψ;
//! - [`tokenizer`]: the text tokenizer shared by Stage I and ψ;
//! - [`stage1`]: Stage I, the autoregressive model with CoSMo and the
//!   `[MASK]` state, the action encoder Φ_A and decoder, token decoding;
//! - [`stage2`]: Stage II, the condition fusion with block-wise causal
//!   cross-attention, the latent diffusion UNet and the VAE;
//! - [`layers`]: the layers they are built of, over [`crate::kernels`];
//! - [`ood`]: the out-of-domain check on Φ_V features (no network of its own).

pub mod clip;
pub mod layers;
pub mod ood;
pub mod stage1;
pub mod stage2;
pub mod tokenizer;

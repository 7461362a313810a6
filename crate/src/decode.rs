//! Causal generation of the autoregressive model's narration: the prefix
//! (dozens of positions) through the blocks at once, then one token at a
//! time, in the plain f32 loops of [`crate::fast`] (batch 1, where candle's
//! ops cost more in dispatch, allocation and strided copies than in
//! arithmetic). The same weights as [`crate::nn::Blocks`] (shared, packed
//! once at load) and the same math as [`crate::nn::Block::forward`] with
//! `causal`; `crate/tests/stage1.rs` checks the token-at-a-time hidden states
//! and logits against PyTorch's teacher-forced rows.

use std::sync::Arc;

use candle_core::Result;
use candle_nn::{LayerNorm, Linear};

use crate::fast::{Dense, Layer, Norm, Scratch};
use crate::nn::Block;

/// Keys and values of every position so far, one pair per block, each
/// position-major (`pos * width + head * head_dim + j`).
#[derive(Debug, Clone, Default)]
pub struct TokenCache {
    kv: Vec<(Vec<f32>, Vec<f32>)>,
}

/// The blocks, the final LayerNorm and the LM head, for generation.
#[derive(Debug, Clone)]
pub struct TokenDecoder {
    layers: Vec<Arc<Layer>>,
    ln_final: Norm,
    lm_head: Dense,
    width: usize,
}

impl TokenDecoder {
    pub fn new(blocks: &[Block], ln_final: &LayerNorm, lm_head: &Linear) -> Result<Self> {
        let layers: Vec<Arc<Layer>> = blocks.iter().map(|b| b.fast().clone()).collect();
        let lm_head = Dense::new(lm_head)?;
        let width = lm_head.d_in();
        if layers.iter().any(|l| l.width() != width) {
            candle_core::bail!("the blocks do not have the LM head's width {width}");
        }
        Ok(TokenDecoder { layers, ln_final: Norm::new(ln_final)?, lm_head, width })
    }

    /// The prefix's input embeddings `x` (m, width) through every block,
    /// causal: the cache of its keys and values and the hidden state of its
    /// last position (after the final LayerNorm).
    pub fn start(&self, mut x: Vec<f32>) -> Result<(TokenCache, Vec<f32>)> {
        let w = self.width;
        if x.is_empty() || x.len() % w != 0 {
            candle_core::bail!("a prefix of {} values for width {w}", x.len());
        }
        let m = x.len() / w;
        let mut cache = TokenCache { kv: vec![(Vec::new(), Vec::new()); self.layers.len()] };
        let mut s = Scratch::default();
        for (l, kv) in self.layers.iter().zip(cache.kv.iter_mut()) {
            l.forward_seq(&mut x, m, true, &mut s, Some(kv));
        }
        let mut out = Vec::with_capacity(w);
        self.ln_final.forward(&x[(m - 1) * w..], &mut out);
        Ok((cache, out))
    }

    /// One position's input embedding `x` (width) through every block,
    /// appending its keys and values to `cache`, then the final LayerNorm:
    /// the hidden state (width).
    pub fn feed(&self, x: &[f32], cache: &mut TokenCache) -> Result<Vec<f32>> {
        let w = self.width;
        if x.len() != w || cache.kv.len() != self.layers.len() {
            candle_core::bail!("decoder input of {} for width {w}, or a cache of {} blocks", x.len(), cache.kv.len());
        }
        let mut x = x.to_vec();
        let mut s = Scratch::default();
        for (l, kv) in self.layers.iter().zip(cache.kv.iter_mut()) {
            l.forward_token(&mut x, &mut s, kv);
        }
        let mut out = Vec::with_capacity(w);
        self.ln_final.forward(&x, &mut out);
        Ok(out)
    }

    /// The LM head's logits (vocab) of a hidden state (width).
    pub fn logits(&self, hidden: &[f32]) -> Result<Vec<f32>> {
        if hidden.len() != self.width {
            candle_core::bail!("hidden state of {} for width {}", hidden.len(), self.width);
        }
        let mut out = vec![0.0; self.lm_head.d_out()];
        self.lm_head.forward(hidden, 1, &mut out, false);
        Ok(out)
    }
}

//! Causal generation of the autoregressive model's narration: the prefix
//! (dozens of positions) through the blocks at once, then one token at a
//! time against a cache of keys and values, then the final LayerNorm and the
//! LM head. The same blocks as the whole-sequence forward (shared);
//! `crate/tests/stage1.rs` checks the token-at-a-time hidden states and
//! logits against PyTorch's teacher-forced rows.

use candle_core::Result;

use crate::model::layers::{Blocks, Dense, Norm, Scratch, Vars};

/// Keys and values of every position so far, one pair per block, each
/// position-major (`pos * width + head * head_dim + j`).
#[derive(Debug, Clone, Default)]
pub struct TokenCache {
    kv: Vec<(Vec<f32>, Vec<f32>)>,
}

impl TokenCache {
    /// A cache from each block's keys and values (positions × width, position-major).
    pub fn from_kv(kv: Vec<(Vec<f32>, Vec<f32>)>) -> Self {
        TokenCache { kv }
    }
}

/// The blocks, the final LayerNorm (`ln_final`) and the LM head (`lm_head`, no bias).
#[derive(Debug, Clone)]
pub struct TokenDecoder {
    blocks: Blocks,
    ln_final: Norm,
    lm_head: Dense,
    width: usize,
}

impl TokenDecoder {
    pub fn new(blocks: Blocks, width: usize, vocab: usize, vb: &Vars) -> Result<Self> {
        if blocks.blocks().iter().any(|b| b.width() != width) {
            candle_core::bail!("the blocks do not have the LM head's width {width}");
        }
        let head = vb.pp("lm_head");
        let lm_head = Dense::shared(&head.get((vocab, width), "weight")?, None, head.q8_blocks("weight"))?;
        Ok(TokenDecoder { blocks, ln_final: Norm::load(width, &vb.pp("ln_final"))?, lm_head, width })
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
        let mut cache = TokenCache { kv: vec![(Vec::new(), Vec::new()); self.blocks.blocks().len()] };
        let mut s = Scratch::default();
        for (l, kv) in self.blocks.blocks().iter().zip(cache.kv.iter_mut()) {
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
        if x.len() != w || cache.kv.len() != self.blocks.blocks().len() {
            candle_core::bail!("decoder input of {} for width {w}, or a cache of {} blocks", x.len(), cache.kv.len());
        }
        let mut x = x.to_vec();
        let mut s = Scratch::default();
        for (l, kv) in self.blocks.blocks().iter().zip(cache.kv.iter_mut()) {
            l.forward_token(&mut x, &mut s, kv);
        }
        let mut out = Vec::with_capacity(w);
        self.ln_final.forward(&x, &mut out);
        Ok(out)
    }

    /// The final LayerNorm of rows of the blocks' output (rows, width).
    pub fn norm(&self, x: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(x.len());
        self.ln_final.forward(x, &mut out);
        out
    }

    /// The LM head's logits (rows, vocab) of hidden states (rows, width).
    pub fn logits(&self, hidden: &[f32]) -> Result<Vec<f32>> {
        if hidden.is_empty() || hidden.len() % self.width != 0 {
            candle_core::bail!("hidden states of {} values for width {}", hidden.len(), self.width);
        }
        let m = hidden.len() / self.width;
        let mut out = vec![0.0; m * self.lm_head.d_out()];
        self.lm_head.forward(hidden, m, &mut out, false);
        Ok(out)
    }

    pub fn vocab(&self) -> usize {
        self.lm_head.d_out()
    }
}

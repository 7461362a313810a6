//! Block-wise causal cross-attention (CCA), Stage II's condition fusion
//! (paper, Method, "Action-Enhanced Frame Prediction"). Mirror: `train/model/stage2/cca.py`.
//!
//! The queries are Stage I's action embeddings, one per time step; the keys
//! and values are the visual (or text) tokens in blocks of one time step.
//! The paper: "CCA constrains each query to attend only to key-value pairs
//! from the same or later time steps". Implemented as written: the query of
//! time step i sees the token blocks of time steps j >= i and none before
//! ([`block_mask`]; the tests pin it). A query with no allowed token gets 0
//! from the attention (then `out`'s bias).

use candle_core::{Result, Tensor};

use crate::kernels::attention::attend_masked;
use crate::model::layers::{Dense, Vars};

/// (n_q, n_kv) allowed pairs: `true` where the key's time step is the same
/// as or later than the query's.
pub fn block_mask(q_time: &[usize], kv_time: &[usize]) -> Vec<Vec<bool>> {
    q_time.iter().map(|&i| kv_time.iter().map(|&j| j >= i).collect()).collect()
}

/// Multi-head cross-attention (`q`, `kv`, `out`) under the block mask.
#[derive(Debug, Clone)]
pub struct CausalCrossAttention {
    q: Dense,
    kv: Dense,
    out: Dense,
    heads: usize,
}

impl CausalCrossAttention {
    pub fn new(width: usize, kv_width: usize, heads: usize, vb: &Vars) -> Result<Self> {
        if heads == 0 || width % heads != 0 {
            candle_core::bail!("width {width} is not divisible by {heads} heads");
        }
        Ok(CausalCrossAttention {
            q: Dense::load(width, width, &vb.pp("q"))?,
            kv: Dense::load(kv_width, 2 * width, &vb.pp("kv"))?,
            out: Dense::load(width, width, &vb.pp("out"))?,
            heads,
        })
    }

    /// # Shapes
    /// `queries`: (b, n_q, width), `tokens`: (b, n_kv, kv_width) -> (b, n_q, width);
    /// `q_time` has n_q entries, `kv_time` n_kv.
    pub fn forward(&self, queries: &Tensor, tokens: &Tensor, q_time: &[usize], kv_time: &[usize]) -> Result<Tensor> {
        let (b, nq, c) = queries.dims3()?;
        let (tb, nkv, kc) = tokens.dims3()?;
        if q_time.len() != nq || kv_time.len() != nkv || tb != b {
            candle_core::bail!("{} query times for {nq} queries, {} token times for {nkv} tokens", q_time.len(), kv_time.len());
        }
        if c != self.q.d_in() || kc != self.kv.d_in() {
            candle_core::bail!("queries of width {c} and tokens of width {kc} for a cross-attention of {} and {}",
                               self.q.d_in(), self.kv.d_in());
        }
        let qs = queries.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let ts = tokens.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let mut out = vec![0f32; b * nq * c];
        let (mut q, mut kv, mut y) = (vec![0f32; nq * c], vec![0f32; nkv * 2 * c], vec![0f32; nq * c]);
        let mut att = Vec::new();
        for i in 0..b {
            self.q.forward(&qs[i * nq * c..][..nq * c], nq, &mut q, false);
            self.kv.forward(&ts[i * nkv * kc..][..nkv * kc], nkv, &mut kv, false);
            y.fill(0.0);
            // query r sees the tokens of its own and later time steps (block_mask)
            attend_masked(&q, &kv, nq, nkv, self.heads, c / self.heads, |r, j| kv_time[j] >= q_time[r], &mut att, &mut y);
            self.out.forward(&y, nq, &mut out[i * nq * c..][..nq * c], false);
        }
        Tensor::from_vec(out, (b, nq, c), queries.device())
    }
}

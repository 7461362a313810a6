//! Block-wise causal cross-attention (CCA), Stage II's condition fusion
//! (paper, Method, "Action-Enhanced Frame Prediction"). Mirror: `train/cca.py`.
//!
//! The queries are Stage I's action embeddings, one per time step; the keys
//! and values are the visual (or text) tokens in blocks of one time step.
//! The paper: "CCA constrains each query to attend only to key-value pairs
//! from the same or later time steps". Implemented as written: the query of
//! time step i sees the token blocks of time steps j >= i and none before
//! ([`block_mask`]; the tests pin it). A query with no allowed token gets 0
//! from the attention (then `out`'s bias).

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::{linear, Linear, VarBuilder};

/// (n_q, n_kv) allowed pairs: `true` where the key's time step is the same
/// as or later than the query's.
pub fn block_mask(q_time: &[usize], kv_time: &[usize]) -> Vec<Vec<bool>> {
    q_time.iter().map(|&i| kv_time.iter().map(|&j| j >= i).collect()).collect()
}

/// Multi-head cross-attention (`q`, `kv`, `out`) under the block mask.
#[derive(Debug, Clone)]
pub struct CausalCrossAttention {
    q: Linear,
    kv: Linear,
    out: Linear,
    heads: usize,
    /// `q`, `kv`, `out` packed for [`CausalCrossAttention::forward`]'s plain loops.
    fast: std::sync::Arc<[crate::fast::Dense; 3]>,
}

impl CausalCrossAttention {
    pub fn new(width: usize, kv_width: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || width % heads != 0 {
            candle_core::bail!("width {width} is not divisible by {heads} heads");
        }
        let (q, kv, out) = (linear(width, width, vb.pp("q"))?, linear(kv_width, 2 * width, vb.pp("kv"))?,
                            linear(width, width, vb.pp("out"))?);
        let fast = std::sync::Arc::new([crate::fast::Dense::new(&q)?, crate::fast::Dense::new(&kv)?, crate::fast::Dense::new(&out)?]);
        Ok(CausalCrossAttention { q, kv, out, heads, fast })
    }

    /// [`CausalCrossAttention::reference`]'s result in plain f32 loops (f32
    /// inputs; the conditioner's few queries and tokens cost candle more in
    /// dispatch than in arithmetic).
    pub fn forward(&self, queries: &Tensor, tokens: &Tensor, q_time: &[usize], kv_time: &[usize]) -> Result<Tensor> {
        let (b, nq, c) = queries.dims3()?;
        let (tb, nkv, kc) = tokens.dims3()?;
        if q_time.len() != nq || kv_time.len() != nkv || tb != b {
            candle_core::bail!("{} query times for {nq} queries, {} token times for {nkv} tokens", q_time.len(), kv_time.len());
        }
        let [fq, fkv, fout] = self.fast.as_ref();
        if queries.dtype() != candle_core::DType::F32 || tokens.dtype() != candle_core::DType::F32 || c != fq.d_in()
            || kc != fkv.d_in()
        {
            return self.reference(queries, tokens, q_time, kv_time);
        }
        let (h, d) = (self.heads, c / self.heads);
        let scale = 1.0 / (d as f32).sqrt();
        let qs = queries.flatten_all()?.to_vec1::<f32>()?;
        let ts = tokens.flatten_all()?.to_vec1::<f32>()?;
        let mut out = vec![0f32; b * nq * c];
        let (mut q, mut kv, mut y) = (vec![0f32; nq * c], vec![0f32; nkv * 2 * c], vec![0f32; nq * c]);
        let mut att = vec![0f32; nkv];
        for i in 0..b {
            fq.forward(&qs[i * nq * c..][..nq * c], nq, &mut q, false);
            fkv.forward(&ts[i * nkv * kc..][..nkv * kc], nkv, &mut kv, false);
            y.fill(0.0);
            for (r, &qt) in q_time.iter().enumerate() {
                // query r sees the tokens of its own and later time steps (block_mask); none: a zero row
                for head in 0..h {
                    let qr = &q[r * c + head * d..][..d];
                    let mut max = f32::NEG_INFINITY;
                    for (j, a) in att.iter_mut().enumerate() {
                        *a = if kv_time[j] >= qt {
                            let k = &kv[j * 2 * c + head * d..][..d];
                            qr.iter().zip(k).map(|(x, y)| x * y).sum::<f32>() * scale
                        } else {
                            f32::NEG_INFINITY
                        };
                        max = max.max(*a);
                    }
                    if max == f32::NEG_INFINITY {
                        continue;
                    }
                    let mut total = 0.0;
                    for a in att.iter_mut() {
                        *a = (*a - max).exp();
                        total += *a;
                    }
                    let yr = &mut y[r * c + head * d..][..d];
                    for (j, a) in att.iter().enumerate() {
                        if *a > 0.0 {
                            let v = &kv[j * 2 * c + c + head * d..][..d];
                            let a = a / total;
                            yr.iter_mut().zip(v).for_each(|(o, v)| *o += a * v);
                        }
                    }
                }
            }
            fout.forward(&y, nq, &mut out[i * nq * c..][..nq * c], false);
        }
        Tensor::from_vec(out, (b, nq, c), queries.device())
    }

    /// # Shapes
    /// `queries`: (b, n_q, width), `tokens`: (b, n_kv, kv_width) -> (b, n_q, width);
    /// `q_time` has n_q entries, `kv_time` n_kv.
    /// The same in candle's ops, the reference the tests compare the plain loops with.
    pub fn reference(&self, queries: &Tensor, tokens: &Tensor, q_time: &[usize], kv_time: &[usize]) -> Result<Tensor> {
        let (b, nq, c) = queries.dims3()?;
        let nkv = tokens.dim(1)?;
        if q_time.len() != nq || kv_time.len() != nkv {
            candle_core::bail!("{} query times for {nq} queries, {} token times for {nkv} tokens", q_time.len(), kv_time.len());
        }
        let (h, d) = (self.heads, c / self.heads);
        let q = self.q.forward(queries)?.reshape((b, nq, h, d))?.transpose(1, 2)?.contiguous()?;
        let kv = self.kv.forward(tokens)?.reshape((b, nkv, 2, h, d))?.permute((2, 0, 3, 1, 4))?;
        let k = kv.get(0)?.contiguous()?;
        let v = kv.get(1)?.contiguous()?;
        let att = (q.matmul(&k.t()?.contiguous()?)? / (d as f64).sqrt())?; // (b, h, nq, nkv)
        let mask = block_mask(q_time, kv_time);
        let add: Vec<f32> = mask.iter().flatten().map(|&ok| if ok { 0.0 } else { f32::NEG_INFINITY }).collect();
        let keep: Vec<f32> = mask.iter().map(|r| if r.iter().any(|&x| x) { 1.0 } else { 0.0 }).collect();
        let att = att.broadcast_add(&Tensor::from_vec(add, (nq, nkv), &Device::Cpu)?.to_device(queries.device())?)?;
        // softmax that leaves all-masked rows at 0 instead of NaN
        let max = att.max_keepdim(D::Minus1)?;
        let max = max.broadcast_maximum(&Tensor::new(-1e30f32, queries.device())?)?;
        let e = att.broadcast_sub(&max)?.exp()?;
        let w = e.broadcast_div(&e.sum_keepdim(D::Minus1)?.clamp(1e-30, f64::MAX)?)?;
        let w = w.broadcast_mul(&Tensor::from_vec(keep, (nq, 1), &Device::Cpu)?.to_device(queries.device())?)?;
        let y = w.matmul(&v)?.transpose(1, 2)?.reshape((b, nq, c))?;
        self.out.forward(&y)
    }
}

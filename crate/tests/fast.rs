//! The plain-loop transformer blocks (`egopm::fast`) against candle's ops
//! (`Block::forward_reference`) on sizes that exercise every edge of the
//! tiles: widths that are no multiple of a panel, heads of 8, sequences of 1
//! to 70 positions, causal or not, batches; and the packed matrix product
//! against a naive one with strides and accumulation.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::rand;
use egopm::fast::{gemm, Packed};
use egopm::nn::Blocks;


fn blocks(n: usize, width: usize, heads: usize, ratio: usize) -> Blocks {
    let mut t = HashMap::new();
    let mut seed = 1;
    let mut put = |name: String, shape: &[usize], scale: f64| {
        seed += 1;
        t.insert(name, (rand(shape, seed) * scale).unwrap());
    };
    for i in 0..n {
        let p = format!("blocks.{i}");
        for ln in ["ln1", "ln2"] {
            put(format!("{p}.{ln}.weight"), &[width], 1.0);
            put(format!("{p}.{ln}.bias"), &[width], 0.5);
        }
        for (name, o, k) in [("attn.qkv", 3 * width, width), ("attn.out", width, width),
                             ("mlp.fc1", ratio * width, width), ("mlp.fc2", width, ratio * width)] {
            put(format!("{p}.{name}.weight"), &[o, k], 1.0 / (k as f64).sqrt());
            put(format!("{p}.{name}.bias"), &[o], 0.1);
        }
    }
    Blocks::new(n, width, heads, ratio, VarBuilder::from_tensors(t, DType::F32, &Device::Cpu)).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn blocks_match_candle_on_odd_sizes() {
    for (width, heads, ratio) in [(24, 3, 2), (40, 5, 4), (64, 4, 4)] {
        let b = blocks(2, width, heads, ratio);
        for (batch, t) in [(1, 1), (2, 5), (1, 7), (2, 12), (3, 13), (1, 70)] {
            for causal in [false, true] {
                let x = rand(&[batch, t, width], (t * 31 + width) as u64);
                let fast = b.forward(&x, causal).unwrap();
                let reference = b.forward_reference(&x, causal).unwrap();
                let d = max_diff(&fast, &reference);
                assert!(d < 1e-4, "width {width}, {heads} heads, batch {batch}, {t} positions, causal {causal}: {d}");
            }
        }
    }
}

#[test]
fn causal_blocks_do_not_look_ahead() {
    let b = blocks(2, 24, 3, 2);
    let x = rand(&[1, 9, 24], 5);
    let y = b.forward(&x, true).unwrap();
    let mut v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[8 * 24..].iter_mut().for_each(|a| *a += 1.0); // change the last position only
    let y2 = b.forward(&Tensor::from_vec(v, (1, 9, 24), &Device::Cpu).unwrap(), true).unwrap();
    assert_eq!(max_diff(&y.narrow(1, 0, 8).unwrap(), &y2.narrow(1, 0, 8).unwrap()), 0.0);
    assert!(max_diff(&y.narrow(1, 8, 1).unwrap(), &y2.narrow(1, 8, 1).unwrap()) > 1e-3);
}

#[test]
fn packed_product_matches_a_naive_one() {
    for (m, k, n) in [(1, 1, 1), (5, 7, 37), (13, 16, 16), (6, 33, 17), (20, 3, 50)] {
        let (lda, ldc) = (k + 3, n + 2);
        let a: Vec<f32> = rand(&[m * lda], 1).to_vec1().unwrap();
        let bm: Vec<f32> = rand(&[k * n], 2).to_vec1().unwrap();
        let bias: Vec<f32> = rand(&[n], 3).to_vec1().unwrap();
        let packed = Packed::new(k, n, |r, c| bm[r * n + c]);
        for add in [false, true] {
            let init: Vec<f32> = rand(&[m * ldc], 4).to_vec1().unwrap();
            let mut c = init.clone();
            gemm(&a, lda, m, &packed, Some(&bias), &mut c, ldc, add);
            for i in 0..m {
                for j in 0..ldc {
                    let got = c[i * ldc + j];
                    if j >= n {
                        assert_eq!(got, init[i * ldc + j], "column {j} past n is left alone");
                        continue;
                    }
                    let want = (0..k).map(|r| a[i * lda + r] * bm[r * n + j]).sum::<f32>() + bias[j]
                        + if add { init[i * ldc + j] } else { 0.0 };
                    assert!((got - want).abs() < 1e-4, "{m}x{k}x{n} add {add} at ({i}, {j}): {got} vs {want}");
                }
            }
        }
    }
}

#[test]
fn the_fast_exponential_is_close_to_libm() {
    // through SiLU: x / (1 + e^-x), over the range activations take and past it
    let xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.05).collect();
    let mut got = xs.clone();
    egopm::fast::silu(&mut got);
    for (x, g) in xs.iter().zip(&got) {
        let want = x / (1.0 + (-x).exp());
        assert!((g - want).abs() <= 1e-6 * want.abs().max(1.0), "silu({x}) = {g}, libm {want}");
    }
}

#[test]
fn unet_transformer_blocks_match_candle() {
    for (c, heads, hw, n_c) in [(24, 4, 4, 8), (48, 4, 8, 3), (40, 5, 5, 1)] {
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let tb = egopm::unet::TransformerBlock::new(c, 16, heads, vb).unwrap();
        for b in [1, 2] {
            let x = rand(&[b, c, hw, hw], (c + hw) as u64);
            let cond = rand(&[b, n_c, 16], 7);
            let d = max_diff(&tb.forward(&x, &cond).unwrap(), &tb.forward_reference(&x, &cond).unwrap());
            assert!(d < 1e-4, "c {c}, {heads} heads, {hw}x{hw}, {n_c} conditions, batch {b}: {d}");
        }
        let bad = rand(&[1, 3, 17], 8); // a condition of the wrong width
        assert!(tb.forward(&rand(&[1, c, hw, hw], 9), &bad).is_err());
    }
}

#[test]
fn q8_weights_take_the_int8_path_for_one_row_and_match() {
    use candle_core::quantized::{GgmlDType, QTensor};
    use candle_core::Module;
    use egopm::fast::Dense;
    for (d_out, d_in) in [(1, 32), (37, 64), (200, 192)] {
        let w = rand(&[d_out, d_in], (d_out + d_in) as u64);
        // what a quantized file's weights are after loading: Q8_0 blocks dequantized
        let wq = QTensor::quantize(&w, GgmlDType::Q8_0).unwrap().dequantize(&Device::Cpu).unwrap();
        let b = rand(&[d_out], 5);
        let x = rand(&[d_in], 6);
        for (weights, q8) in [(&wq, true), (&w, false)] {
            let lin = candle_nn::Linear::new(weights.clone(), Some(b.clone()));
            let dense = Dense::new(&lin).unwrap();
            assert_eq!(dense.is_q8(), q8, "{d_out}x{d_in}: Q8_0 weights are found exactly, f32 ones are not");
            let want: Vec<f32> = lin.forward(&x.unsqueeze(0).unwrap()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let xv: Vec<f32> = x.to_vec1().unwrap();
            for add in [false, true] {
                let mut out = vec![1.0f32; d_out];
                dense.forward(&xv, 1, &mut out, add);
                for (j, (g, w)) in out.iter().zip(&want).enumerate() {
                    let w = w + if add { 1.0 } else { 0.0 };
                    assert!((g - w).abs() < 1e-4, "{d_out}x{d_in} add {add}, q8 {q8}, column {j}: {g} vs {w}");
                }
            }
        }
    }
    // not a multiple of 32 along the input: the f32 path
    let w = rand(&[4, 48], 9);
    let wq = QTensor::quantize(&rand(&[4, 64], 9), GgmlDType::Q8_0).unwrap().dequantize(&Device::Cpu).unwrap();
    assert!(!Dense::new(&candle_nn::Linear::new(w, None)).unwrap().is_q8());
    assert!(Dense::new(&candle_nn::Linear::new(wq, None)).unwrap().is_q8());
}

//! The layers' one forward (over `egopm::kernels`) against the same layers
//! in candle's ops (`common::reference`) on sizes that exercise every edge
//! of the tiles: widths that are no multiple of a panel, sequences of 1 to 70
//! positions, causal or not, batches; and the int8 path of a dense layer
//! whose weights a quantized file stores as Q8_0.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::rand;
use egopm::model::layers::{Blocks, Vars};


fn blocks(n: usize, width: usize, heads: usize, ratio: usize) -> (Blocks, VarBuilder<'static>) {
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
    let vb = VarBuilder::from_tensors(t, DType::F32, &Device::Cpu);
    (Blocks::new(n, width, heads, ratio, &Vars::from(vb.clone())).unwrap(), vb)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn blocks_match_candle_on_odd_sizes() {
    for (width, heads, ratio) in [(24, 3, 2), (40, 5, 4), (64, 4, 4)] {
        let (b, vb) = blocks(2, width, heads, ratio);
        for (batch, t) in [(1, 1), (2, 5), (1, 7), (2, 12), (3, 13), (1, 70)] {
            for causal in [false, true] {
                let x = rand(&[batch, t, width], (t * 31 + width) as u64);
                let fast = b.forward(&x, causal).unwrap();
                let reference = common::reference::blocks(&vb, 2, width, heads, ratio, &x, causal);
                let d = max_diff(&fast, &reference);
                assert!(d < 1e-4, "width {width}, {heads} heads, batch {batch}, {t} positions, causal {causal}: {d}");
            }
        }
    }
}

#[test]
fn causal_blocks_do_not_look_ahead() {
    let (b, _) = blocks(2, 24, 3, 2);
    let x = rand(&[1, 9, 24], 5);
    let y = b.forward(&x, true).unwrap();
    let mut v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[8 * 24..].iter_mut().for_each(|a| *a += 1.0); // change the last position only
    let y2 = b.forward(&Tensor::from_vec(v, (1, 9, 24), &Device::Cpu).unwrap(), true).unwrap();
    assert_eq!(max_diff(&y.narrow(1, 0, 8).unwrap(), &y2.narrow(1, 0, 8).unwrap()), 0.0);
    assert!(max_diff(&y.narrow(1, 8, 1).unwrap(), &y2.narrow(1, 8, 1).unwrap()) > 1e-3);
}

#[test]
fn unet_transformer_blocks_match_candle() {
    for (c, heads, hw, n_c) in [(24, 4, 4, 8), (48, 4, 8, 3), (40, 5, 5, 1)] {
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let tb = egopm::model::layers::CrossBlock::new(c, 16, heads, &Vars::from(vb.clone())).unwrap();
        for b in [1, 2] {
            let x = rand(&[b, c, hw, hw], (c + hw) as u64);
            let cond = rand(&[b, n_c, 16], 7);
            let d = max_diff(&tb.forward(&x, &cond).unwrap(), &common::reference::cross_block(&vb, c, 16, heads, &x, &cond));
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
    use egopm::kernels::q8::QPanels;
    use egopm::model::layers::Dense;
    for (d_out, d_in) in [(1, 32), (37, 64), (200, 192)] {
        let w = rand(&[d_out, d_in], (d_out + d_in) as u64);
        // what a quantized file holds: the Q8_0 blocks, and the f32 weights they dequantize to
        let qt = QTensor::quantize(&w, GgmlDType::Q8_0).unwrap();
        let (blocks, wq) = (qt.data().unwrap().to_vec(), qt.dequantize(&Device::Cpu).unwrap());
        let b = rand(&[d_out], 5);
        let x = rand(&[d_in], 6);
        for (weights, stored) in [(&wq, Some(blocks.as_slice())), (&w, None)] {
            let dense = Dense::new(weights, Some(&b), stored).unwrap();
            let q8 = stored.is_some() && QPanels::supported();
            assert_eq!(dense.is_q8(), q8, "{d_out}x{d_in}: stored blocks take the int8 path where the CPU has it");
            let lin = candle_nn::Linear::new(weights.clone(), Some(b.clone()));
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
    // blocks that straddle rows (the input is not a multiple of 32), or too few bytes: the f32 path
    let w = rand(&[4, 48], 9);
    let qt = QTensor::quantize(&w.flatten_all().unwrap(), GgmlDType::Q8_0).unwrap(); // as a file stores it: flat
    let blocks = qt.data().unwrap().to_vec();
    assert!(!Dense::new(&w, None, Some(&blocks)).unwrap().is_q8());
    let w = rand(&[4, 64], 9);
    let blocks = QTensor::quantize(&w, GgmlDType::Q8_0).unwrap().data().unwrap().to_vec();
    assert!(!Dense::new(&w, None, Some(&blocks[..blocks.len() - 1])).unwrap().is_q8());
    assert_eq!(Dense::new(&w, None, Some(&blocks)).unwrap().is_q8(), QPanels::supported());
}

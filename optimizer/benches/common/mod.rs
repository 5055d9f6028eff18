//! What the optimizer's benches share: medians and the machine's matrix
//! ceiling, measured in the bench's own run.

use std::time::Instant;

use candle_core::{Device, Tensor};
use ccqd_optimizer::nn::ops::matmul;

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// GFLOP/s of 256^3 products (`nn::ops::matmul`: gemm on one thread per
/// product, as the networks run them), `threads` of them side by side.
pub fn matmul_gflops(threads: usize) -> f64 {
    let n = 256;
    let a: Vec<f32> = (0..n * n).map(|i| (i % 7) as f32 * 0.1).collect();
    let a = Tensor::from_vec(a, (n, n), &Device::Cpu).expect("a tensor");
    let reps = 400;
    let t = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                for _ in 0..reps {
                    matmul(&a, &a).expect("a product");
                }
            });
        }
    });
    (threads * reps) as f64 * 2.0 * (n * n * n) as f64 / t.elapsed().as_secs_f64() / 1e9
}

//! What the networks have done so far, for benchmarks: the FLOPs of the
//! CPU products (2 m k n each, counted from their shapes as they run) and
//! the candle ops issued (every tensor candle created, views included,
//! plus the writes in place, which create none: the CPU's fused Adam and
//! Polyak steps, and a variable's values set from a tensor, a copy; plus
//! the kernels beyond the first of an op that runs several, where the
//! code knows them: the custom ops made of several of candle's kernels,
//! and the concatenations, one copy per input).
//!
//! [`recording`] also lists the products' shapes, so that a bench can time
//! the products alone at the shapes a piece of work used: what anything
//! that keeps those products (and so their results) can at best reach.
//!
//! Counters are process-wide: read them around one piece of work with
//! nothing else running. Products off the CPU are candle's own and are not
//! counted.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::Mutex;

use candle_core::{DType, Device, Tensor};

static PRODUCT_FLOPS: AtomicU64 = AtomicU64::new(0);
static IN_PLACE_OPS: AtomicU64 = AtomicU64::new(0);
static RECORDING: AtomicBool = AtomicBool::new(false);
static PRODUCTS: Mutex<BTreeMap<Product, u64>> = Mutex::new(BTreeMap::new());

/// One product `c (+)= a @ b`, `a [m, k]`, `b [k, n]`, as the kernel ran it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Product {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// Whether the operand was read column-major (a transposed view).
    pub a_transposed: bool,
    pub b_transposed: bool,
    /// Whether the product was added onto `c` (a dense layer's bias).
    pub accumulate: bool,
}

impl Product {
    pub fn flops(&self) -> u64 {
        2 * (self.m * self.k * self.n) as u64
    }
}

/// Records one product.
pub(crate) fn product(p: Product) {
    PRODUCT_FLOPS.fetch_add(p.flops(), Relaxed);
    if RECORDING.load(Relaxed) {
        let mut all = PRODUCTS.lock().unwrap_or_else(|e| e.into_inner());
        *all.entry(p).or_insert(0) += 1;
    }
}

/// Runs `work`, and returns with its result how many products of each
/// shape it ran (on every thread). One recording at a time: a second one
/// running beside it would share its map.
pub fn recording<T>(work: impl FnOnce() -> T) -> (T, BTreeMap<Product, u64>) {
    /// Stops the recording however `work` ends (a panic included).
    struct Stop;
    impl Drop for Stop {
        fn drop(&mut self) {
            RECORDING.store(false, Relaxed);
        }
    }
    PRODUCTS.lock().unwrap_or_else(|e| e.into_inner()).clear();
    RECORDING.store(true, Relaxed);
    let stop = Stop;
    let out = work();
    drop(stop);
    let all = std::mem::take(&mut *PRODUCTS.lock().unwrap_or_else(|e| e.into_inner()));
    (out, all)
}

/// Records one in-place op (it creates no tensor, so the id count misses it).
pub(crate) fn in_place() {
    IN_PLACE_OPS.fetch_add(1, Relaxed);
}

/// Records `k` kernels that an op ran beyond the one its tensor counts
/// (a custom op made of several of candle's, a concatenation's copies).
pub(crate) fn more_kernels(k: usize) {
    IN_PLACE_OPS.fetch_add(k as u64, Relaxed);
}

/// A reading of the counters; [`Counts::since`] gives the work in between.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    /// FLOPs of CPU products.
    pub flops: u64,
    /// candle ops: tensors created plus in-place ops.
    pub ops: u64,
}

impl Counts {
    pub fn now() -> Counts {
        Counts {
            flops: PRODUCT_FLOPS.load(Relaxed),
            ops: tensors_created() + IN_PLACE_OPS.load(Relaxed),
        }
    }

    /// The work done between `earlier` and `self` (the reading's own probe
    /// tensor not counted).
    pub fn since(self, earlier: Counts) -> Counts {
        Counts {
            flops: self.flops.saturating_sub(earlier.flops),
            ops: self.ops.saturating_sub(earlier.ops + 1),
        }
    }
}

/// Tensors candle has created: its ids count up from 1, one per tensor, so
/// a new tensor's id is the count. candle shows the id only through
/// `Debug` (`TensorId(17)`), which is read here.
fn tensors_created() -> u64 {
    let probe = Tensor::zeros((), DType::F32, &Device::Cpu).expect("a scalar on the CPU");
    let id = format!("{:?}", probe.id());
    id.trim_start_matches("TensorId(")
        .trim_end_matches(')')
        .parse()
        .unwrap_or_else(|_| panic!("candle's tensor id reads {id}, not TensorId(n)"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::ops::matmul;

    #[test]
    fn a_product_counts_its_flops_and_each_op_one() {
        let a = Tensor::ones((3, 4), DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::ones((4, 5), DType::F32, &Device::Cpu).unwrap();
        let before = Counts::now();
        let c = matmul(&a, &b).unwrap();
        let _d = (c.t().unwrap() + 1.0).unwrap();
        let done = Counts::now().since(before);
        // Tests run side by side, so others' work may land in between: at least ours.
        assert!(done.flops >= 2 * 3 * 4 * 5, "{done:?}");
        assert!(done.ops >= 3, "matmul, t, add: {done:?}");
    }

    #[test]
    fn recording_lists_each_product_with_its_layout() {
        let a = Tensor::ones((3, 4), DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::ones((5, 4), DType::F32, &Device::Cpu).unwrap();
        let ((), seen) = recording(|| {
            matmul(&a, &b.t().unwrap()).unwrap();
            matmul(&a, &b.t().unwrap()).unwrap();
        });
        let ours = Product {
            m: 3,
            k: 4,
            n: 5,
            a_transposed: false,
            b_transposed: true,
            accumulate: false,
        };
        // Others' products may land in the map too (tests run side by side).
        assert!(seen.get(&ours).is_some_and(|&c| c >= 2), "{seen:?}");
        assert_eq!(ours.flops(), 120);
        // The bench's replay runs the products it is given, in their layouts
        // (one recording at a time, so in this test).
        let layouts = [(false, false), (true, false), (false, true), (true, true)];
        let asked: Vec<Product> = layouts
            .iter()
            .map(|&(a_transposed, b_transposed)| Product {
                m: 6,
                k: 3,
                n: 7,
                a_transposed,
                b_transposed,
                accumulate: a_transposed,
            })
            .collect();
        let (seconds, seen) = recording(|| {
            asked
                .iter()
                .map(|p| crate::nn::ops::time_products(p, 5))
                .collect::<Vec<_>>()
        });
        assert!(seconds.iter().all(|s| s.is_finite() && *s >= 0.0));
        for p in &asked {
            assert!(seen.get(p).is_some_and(|&c| c >= 5), "{p:?} in {seen:?}");
        }
    }
}

//! Single-threaded f32 matrix products on row-major slices.
//!
//! This is the `gemm` crate, the kernel candle's CPU backend runs on, called
//! directly and always without internal threads, with its AVX-512
//! microkernels enabled (feature `x86-v4`; picked at run time, AVX2 where
//! the CPU lacks AVX-512). On the 2-core machines (`cargo bench -p
//! ccqd-optimizer --bench training` prints the 256^3 rate) splitting one
//! small product across both cores gains almost nothing. So each product
//! stays on one thread and callers parallelise across independent networks
//! (twin critics, PG offspring). Results are therefore the same whatever the
//! thread count, on machines with the same SIMD width (the microkernel's
//! width sets the order of the sums).

/// A row-major `[rows, cols]` matrix view, or its transpose.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    /// Use the transpose (`[cols, rows]`) of the stored matrix.
    pub t: bool,
}

impl<'a> Mat<'a> {
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        debug_assert_eq!(data.len(), rows * cols);
        Mat {
            data,
            rows,
            cols,
            t: false,
        }
    }

    pub fn t(self) -> Self {
        Mat { t: !self.t, ..self }
    }

    /// Shape as used (after the optional transpose).
    fn shape(&self) -> (usize, usize) {
        if self.t {
            (self.cols, self.rows)
        } else {
            (self.rows, self.cols)
        }
    }

    /// (column stride, row stride) as used.
    fn strides(&self) -> (isize, isize) {
        if self.t {
            (self.cols as isize, 1)
        } else {
            (1, self.cols as isize)
        }
    }
}

/// `c = a @ b` (or `c += a @ b` with `accumulate`); `c` is row-major
/// `[a.rows_used, b.cols_used]`.
///
/// Panics on mismatched shapes: every caller passes shapes derived from one
/// network layout, so a mismatch is a bug, not bad input.
pub fn matmul(c: &mut [f32], a: Mat, b: Mat, accumulate: bool) {
    let (m, k) = a.shape();
    let (k2, n) = b.shape();
    assert_eq!(k, k2, "inner dimensions differ");
    assert_eq!(c.len(), m * n, "output shape");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return;
    }
    let (a_cs, a_rs) = a.strides();
    let (b_cs, b_rs) = b.strides();
    // SAFETY: the shapes and strides above describe exactly the slices'
    // extents (checked by the asserts), and `c` does not alias `a` or `b`
    // (it is a unique borrow).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a_cs,
            a_rs,
            b.data.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
            }
        }
        c
    }

    fn transpose(x: &[f32], r: usize, c: usize) -> Vec<f32> {
        let mut t = vec![0.0; r * c];
        for i in 0..r {
            for j in 0..c {
                t[j * r + i] = x[i * c + j];
            }
        }
        t
    }

    #[test]
    fn products_and_transposes_match_the_naive_loop() {
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let want = naive(&a, &b, m, k, n);
        let close = |got: &[f32]| got.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-5);
        let mut c = vec![9.0; m * n];
        matmul(&mut c, Mat::new(&a, m, k), Mat::new(&b, k, n), false);
        assert!(close(&c));
        let at = transpose(&a, m, k);
        let bt = transpose(&b, k, n);
        matmul(
            &mut c,
            Mat::new(&at, k, m).t(),
            Mat::new(&bt, n, k).t(),
            false,
        );
        assert!(close(&c));
        // accumulate adds onto what is there
        let mut c2 = c.clone();
        matmul(&mut c2, Mat::new(&a, m, k), Mat::new(&b, k, n), true);
        assert!(c2
            .iter()
            .zip(&want)
            .all(|(g, w)| (g - 2.0 * w).abs() < 1e-4));
    }
}

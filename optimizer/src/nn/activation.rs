//! Element-wise activations and their derivatives, vectorised: the
//! kernels of [`super::ops::dense`] on the CPU (its forward applies
//! [`Activation::apply`], its backward [`Activation::grad`]), and the
//! same activations as candle ops for other devices.
//!
//! `tanh` is the rational approximation XLA and Eigen use on CPU (a 13/6
//! polynomial ratio on [-7.9, 7.9], within a few ulp of `f32::tanh`):
//! `f32::tanh` is a scalar libm call and cost more than the 256 x 256 matmul
//! it follows. Policy inference ([`crate::policy`]) uses the same function, so a
//! policy acts identically while trained and while evaluated.

use serde::{Deserialize, Serialize};

/// The nonlinearity after a dense layer.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Tanh,
    Relu,
    /// `max(x, slope * x)`, slope in (0, 1).
    LeakyRelu(f32),
    Linear,
}

impl Activation {
    /// Applies the activation in place.
    pub fn apply(self, x: &mut [f32]) {
        match self {
            Activation::Tanh => tanh_in_place(x),
            Activation::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
            Activation::LeakyRelu(s) => x.iter_mut().for_each(|v| *v = v.max(s * *v)),
            Activation::Linear => {}
        }
    }

    /// The activation as candle ops (the path off the CPU; tanh is then
    /// candle's, within a few ulp of [`tanh`]). The ReLUs are one
    /// [`Rectifier`] op each.
    pub fn apply_tensor(self, x: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
        match self {
            Activation::Tanh => x.tanh(),
            // Candle's ops return an empty tensor as it is; so does this one.
            Activation::Relu | Activation::LeakyRelu(_) if x.elem_count() == 0 => Ok(x.clone()),
            Activation::Relu | Activation::LeakyRelu(_) => x.apply_op1(Rectifier(self)),
            Activation::Linear => Ok(x.clone()),
        }
    }

    /// `dL/dz = g * f'(z)` from `g = dL/dy` and the stored output `y = f(z)`
    /// (every activation here has a derivative expressible in its output).
    pub fn grad(self, g: &[f32], y: &[f32]) -> Vec<f32> {
        debug_assert_eq!(g.len(), y.len());
        match self {
            Activation::Tanh => g.iter().zip(y).map(|(&g, &y)| g * (1.0 - y * y)).collect(),
            // Branch-free selects, so the loops vectorise: the branchy form
            // of the leaky ReLU's derivative was a scalar loop that took a
            // quarter of a CCQD generation (perf, hopper_uni, cpu preset).
            Activation::Relu => scale_where_not_positive(g, y, 0.0),
            Activation::LeakyRelu(s) => scale_where_not_positive(g, y, s),
            Activation::Linear => g.to_vec(),
        }
    }

    /// The activation of `z` (a backend's storage, `l` its layout) on
    /// candle's own kernels, on the CPU or CUDA: what [`Self::apply`]
    /// computes (tanh: candle's, within a few ulp), `None` for
    /// [`Activation::Linear`] (`z` itself). The kernels it ran beyond the
    /// first are counted ([`super::count::more_kernels`]).
    pub(crate) fn on_storage<S: candle_core::backend::BackendStorage>(
        self,
        z: &S,
        l: &candle_core::Layout,
    ) -> candle_core::Result<Option<S>> {
        Ok(Some(match self {
            Activation::Relu => z.unary_impl::<candle_core::op::Relu>(l)?,
            Activation::Tanh => z.unary_impl::<candle_core::op::Tanh>(l)?,
            Activation::LeakyRelu(leak) => {
                let scaled = z.affine(l, leak as f64, 0.0)?;
                let dense = candle_core::Layout::contiguous(l.shape());
                super::count::more_kernels(1);
                z.binary_impl::<candle_core::op::Maximum>(&scaled, l, &dense)?
            }
            Activation::Linear => return Ok(None),
        }))
    }

    /// `g * f'(z)` from the output `y = f(z)`, as candle ops:
    /// [`Self::grad`]'s formula, so the ReLUs' slope is 1 where `y` is
    /// positive and the leak elsewhere, exact zeros included (candle's
    /// `relu` and `maximum` pass 1 there, `maximum` to both sides, and exact
    /// zeros are common in a convolution whose zero biases follow a ReLU).
    /// A product, unlike a select, carries a NaN gradient through, so the
    /// divergence check sees it.
    pub(crate) fn grad_from_output(
        self,
        y: &candle_core::Tensor,
        g: &candle_core::Tensor,
    ) -> candle_core::Result<candle_core::Tensor> {
        // Detached, so that the gradient records no ops back through the
        // forward pass (and keeps none of it alive).
        let y = &y.detach();
        let slope = match self {
            // `sign(y)` is 1 where `y > 0`: a ReLU's `y` is never negative.
            Activation::Relu => y.sign()?,
            // A leaky one's is: `relu` drops the -1s.
            Activation::LeakyRelu(s) => y.sign()?.relu()?.affine(1.0 - s as f64, s as f64)?,
            Activation::Tanh => y.sqr()?.affine(-1.0, 1.0)?,
            Activation::Linear => return Ok(g.clone()),
        };
        g.mul(&slope)
    }
}

/// A ReLU or a leaky one as one op on candle's own kernels, forward
/// [`Activation::on_storage`], backward [`Activation::grad_from_output`]:
/// where the composition `z * (z > 0)` took six tensors forward (a scalar
/// uploaded, broadcast, compared, converted, multiplied) and gave the
/// untracked mask a gradient backward.
struct Rectifier(Activation);

impl Rectifier {
    fn fwd<S: candle_core::backend::BackendStorage>(
        &self,
        s: &S,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(S, candle_core::Shape)> {
        match self.0.on_storage(s, l)? {
            Some(out) => Ok((out, l.shape().clone())),
            None => candle_core::bail!("a rectifier of {:?}", self.0),
        }
    }
}

impl candle_core::CustomOp1 for Rectifier {
    fn name(&self) -> &'static str {
        "ccqd-rectifier"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        self.fwd(s, l)
    }

    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, candle_core::Shape)> {
        self.fwd(s, l)
    }

    fn bwd(
        &self,
        _z: &candle_core::Tensor,
        y: &candle_core::Tensor,
        g: &candle_core::Tensor,
    ) -> candle_core::Result<Option<candle_core::Tensor>> {
        self.0.grad_from_output(y, g).map(Some)
    }
}

/// `g * s` wherever `y <= 0`, `g` elsewhere; compiled for AVX-512 / AVX2
/// and picked at run time, like `tanh_in_place`.
fn scale_where_not_positive(g: &[f32], y: &[f32], s: f32) -> Vec<f32> {
    #[inline(always)]
    fn body(g: &[f32], y: &[f32], s: f32) -> Vec<f32> {
        g.iter()
            .zip(y)
            .map(|(&g, &y)| g * if y > 0.0 { 1.0 } else { s })
            .collect()
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(g: &[f32], y: &[f32], s: f32) -> Vec<f32> {
            body(g, y, s)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(g: &[f32], y: &[f32], s: f32) -> Vec<f32> {
            body(g, y, s)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature the function is compiled for.
            return unsafe { avx512(g, y, s) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { avx2(g, y, s) };
        }
    }
    body(g, y, s)
}

/// `tanh`, to a few ulp, for one value: the protocol's own (shared with
/// policy inference everywhere).
pub use ccqd_schemas::nets::mlp::tanh;

/// `tanh` over a slice; compiled for AVX-512 / AVX2 and picked at run time.
pub fn tanh_in_place(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature the function is compiled for.
            return unsafe { tanh_avx512(x) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { tanh_avx2(x) };
        }
    }
    x.iter_mut().for_each(|v| *v = tanh(*v));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn tanh_avx512(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = tanh(*v));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tanh_avx2(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = tanh(*v));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_tanh_matches_libm() {
        let xs: Vec<f32> = (-20_000..=20_000).map(|i| i as f32 * 1e-3).collect();
        let mut got = xs.clone();
        tanh_in_place(&mut got);
        for (x, g) in xs.iter().zip(&got) {
            let want = x.tanh();
            assert!((g - want).abs() <= 2e-6, "tanh({x}) = {g}, libm {want}");
            assert_eq!(*g, tanh(*x), "the slice and scalar forms agree");
        }
        assert_eq!(tanh(0.0), 0.0);
        assert!(tanh(f32::INFINITY) <= 1.0 && tanh(-1e30) >= -1.0);
    }

    /// At exactly 0 (and either side) the candle-op path's gradient is the
    /// CPU kernels' (`grad`): the slope for `z <= 0`, as JAX's; and a NaN
    /// gradient from above stays NaN below, as there.
    #[test]
    fn the_candle_op_path_has_the_cpus_gradient_at_zero() {
        let z = [-1.5f32, 0.0, 2.0];
        for act in [
            Activation::Relu,
            Activation::LeakyRelu(0.01),
            Activation::Tanh,
        ] {
            let x = candle_core::Var::new(&z, &candle_core::Device::Cpu).unwrap();
            let y = act.apply_tensor(x.as_tensor()).unwrap();
            let got = y.sum_all().unwrap().backward().unwrap();
            let got = got.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
            let mut out = z.to_vec();
            act.apply(&mut out);
            for (v, o) in y.to_vec1::<f32>().unwrap().iter().zip(&out) {
                assert!((v - o).abs() < 1e-6, "{act:?}: {v} vs {o}");
            }
            let want = act.grad(&[1.0; 3], &out);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() < 1e-6, "{act:?}: {got:?} vs {want:?}");
            }
            let nan = candle_core::Tensor::new(&[f32::NAN; 3], &candle_core::Device::Cpu).unwrap();
            let y = act.apply_tensor(x.as_tensor()).unwrap();
            let g = (y * nan).unwrap().sum_all().unwrap().backward().unwrap();
            let g = g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
            assert!(g.iter().all(|v| v.is_nan()), "{act:?}: {g:?}");
            assert!(act.grad(&[f32::NAN; 3], &out).iter().all(|v| v.is_nan()));
        }
    }

    /// The candle-op ReLUs give [`Activation::apply`]'s values, NaN and
    /// exact zeros included, on a strided input too.
    #[test]
    fn the_candle_op_rectifiers_are_the_cpus() {
        let z = [-3.5f32, -0.0, 0.0, 1e-30, 2.0, f32::NAN, -1e-30, 7.25];
        let dev = candle_core::Device::Cpu;
        let x = candle_core::Tensor::new(&z, &dev).unwrap();
        // The same values through a transposed view, and back.
        let strided = x.reshape((4, 2)).unwrap().t().unwrap();
        for act in [Activation::Relu, Activation::LeakyRelu(0.01)] {
            let mut want = z.to_vec();
            act.apply(&mut want);
            let on_view = act.apply_tensor(&strided).unwrap().t().unwrap();
            for y in [
                act.apply_tensor(&x).unwrap(),
                on_view.flatten_all().unwrap(),
            ] {
                let got = y.to_vec1::<f32>().unwrap();
                for (g, w) in got.iter().zip(&want) {
                    assert!(
                        g == w || (g.is_nan() && w.is_nan()),
                        "{act:?}: {got:?} vs {want:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn derivatives_from_outputs_match_finite_differences() {
        for act in [
            Activation::Tanh,
            Activation::Relu,
            Activation::LeakyRelu(0.01),
            Activation::Linear,
        ] {
            for &z in &[-1.3f32, -0.2, 0.4, 2.1] {
                let f = |z: f32| {
                    let mut v = [z];
                    act.apply(&mut v);
                    v[0]
                };
                let h = 1e-3;
                let fd = (f(z + h) - f(z - h)) / (2.0 * h);
                let d = act.grad(&[1.0], &[f(z)]);
                assert!((d[0] - fd).abs() < 1e-3, "{act:?} at {z}: {} vs {fd}", d[0]);
            }
        }
    }
}

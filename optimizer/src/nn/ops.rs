//! The products every network here is made of, as candle ops with their
//! backward passes: [`matmul`] (`a b`) and [`dense`] (`act(x W + b)`).
//!
//! On the CPU both are custom ops over the `gemm` crate called with no
//! internal threads (see the module docs of [`super`] for why), `dense` with the bias
//! written first, the product accumulated onto it and the activation
//! applied in place: one output buffer per layer and pass. Their backward
//! passes skip the gradients of inputs that nothing differentiates (a frozen
//! critic's weights, the observations), which candle's own matmul would
//! compute anyway. On other devices the same functions run candle's own
//! kernels: `matmul` is [`batched_matmul`] and `dense` is
//! [`dense_on_backend`], custom ops only for that same kind of backward
//! pass. Callers never choose: the tensor's device does, and `tests`
//! checks that both give the same values and gradients.
//!
//! Shapes: `a [m, k]`, `b [k, n]`, `x [batch, in]`, `w [in, out]` (the
//! protocol's layout), `bias [out]`; any strides (transposed and narrowed
//! views are read in place).
//!
//! Beside them: [`cat_columns`] (a critic's `[s, a]`, with gradients only
//! for tracked inputs); on candle's own kernels, on the CPU or CUDA, each
//! one autograd node with gradients only for tracked inputs, the stacked
//! networks' [`batched_matmul`], [`add_bias`], [`bias_act`],
//! [`dense_on_backend`], [`cat_last`] (`[s, a]`) and [`masked_square_sum`]
//! (the critics' loss); [`cat`] (candle's, its copies counted); and
//! [`time_products`] (the products alone, for benches).

use candle_core::backend::{BackendDevice, BackendStorage};
use candle_core::{
    CpuStorage, CudaStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor,
};

use super::activation::Activation;

/// `a @ b`: `a [m, k]`, `b [k, n]` -> `[m, n]`.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.device().is_cpu() {
        a.apply_op2(b, MatMul)
    } else {
        batched_matmul(a, b)
    }
}

/// `a @ b` per leading index (`a [.., m, k]`, `b [.., k, n]`, the leading
/// dims equal) on candle's own kernels, on the CPU or CUDA: candle's `matmul`,
/// the same values, but with [`matmul`]'s backward pass, which gives a
/// gradient only to the inputs autograd tracks. Candle's own computes both
/// (a product, and an accumulation into zeros, each) even for a frozen
/// network's weights or the observations. The stacked networks' product.
pub fn batched_matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    match a.elem_count() == 0 || b.elem_count() == 0 {
        // Candle's zeros (or its error) for an empty product.
        true => a.matmul(b),
        false => a.apply_op2(b, BackendMatMul),
    }
}

/// The `CustomOp2` of `$op`, an op on candle's own kernels: its forward is
/// `$op::fwd`, generic over the backend storages (the CPU's and CUDA's), its
/// backward `$op::grads`.
macro_rules! on_backend_kernels {
    ($op:ty, $name:literal) => {
        impl CustomOp2 for $op {
            fn name(&self) -> &'static str {
                $name
            }

            fn cpu_fwd(
                &self,
                s1: &CpuStorage,
                l1: &Layout,
                s2: &CpuStorage,
                l2: &Layout,
            ) -> Result<(CpuStorage, Shape)> {
                self.fwd(s1, l1, s2, l2)
            }

            fn cuda_fwd(
                &self,
                s1: &CudaStorage,
                l1: &Layout,
                s2: &CudaStorage,
                l2: &Layout,
            ) -> Result<(CudaStorage, Shape)> {
                self.fwd(s1, l1, s2, l2)
            }

            fn bwd(
                &self,
                a: &Tensor,
                b: &Tensor,
                res: &Tensor,
                grad: &Tensor,
            ) -> Result<(Option<Tensor>, Option<Tensor>)> {
                self.grads(a, b, res, grad)
            }
        }
    };
}

/// [`on_backend_kernels!`] for a `CustomOp3`: its forward is `$op::fwd`
/// on the three (storage, layout) pairs, its backward `$op::grads`.
macro_rules! on_backend_kernels3 {
    ($op:ty, $name:literal) => {
        impl CustomOp3 for $op {
            fn name(&self) -> &'static str {
                $name
            }

            fn cpu_fwd(
                &self,
                s1: &CpuStorage,
                l1: &Layout,
                s2: &CpuStorage,
                l2: &Layout,
                s3: &CpuStorage,
                l3: &Layout,
            ) -> Result<(CpuStorage, Shape)> {
                self.fwd((s1, l1), (s2, l2), (s3, l3))
            }

            fn cuda_fwd(
                &self,
                s1: &CudaStorage,
                l1: &Layout,
                s2: &CudaStorage,
                l2: &Layout,
                s3: &CudaStorage,
                l3: &Layout,
            ) -> Result<(CudaStorage, Shape)> {
                self.fwd((s1, l1), (s2, l2), (s3, l3))
            }

            fn bwd(
                &self,
                a: &Tensor,
                b: &Tensor,
                c: &Tensor,
                res: &Tensor,
                grad: &Tensor,
            ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
                self.grads(a, b, c, res, grad)
            }
        }
    };
}

/// `x + b`, `b` (a layer's bias: `[.., 1, out]` or `[out]`) broadcast
/// over `x`'s rows (`[.., rows, out]`), on candle's own kernel, on the CPU
/// or CUDA: candle's `broadcast_add`, the same values, with a backward pass
/// that gives each input a gradient only where autograd tracks it, `b`'s
/// as one sum over its broadcast dims. Candle's accumulates both sides'
/// gradients into zeros and then sums the bias's, a frozen bias's
/// included. The stacked networks' bias.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    match x.elem_count() == 0 {
        // Candle's own (its kernels are not launched on nothing).
        true => x.broadcast_add(b),
        false => x.apply_op2(b, BiasAdd),
    }
}

/// Candle's broadcast add on its own kernels, as a custom op for its
/// backward pass.
struct BiasAdd;

impl BiasAdd {
    fn fwd<S: BackendStorage>(
        &self,
        s1: &S,
        l1: &Layout,
        s2: &S,
        l2: &Layout,
    ) -> Result<(S, Shape)> {
        if s1.dtype() != s2.dtype() {
            candle_core::bail!("bias add of {:?} and {:?}", s1.dtype(), s2.dtype());
        }
        let over_rows = l2.broadcast_as(l1.shape())?;
        Ok((
            s1.binary_impl::<candle_core::op::Add>(s2, l1, &over_rows)?,
            l1.shape().clone(),
        ))
    }

    /// `x`'s gradient is `grad`; `b`'s is `grad` summed over the dims `b`
    /// is broadcast along, as candle sums a broadcast's.
    fn grads(
        &self,
        x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((wants_grad(x).then(|| grad.clone()), bias_grad(b, grad)?))
    }
}

/// A broadcast bias's gradient, if autograd tracks it: `grad` summed over
/// the dims `b` is broadcast along, as candle sums a broadcast's.
fn bias_grad(b: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
    if !wants_grad(b) {
        return Ok(None);
    }
    let left = grad.rank() - b.rank();
    let dims: Vec<usize> = (0..grad.rank())
        .filter(|&d| d < left || (b.dims()[d - left] == 1 && grad.dims()[d] != 1))
        .collect();
    Ok(Some(grad.sum_keepdim(dims)?.reshape(b.shape())?))
}

on_backend_kernels!(BiasAdd, "ccqd-bias-add");

/// `act(z + b)`, [`add_bias`] and the activation on candle's own kernels
/// as one op for autograd, as [`dense_on_backend`] is with the product: a
/// layer whose product is made apart (a shared-suffix network's first).
pub fn bias_act(z: &Tensor, b: &Tensor, act: Activation) -> Result<Tensor> {
    match z.elem_count() == 0 {
        true => act.apply_tensor(&add_bias(z, b)?),
        false => z.apply_op2(b, BiasAct(act)),
    }
}

struct BiasAct(Activation);

impl BiasAct {
    fn fwd<S: BackendStorage>(
        &self,
        s1: &S,
        l1: &Layout,
        s2: &S,
        l2: &Layout,
    ) -> Result<(S, Shape)> {
        let (z, shape) = BiasAdd.fwd(s1, l1, s2, l2)?;
        match self.0.on_storage(&z, &Layout::contiguous(&shape))? {
            Some(y) => {
                super::count::more_kernels(1);
                Ok((y, shape))
            }
            None => Ok((z, shape)),
        }
    }

    fn grads(
        &self,
        z: &Tensor,
        b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dz = self.0.grad_from_output(y, grad)?;
        let db = bias_grad(b, &dz)?;
        Ok((wants_grad(z).then_some(dz), db))
    }
}

on_backend_kernels!(BiasAct, "ccqd-bias-act");

/// Candle's product on its own kernels, as a custom op for its backward pass.
struct BackendMatMul;

impl BackendMatMul {
    /// `(batch, m, n, k)` and the result's shape, as `Tensor::matmul` checks them.
    fn sizes(l1: &Layout, l2: &Layout) -> Result<((usize, usize, usize, usize), Shape)> {
        let (a, b) = (l1.dims(), l2.dims());
        let r = a.len();
        if r < 2 || b.len() != r || a[r - 1] != b[r - 2] || a[..r - 2] != b[..r - 2] {
            candle_core::bail!("matmul of {:?} by {:?}", l1.shape(), l2.shape());
        }
        let (m, k, n) = (a[r - 2], a[r - 1], b[r - 1]);
        let batch = a[..r - 2].iter().product();
        Ok(((batch, m, n, k), Shape::from(&a[..r - 2]).extend(&[m, n])))
    }

    fn fwd<S: BackendStorage>(
        &self,
        s1: &S,
        l1: &Layout,
        s2: &S,
        l2: &Layout,
    ) -> Result<(S, Shape)> {
        if s1.dtype() != s2.dtype() {
            candle_core::bail!("matmul of {:?} by {:?}", s1.dtype(), s2.dtype());
        }
        let (bmnk, shape) = Self::sizes(l1, l2)?;
        Ok((s1.matmul(s2, bmnk, l1, l2)?, shape))
    }

    /// Candle's formulas (`grad b^T`, `a^T grad`), each only where autograd
    /// needs it.
    fn grads(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let da = match wants_grad(a) {
            true => Some(grad.apply_op2_no_bwd(&b.t()?, self)?),
            false => None,
        };
        let db = match wants_grad(b) {
            true => Some(a.t()?.apply_op2_no_bwd(grad, self)?),
            false => None,
        };
        Ok((da, db))
    }
}

on_backend_kernels!(BackendMatMul, "ccqd-backend-matmul");

/// `act(x @ w + bias)`: `x [batch, in]`, `w [in, out]`, `bias [out]` -> `[batch, out]`.
pub fn dense(x: &Tensor, w: &Tensor, bias: &Tensor, act: Activation) -> Result<Tensor> {
    if x.device().is_cpu() {
        x.apply_op3(w, &bias.contiguous()?, Dense(act))
    } else {
        dense_on_backend(x, w, bias, act)
    }
}

/// `[a, b]` side by side: `a [rows, ka]`, `b [rows, kb]` -> `[rows, ka + kb]`
/// (a critic's `[s, a]`). Unlike `Tensor::cat`, whose backward pass gives
/// every input a gradient, it gives one only to inputs that autograd
/// tracks: the observations beside a policy's actions get none.
pub fn cat_columns(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.device().is_cpu() {
        a.apply_op2(b, CatColumns)
    } else {
        cat_last(a, b)
    }
}

/// `scale * sum(((x - y) * mask)^2)`, a scalar, `mask` broadcast to `x`'s
/// shape (as `y`'s): candle's `sub`, `broadcast_mul`, `sqr`, `sum_all` and
/// `affine` on its own kernels, the same values, as one op for autograd,
/// on the CPU or CUDA. Its backward pass is theirs in one, for `x` and `y`
/// only where autograd tracks them (the mask may not be tracked): as five
/// ops, candle's added the gradient of each intermediate into zeros, and
/// gave the untracked target and mask gradients too. The stacked critics'
/// regression loss.
pub fn masked_square_sum(x: &Tensor, y: &Tensor, mask: &Tensor, scale: f64) -> Result<Tensor> {
    match x.elem_count() == 0 {
        // Candle's own ops (its kernels are not launched on nothing).
        true => (x - y)?.broadcast_mul(mask)?.sqr()?.sum_all()? * scale,
        false => x.apply_op3(y, mask, MaskedSquareSum { scale }),
    }
}

struct MaskedSquareSum {
    scale: f64,
}

impl MaskedSquareSum {
    fn fwd<S: BackendStorage>(
        &self,
        (s1, l1): (&S, &Layout),
        (s2, l2): (&S, &Layout),
        (s3, l3): (&S, &Layout),
    ) -> Result<(S, Shape)> {
        use candle_core::op::{Mul, Sqr, Sub};
        let rank = l1.dims().len();
        if l1.shape() != l2.shape() || rank == 0 || s1.dtype() != s2.dtype() {
            candle_core::bail!(
                "a squared error of {:?} {:?} against {:?} {:?}",
                l1.shape(),
                s1.dtype(),
                l2.shape(),
                s2.dtype()
            );
        }
        let mask = l3.broadcast_as(l1.shape())?;
        let dense = Layout::contiguous(l1.shape());
        let d = s1.binary_impl::<Sub>(s2, l1, l2)?;
        let e = d.binary_impl::<Mul>(s3, &dense, &mask)?;
        let all: Vec<usize> = (0..rank).collect();
        let sum =
            e.unary_impl::<Sqr>(&dense)?
                .reduce_op(candle_core::op::ReduceOp::Sum, &dense, &all)?;
        let one = Layout::contiguous(vec![1; rank]);
        super::count::more_kernels(4);
        Ok((sum.affine(&one, self.scale, 0.0)?, Shape::from(())))
    }

    /// Candle's chain rule through the five ops, in its order:
    /// `2 * ((x - y) * mask * (scale * grad)) * mask`.
    fn grads(
        &self,
        x: &Tensor,
        y: &Tensor,
        mask: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if wants_grad(mask) {
            candle_core::bail!("a squared error's mask has no gradient here");
        }
        if !wants_grad(x) && !wants_grad(y) {
            return Ok((None, None, None));
        }
        let e = (x - y)?.broadcast_mul(mask)?;
        let dx = e
            .broadcast_mul(&grad.affine(self.scale, 0.0)?)?
            .affine(2.0, 0.0)?
            .broadcast_mul(mask)?;
        let dy = wants_grad(y).then(|| dx.neg()).transpose()?;
        Ok((wants_grad(x).then_some(dx), dy, None))
    }
}

on_backend_kernels3!(MaskedSquareSum, "ccqd-masked-square-sum");

/// `Tensor::cat`, its copies counted: candle makes one tensor and, on the
/// CPU or CUDA, runs one copy per input ([`super::count`]).
pub fn cat<A: AsRef<Tensor>>(args: &[A], dim: usize) -> Result<Tensor> {
    super::count::more_kernels(args.len().saturating_sub(1));
    Tensor::cat(args, dim)
}

/// `[a, b]` along the last dim (`a [.., ka]`, `b [.., kb]`, the leading
/// dims equal) on candle's own kernels, on the CPU or CUDA: `Tensor::cat`'s
/// values and copies (one `copy2d` each, after a copy to contiguous of an
/// input that is a strided view), with [`cat_columns`]'s backward
/// pass, a gradient only for the inputs autograd tracks. Candle's gives the
/// observations beside a policy's actions one too, accumulated into zeros.
/// The stacked critics' `[s, a]`.
pub fn cat_last(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.contiguous()?.apply_op2(&b.contiguous()?, BackendCatLast)
}

/// Candle's concatenation on its own kernels, as a custom op for its
/// backward pass.
struct BackendCatLast;

impl BackendCatLast {
    fn fwd<S>(&self, s1: &S, l1: &Layout, s2: &S, l2: &Layout) -> Result<(S, Shape)>
    where
        S: BackendStorage,
        S::Device: BackendDevice<Storage = S>,
    {
        let (a, b) = (l1.dims(), l2.dims());
        let r = a.len();
        if s1.dtype() != s2.dtype()
            || r == 0
            || b.len() != r
            || a[..r - 1] != b[..r - 1]
            || !l1.is_contiguous()
            || !l2.is_contiguous()
        {
            candle_core::bail!(
                "cat of {:?} {:?} and {:?} {:?} along the last dim",
                l1.shape(),
                s1.dtype(),
                l2.shape(),
                s2.dtype()
            );
        }
        let (ka, kb, rows) = (a[r - 1], b[r - 1], a[..r - 1].iter().product::<usize>());
        let shape = Shape::from(&a[..r - 1]).extend(&[ka + kb]);
        // SAFETY: the two copies below write every value of it.
        let mut out = unsafe { s1.device().alloc_uninit(&shape, s1.dtype())? };
        s1.copy2d(&mut out, rows, ka, ka, ka + kb, l1.start_offset(), 0)?;
        s2.copy2d(&mut out, rows, kb, kb, ka + kb, l2.start_offset(), ka)?;
        super::count::more_kernels(1);
        Ok((out, shape))
    }

    fn grads(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (last, ka) = (grad.rank() - 1, a.dim(candle_core::D::Minus1)?);
        let da = match wants_grad(a) {
            true => Some(grad.narrow(last, 0, ka)?),
            false => None,
        };
        let db = match wants_grad(b) {
            true => Some(grad.narrow(last, ka, b.dim(candle_core::D::Minus1)?)?),
            false => None,
        };
        Ok((da, db))
    }
}

on_backend_kernels!(BackendCatLast, "ccqd-backend-cat-last");

struct CatColumns;

impl CustomOp2 for CatColumns {
    fn name(&self) -> &'static str {
        "ccqd-cat-columns"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (view(s1, l1, "cat")?, view(s2, l2, "cat")?);
        if a.rows != b.rows {
            candle_core::bail!(
                "cat: [{}, {}] beside [{}, {}]",
                a.rows,
                a.cols,
                b.rows,
                b.cols
            );
        }
        let mut out = Vec::with_capacity(a.rows * (a.cols + b.cols));
        for r in 0..a.rows {
            for v in [&a, &b] {
                out.extend((0..v.cols).map(|c| v.data[r * v.rs + c * v.cs]));
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((a.rows, a.cols + b.cols))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let ka = a.dim(1)?;
        let da = match wants_grad(a) {
            true => Some(grad.narrow(1, 0, ka)?),
            false => None,
        };
        let db = match wants_grad(b) {
            true => Some(grad.narrow(1, ka, b.dim(1)?)?),
            false => None,
        };
        Ok((da, db))
    }
}

/// `act(x @ w + b)` per leading index (`x [.., m, k]`, `w [.., k, n]`, `b`
/// as [`add_bias`] takes it) on candle's own kernels, on the CPU or CUDA:
/// [`batched_matmul`], [`add_bias`] and the activation
/// ([`Activation::on_storage`]), the same kernels and values, as one op for
/// autograd. Its backward pass is theirs in one: the activation's slope
/// from the output, then the gradients of the tracked inputs only. As
/// three ops, candle's backward pass also added each of the two
/// intermediate gradients into a fresh tensor of zeros, and detached each.
/// The stacked layers' pass.
pub fn dense_on_backend(x: &Tensor, w: &Tensor, b: &Tensor, act: Activation) -> Result<Tensor> {
    match x.elem_count() == 0 || w.elem_count() == 0 {
        // Candle's zeros (or its error) for an empty product, and its ops after.
        true => act.apply_tensor(&x.matmul(w)?.broadcast_add(b)?),
        false => x.apply_op3(w, b, BackendDense(act)),
    }
}

/// A dense layer on candle's own kernels, as a custom op for its backward pass.
struct BackendDense(Activation);

impl BackendDense {
    fn fwd<S: BackendStorage>(
        &self,
        (s1, l1): (&S, &Layout),
        (s2, l2): (&S, &Layout),
        (s3, l3): (&S, &Layout),
    ) -> Result<(S, Shape)> {
        let (z, shape) = BackendMatMul.fwd(s1, l1, s2, l2)?;
        let zl = Layout::contiguous(&shape);
        let (z, _) = BiasAdd.fwd(&z, &zl, s3, l3)?;
        super::count::more_kernels(1);
        match self.0.on_storage(&z, &zl)? {
            Some(y) => {
                super::count::more_kernels(1);
                Ok((y, shape))
            }
            None => Ok((z, shape)),
        }
    }

    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dz = self.0.grad_from_output(y, grad)?;
        let (dx, dw) = BackendMatMul.grads(x, w, y, &dz)?;
        Ok((dx, dw, bias_grad(b, &dz)?))
    }
}

on_backend_kernels3!(BackendDense, "ccqd-backend-dense");

/// A 2-D view of an f32 CPU storage: (data from the view's first element,
/// rows, cols, row stride, column stride).
struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// A row-major `[rows, cols]` matrix.
    fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert!(data.len() >= rows * cols, "a view past its data");
        View {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose, read in place.
    fn t(&self) -> View<'a> {
        View {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
}

fn view<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<View<'a>> {
    let CpuStorage::F32(data) = s else {
        candle_core::bail!("{what}: the networks are f32");
    };
    let (rows, cols) = l.shape().dims2()?;
    let (rs, cs) = (l.stride()[0], l.stride()[1]);
    let data = &data[l.start_offset()..];
    let last = if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + (cols - 1) * cs + 1
    };
    if last > data.len() {
        candle_core::bail!("{what}: the layout reaches past its storage");
    }
    Ok(View {
        data,
        rows,
        cols,
        rs,
        cs,
    })
}

/// `c (+)= a @ b` on one thread; `c` is row-major `[a.rows, b.cols]`.
fn gemm_into(c: &mut [f32], a: &View, b: &View, accumulate: bool) {
    assert_eq!(b.rows, a.cols, "inner dimensions");
    assert_eq!(c.len(), a.rows * b.cols, "output size");
    if a.cols == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return;
    }
    // SAFETY: `c` is a unique borrow of exactly rows * cols values (asserted).
    unsafe { gemm_raw(c.as_mut_ptr(), a, b, accumulate) }
}

/// # Safety
/// `c` points to `a.rows * b.cols` writable f32 (readable too with
/// `accumulate`), not aliasing `a` or `b`; `a.cols == b.rows > 0`.
unsafe fn gemm_raw(c: *mut f32, a: &View, b: &View, accumulate: bool) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if m == 0 || n == 0 {
        return;
    }
    // Column-major views are the transposes the backward passes read.
    super::count::product(super::count::Product {
        m,
        k,
        n,
        a_transposed: a.rs == 1 && a.cs != 1,
        b_transposed: b.rs == 1 && b.cs != 1,
        accumulate,
    });
    // SAFETY: every `View` is made by `view` or `View::rows`, which check
    // that each (row, col) lies in its slice (`t` keeps the extent); the
    // caller vouches for `c`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The seconds of `reps` products of `p`'s shape and operand layouts on
/// the calling thread, as the networks' products run (gemm on one
/// thread), on operands of their own made before the clock starts: for
/// benches that time the products alone.
pub fn time_products(p: &super::count::Product, reps: usize) -> f64 {
    let (m, k, n) = (p.m, p.k, p.n);
    let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let (a, b) = (
        layout(&a, m, k, p.a_transposed),
        layout(&b, k, n, p.b_transposed),
    );
    let mut c = vec![0.0f32; m * n];
    let t = std::time::Instant::now();
    for _ in 0..reps {
        gemm_into(&mut c, &a, &b, p.accumulate);
    }
    std::hint::black_box(&c);
    t.elapsed().as_secs_f64()
}

/// A `[rows, cols]` operand over `data`: row-major, or (`transposed`) the
/// column-major view of a row-major transpose, as backward passes read.
fn layout(data: &[f32], rows: usize, cols: usize, transposed: bool) -> View<'_> {
    match transposed {
        false => View::rows(data, rows, cols),
        true => View::rows(data, cols, rows).t(),
    }
}

/// `a @ b` into a new row-major vector, written once (no zero fill first:
/// a tenth of a PG step was memset before).
fn product(a: &View, b: &View) -> Vec<f32> {
    let n = a.rows * b.cols;
    if a.cols == 0 {
        return vec![0.0; n];
    }
    let mut c: Vec<f32> = Vec::with_capacity(n);
    // SAFETY: with k = a.cols > 0 and no accumulation, gemm writes every one
    // of the m * n outputs without reading them, so all `n` values are
    // initialised when the length is set. Shapes are checked by the caller
    // (`a.cols == b.rows`) and extents by `view`.
    unsafe {
        gemm_raw(c.as_mut_ptr(), a, b, false);
        c.set_len(n);
    }
    c
}

/// The two operands of a product, their inner dimensions checked.
fn operands<'a>(
    s1: &'a CpuStorage,
    l1: &Layout,
    s2: &'a CpuStorage,
    l2: &Layout,
    what: &str,
) -> Result<(View<'a>, View<'a>)> {
    let (a, b) = (view(s1, l1, what)?, view(s2, l2, what)?);
    if a.cols != b.rows {
        candle_core::bail!(
            "{what}: [{}, {}] @ [{}, {}]",
            a.rows,
            a.cols,
            b.rows,
            b.cols
        );
    }
    Ok((a, b))
}

/// `(dL/da, dL/db)` of `c = a @ b` from `grad = dL/dc`, each only where
/// autograd needs it.
fn product_grads(
    a: &Tensor,
    b: &Tensor,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let da = match wants_grad(a) {
        true => Some(grad.apply_op2_no_bwd(&b.t()?, &MatMul)?),
        false => None,
    };
    let db = match wants_grad(b) {
        true => Some(a.t()?.apply_op2_no_bwd(grad, &MatMul)?),
        false => None,
    };
    Ok((da, db))
}

/// Whether autograd needs a gradient for `t`.
fn wants_grad(t: &Tensor) -> bool {
    t.track_op()
}

struct MatMul;

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "ccqd-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = operands(s1, l1, s2, l2, "matmul")?;
        Ok((
            CpuStorage::F32(product(&a, &b)),
            Shape::from((a.rows, b.cols)),
        ))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        product_grads(a, b, grad)
    }
}

struct Dense(Activation);

impl CustomOp3 for Dense {
    fn name(&self) -> &'static str {
        "ccqd-dense"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w) = operands(s1, l1, s2, l2, "dense")?;
        let (CpuStorage::F32(b), Some((lo, hi))) = (s3, l3.contiguous_offsets()) else {
            candle_core::bail!("dense: the bias must be a contiguous f32 vector");
        };
        let bias = &b[lo..hi];
        if bias.len() != w.cols {
            candle_core::bail!("dense: bias of {} for {} outputs", bias.len(), w.cols);
        }
        let mut y = Vec::with_capacity(x.rows * w.cols);
        for _ in 0..x.rows {
            y.extend_from_slice(bias);
        }
        gemm_into(&mut y, &x, &w, true);
        self.0.apply(&mut y);
        Ok((CpuStorage::F32(y), Shape::from((x.rows, w.cols))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // dL/dz = dL/dy * act'(z), the derivative read from the output y.
        let dz = match self.0 {
            Activation::Linear => grad.contiguous()?,
            act => grad
                .contiguous()?
                .apply_op2_no_bwd(res, &ActivationGrad(act))?,
        };
        let (dx, dw) = product_grads(x, w, &dz)?;
        let db = match wants_grad(bias) {
            true => Some(dz.apply_op1_no_bwd(&ColumnSums)?.reshape(bias.shape())?),
            false => None,
        };
        Ok((dx, dw, db))
    }
}

/// `[rows, cols] -> [cols]`, the sum of the rows: a bias gradient. candle's
/// own sum over dimension 0 walks the matrix column by column, a strided
/// scalar loop that took a fifth of a PG step (perf); this adds row by row.
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "ccqd-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (rows, cols) = l.shape().dims2()?;
        let (CpuStorage::F32(v), Some((a, b))) = (s, l.contiguous_offsets()) else {
            candle_core::bail!("column sums: a contiguous f32 matrix is required");
        };
        let mut sums = vec![0.0f32; cols];
        for row in v[a..b].chunks_exact(cols.max(1)).take(rows) {
            sums.iter_mut().zip(row).for_each(|(s, x)| *s += x);
        }
        Ok((CpuStorage::F32(sums), Shape::from(cols)))
    }
}

/// `grad * act'(z)` from `grad` and the activation's output `y = act(z)`.
struct ActivationGrad(Activation);

impl CustomOp2 for ActivationGrad {
    fn name(&self) -> &'static str {
        "ccqd-activation-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(g), CpuStorage::F32(y)) = (s1, s2) else {
            candle_core::bail!("activation gradient: f32 only");
        };
        let (Some((g0, g1)), Some((y0, y1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("activation gradient: contiguous tensors only");
        };
        if l1.shape() != l2.shape() {
            candle_core::bail!("activation gradient: {:?} vs {:?}", l1.shape(), l2.shape());
        }
        let d = self.0.grad(&g[g0..g1], &y[y0..y1]);
        Ok((CpuStorage::F32(d), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// A tensor's values, flat.
    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// Two members' [`tensor`]s as a stack `[2, rows, cols]`.
    fn pair(rows: usize, cols: usize, k: f32) -> Tensor {
        Tensor::stack(&[tensor(rows, cols, k), tensor(rows, cols, k + 0.1)], 0).unwrap()
    }

    fn tensor(rows: usize, cols: usize, k: f32) -> Tensor {
        let v: Vec<f32> = (0..rows * cols)
            .map(|i| ((i as f32 + 1.0) * 0.37 + k).sin())
            .collect();
        Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()
    }

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let (a, b) = (
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
        }
    }

    #[test]
    fn matmul_matches_candle_on_plain_transposed_and_narrowed_views() {
        let a = tensor(5, 7, 0.1);
        let b = tensor(7, 3, 0.2);
        close(&matmul(&a, &b).unwrap(), &a.matmul(&b).unwrap(), 1e-6);
        let (at, bt) = (a.t().unwrap().contiguous().unwrap(), tensor(3, 7, 0.3));
        close(
            &matmul(&at.t().unwrap(), &bt.t().unwrap()).unwrap(),
            &a.matmul(&bt.t().unwrap().contiguous().unwrap()).unwrap(),
            1e-6,
        );
        let wide = tensor(9, 3, 0.4);
        let rows = wide.narrow(0, 2, 7).unwrap();
        close(
            &matmul(&a, &rows).unwrap(),
            &a.matmul(&rows.contiguous().unwrap()).unwrap(),
            1e-6,
        );
    }

    /// The fused CPU op and candle's own ops agree on the output and on
    /// every gradient, for every activation; inputs that are not variables
    /// get no gradient from the fused op.
    #[test]
    fn fused_dense_matches_the_composed_ops_with_gradients() {
        for act in [
            Activation::Tanh,
            Activation::Relu,
            Activation::LeakyRelu(0.01),
            Activation::Linear,
        ] {
            let x = Var::from_tensor(&tensor(6, 4, 0.5)).unwrap();
            let w = Var::from_tensor(&tensor(4, 3, 0.6)).unwrap();
            let b = Var::from_tensor(&tensor(1, 3, 0.7).flatten_all().unwrap()).unwrap();
            let weights = tensor(6, 3, 0.8);
            let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
            let fused = dense(&x, &w, &b, act).unwrap();
            let composed = dense_on_backend(&x, &w, &b, act).unwrap();
            // tanh: the protocol's approximation against libm's, a few ulp apart.
            close(&fused, &composed, 1e-5);
            let (gf, gc) = (
                loss(fused).backward().unwrap(),
                loss(composed).backward().unwrap(),
            );
            for v in [&x, &w, &b] {
                close(gf.get(v).unwrap(), gc.get(v).unwrap(), 1e-5);
            }
            let w_frozen = w.as_detached_tensor();
            let g = loss(dense(&x, &w_frozen, &b, act).unwrap())
                .backward()
                .unwrap();
            assert!(g.get(&w_frozen).is_none(), "no gradient for a constant");
            assert!(g.get(&x).is_some());
        }
    }

    /// `batched_matmul` is candle's `matmul`, bit for bit, on stacked and
    /// plain operands, and so are the gradients it gives; an input autograd
    /// does not track gets none, and mismatched shapes are an error.
    #[test]
    fn batched_matmul_is_candles_product_with_gradients_only_where_tracked() {
        let stacked = |rows: usize, cols: usize, k: f32| {
            let t: Vec<Tensor> = (0..3).map(|i| tensor(rows, cols, k + i as f32)).collect();
            Tensor::stack(&t, 0).unwrap()
        };
        for (a, b) in [
            (stacked(5, 4, 0.1), stacked(4, 2, 0.2)),
            (tensor(5, 4, 0.1), tensor(4, 2, 0.2)),
        ] {
            let (a, b) = (Var::from_tensor(&a).unwrap(), Var::from_tensor(&b).unwrap());
            let ours = batched_matmul(&a, &b).unwrap();
            let theirs = a.matmul(&b).unwrap();
            assert_eq!(values(&ours), values(&theirs));
            let weights = ours.rand_like(0.0, 1.0).unwrap();
            let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
            let (g, h) = (
                loss(ours).backward().unwrap(),
                loss(theirs).backward().unwrap(),
            );
            for v in [&a, &b] {
                assert_eq!(values(g.get(v).unwrap()), values(h.get(v).unwrap()));
            }
            // A constant on either side gets no gradient (candle's gives it
            // one), and the other side's is candle's.
            for (x, y) in [
                (a.as_tensor().clone(), b.as_detached_tensor()),
                (a.as_detached_tensor(), b.as_tensor().clone()),
            ] {
                let (tracked, constant) = match x.track_op() {
                    true => (&x, &y),
                    false => (&y, &x),
                };
                let g = loss(batched_matmul(&x, &y).unwrap()).backward().unwrap();
                let h = loss(x.matmul(&y).unwrap()).backward().unwrap();
                assert!(g.get(constant).is_none() && h.get(constant).is_some());
                assert_eq!(
                    values(g.get(tracked).unwrap()),
                    values(h.get(tracked).unwrap())
                );
            }
        }
        assert!(batched_matmul(&stacked(5, 4, 0.1), &stacked(3, 2, 0.2)).is_err());
        assert!(batched_matmul(&stacked(5, 4, 0.1), &tensor(4, 2, 0.2)).is_err());
    }

    /// `add_bias` is candle's `broadcast_add`, bit for bit, on stacked and
    /// plain layers, values and gradients; a constant on either side gets
    /// no gradient, and a bias that does not broadcast is an error.
    #[test]
    fn add_bias_is_candles_broadcast_add_with_gradients_only_where_tracked() {
        let stacked = Tensor::stack(&[tensor(5, 3, 0.1), tensor(5, 3, 0.2)], 0).unwrap();
        let stacked_bias = Tensor::stack(&[tensor(1, 3, 0.3), tensor(1, 3, 0.4)], 0).unwrap();
        let plain_bias = tensor(1, 3, 0.5).flatten_all().unwrap();
        for (x, b) in [(stacked, stacked_bias), (tensor(5, 3, 0.6), plain_bias)] {
            let (x, b) = (Var::from_tensor(&x).unwrap(), Var::from_tensor(&b).unwrap());
            let weights = x.rand_like(0.0, 1.0).unwrap();
            let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
            let (ours, theirs) = (add_bias(&x, &b).unwrap(), x.broadcast_add(&b).unwrap());
            assert_eq!(values(&ours), values(&theirs));
            let (g, h) = (
                loss(ours).backward().unwrap(),
                loss(theirs).backward().unwrap(),
            );
            for v in [&x, &b] {
                assert_eq!(values(g.get(v).unwrap()), values(h.get(v).unwrap()));
            }
            for frozen_bias in [true, false] {
                let (xs, bs) = match frozen_bias {
                    true => (x.as_tensor().clone(), b.as_detached_tensor()),
                    false => (x.as_detached_tensor(), b.as_tensor().clone()),
                };
                let (tracked, constant) = match frozen_bias {
                    true => (&xs, &bs),
                    false => (&bs, &xs),
                };
                let g = loss(add_bias(&xs, &bs).unwrap()).backward().unwrap();
                let h = loss(xs.broadcast_add(&bs).unwrap()).backward().unwrap();
                assert!(g.get(constant).is_none(), "no gradient for a constant");
                assert_eq!(
                    values(g.get(tracked).unwrap()),
                    values(h.get(tracked).unwrap())
                );
            }
        }
        assert!(add_bias(&tensor(5, 3, 0.1), &tensor(1, 2, 0.2)).is_err());
    }

    /// `dense_on_backend` is `batched_matmul`, `add_bias` and the
    /// activation one after the other: the same values and gradients (a
    /// zero's sign aside: candle adds each first gradient into +0), for
    /// every activation, stacked with `[n, 1, out]` biases and plain with
    /// `[out]`, on a transposed weight too; with the weights or the input
    /// constant, those get no gradient.
    #[test]
    fn dense_on_backend_is_the_three_ops_with_gradients_only_where_tracked() {
        // The third case's weights are read through a transposed view of
        // its variable (a variable made from a view would be a copy).
        let cases = [
            (pair(5, 3, 0.1), pair(3, 4, 0.2), pair(1, 4, 0.3), false),
            (
                tensor(5, 3, 0.4),
                tensor(3, 4, 0.5),
                tensor(1, 4, 0.6).flatten_all().unwrap(),
                false,
            ),
            (
                tensor(5, 3, 0.7),
                tensor(4, 3, 0.8),
                tensor(1, 4, 0.9).flatten_all().unwrap(),
                true,
            ),
        ];
        let acts = [
            Activation::Relu,
            Activation::LeakyRelu(0.01),
            Activation::Tanh,
            Activation::Linear,
        ];
        for (x, w, b, transposed) in cases {
            let vars = [&x, &w, &b].map(|t| Var::from_tensor(t).unwrap());
            let [xv, wv, bv] = vars.each_ref().map(|v| v.as_tensor().clone());
            let view = |w: &Tensor| match transposed {
                true => w.t().unwrap(),
                false => w.clone(),
            };
            assert_eq!(view(&wv).is_contiguous(), !transposed);
            for act in acts {
                let (x, w, b) = (xv.clone(), view(&wv), bv.clone());
                let theirs = act
                    .apply_tensor(&add_bias(&batched_matmul(&x, &w).unwrap(), &b).unwrap())
                    .unwrap();
                let ours = dense_on_backend(&x, &w, &b, act).unwrap();
                assert_eq!(values(&ours), values(&theirs), "{act:?}");
                let weights = theirs.rand_like(0.0, 1.0).unwrap();
                let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
                let (g, h) = (
                    loss(ours).backward().unwrap(),
                    loss(theirs).backward().unwrap(),
                );
                for t in [&xv, &wv, &bv] {
                    assert_eq!(
                        values(g.get(t).unwrap()),
                        values(h.get(t).unwrap()),
                        "{act:?}"
                    );
                }
                // A frozen layer (only the input tracked), then a constant input.
                for frozen in [true, false] {
                    let (x, w0, b) = match frozen {
                        true => (xv.clone(), wv.detach(), bv.detach()),
                        false => (xv.detach(), wv.clone(), bv.clone()),
                    };
                    let w = view(&w0);
                    let g = loss(dense_on_backend(&x, &w, &b, act).unwrap())
                        .backward()
                        .unwrap();
                    let (tracked, constants) = match frozen {
                        true => (vec![&x], vec![&w, &b]),
                        false => (vec![&w0, &b], vec![&x]),
                    };
                    for t in constants {
                        assert!(g.get(t).is_none(), "{act:?}: no gradient for a constant");
                    }
                    for t in tracked {
                        assert!(g.get(t).is_some(), "{act:?}");
                    }
                }
            }
        }
        assert!(dense_on_backend(
            &tensor(5, 3, 0.1),
            &tensor(4, 2, 0.2),
            &tensor(1, 2, 0.3),
            Activation::Relu
        )
        .is_err());
    }

    /// `bias_act` is `add_bias` then the activation: the same values and
    /// gradients (a zero's sign aside), for every activation, stacked and
    /// plain; a constant bias gets no gradient.
    #[test]
    fn bias_act_is_add_bias_then_the_activation() {
        let cases = [
            (pair(5, 4, 0.1), pair(1, 4, 0.3)),
            (tensor(5, 4, 0.4), tensor(1, 4, 0.6).flatten_all().unwrap()),
        ];
        for (z, b) in cases {
            let (z, b) = (Var::from_tensor(&z).unwrap(), Var::from_tensor(&b).unwrap());
            for act in [
                Activation::Relu,
                Activation::LeakyRelu(0.01),
                Activation::Tanh,
                Activation::Linear,
            ] {
                let ours = bias_act(&z, &b, act).unwrap();
                let theirs = act.apply_tensor(&add_bias(&z, &b).unwrap()).unwrap();
                assert_eq!(values(&ours), values(&theirs), "{act:?}");
                let weights = theirs.rand_like(0.0, 1.0).unwrap();
                let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
                let (g, h) = (
                    loss(ours).backward().unwrap(),
                    loss(theirs).backward().unwrap(),
                );
                for v in [&z, &b] {
                    assert_eq!(values(g.get(v).unwrap()), values(h.get(v).unwrap()));
                }
                let frozen = b.as_detached_tensor();
                let g = loss(bias_act(&z, &frozen, act).unwrap())
                    .backward()
                    .unwrap();
                assert!(g.get(&frozen).is_none() && g.get(&z).is_some(), "{act:?}");
            }
        }
    }

    /// `masked_square_sum` is the composition it stands for, value and
    /// gradients, with a mask per row or per member and row, and with `x`,
    /// `y` or both tracked; a tracked mask and mismatched shapes are errors.
    #[test]
    fn masked_square_sum_is_the_composition_with_gradients_only_where_tracked() {
        let three = |a: f32| Tensor::stack(&[tensor(5, 1, a), tensor(5, 1, a + 0.3)], 0).unwrap();
        let (x, y) = (
            Var::from_tensor(&three(0.1)).unwrap(),
            Var::from_tensor(&three(0.2)).unwrap(),
        );
        let row_mask = Tensor::new(&[[1f32], [0.0], [1.0], [1.0], [0.0]], &Device::Cpu).unwrap();
        let member_mask = Tensor::from_vec(
            vec![1f32, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0],
            (2, 5, 1),
            &Device::Cpu,
        )
        .unwrap();
        for mask in [row_mask, member_mask] {
            for (xt, yt) in [(true, false), (false, true), (true, true)] {
                let pick = |v: &Var, t: bool| match t {
                    true => v.as_tensor().clone(),
                    false => v.as_detached_tensor(),
                };
                let (a, b) = (pick(&x, xt), pick(&y, yt));
                let ours = masked_square_sum(&a, &b, &mask, 0.2).unwrap();
                let theirs = ((&a - &b)
                    .unwrap()
                    .broadcast_mul(&mask)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    / 5.0)
                    .unwrap();
                assert_eq!(ours.dims(), theirs.dims());
                assert_eq!(values(&ours), values(&theirs));
                let (g, h) = (ours.backward().unwrap(), theirs.backward().unwrap());
                for (t, tracked) in [(&a, xt), (&b, yt)] {
                    match tracked {
                        true => assert_eq!(values(g.get(t).unwrap()), values(h.get(t).unwrap())),
                        false => assert!(g.get(t).is_none(), "no gradient for a constant"),
                    }
                }
            }
        }
        let tracked_mask = Var::from_tensor(&three(0.5)).unwrap();
        let loss = masked_square_sum(&x, &y, &tracked_mask, 1.0).unwrap();
        assert!(loss.backward().is_err());
        assert!(masked_square_sum(&x, &tensor(5, 1, 0.1), &tensor(5, 1, 0.2), 1.0).is_err());
    }

    /// `cat_last` is `Tensor::cat` along the last dim, values and
    /// gradients, at rank 3 and 2 and on a transposed view; an input
    /// autograd does not track gets no gradient; mismatched leading dims
    /// are an error.
    #[test]
    fn cat_last_is_candles_cat_with_gradients_only_where_tracked() {
        // The third case's first input is a transposed view of its
        // variable (a variable made from a view would be a copy).
        let cases = [
            (pair(4, 3, 0.1), pair(4, 2, 0.2), false),
            (tensor(4, 3, 0.3), tensor(4, 2, 0.4), false),
            (tensor(3, 4, 0.5), tensor(4, 2, 0.6), true),
        ];
        for (a, b, transposed) in cases {
            let (av, bv) = (Var::from_tensor(&a).unwrap(), Var::from_tensor(&b).unwrap());
            let view = |t: Tensor| match transposed {
                true => t.t().unwrap(),
                false => t,
            };
            let (a, b) = (view(av.as_tensor().clone()), bv.as_tensor().clone());
            assert_eq!(a.is_contiguous(), !transposed);
            let theirs = Tensor::cat(&[&a, &b], a.rank() - 1).unwrap();
            let weights = theirs.rand_like(0.0, 1.0).unwrap();
            let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
            let ours = cat_last(&a, &b).unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            assert_eq!(values(&ours), values(&theirs));
            let (g, h) = (
                loss(ours).backward().unwrap(),
                loss(theirs).backward().unwrap(),
            );
            for v in [av.as_tensor(), bv.as_tensor()] {
                assert_eq!(values(g.get(v).unwrap()), values(h.get(v).unwrap()));
            }
            for frozen_a in [true, false] {
                let (at, bt) = match frozen_a {
                    true => (view(av.as_detached_tensor()), b.clone()),
                    false => (a.clone(), bv.as_detached_tensor()),
                };
                let (constant, tracked) = match frozen_a {
                    true => (&at, bv.as_tensor()),
                    false => (&bt, av.as_tensor()),
                };
                let g = loss(cat_last(&at, &bt).unwrap()).backward().unwrap();
                let h = loss(Tensor::cat(&[&at, &bt], at.rank() - 1).unwrap())
                    .backward()
                    .unwrap();
                assert!(g.get(constant).is_none(), "no gradient for a constant");
                assert_eq!(
                    values(g.get(tracked).unwrap()),
                    values(h.get(tracked).unwrap())
                );
            }
        }
        assert!(cat_last(&tensor(4, 3, 0.1), &tensor(5, 2, 0.2)).is_err());
        assert!(cat_last(&pair(4, 3, 0.1), &tensor(4, 2, 0.2)).is_err());
    }

    /// `cat_columns` is `Tensor::cat` on columns, values and gradients,
    /// on plain and transposed views; an input autograd does not track
    /// gets no gradient.
    #[test]
    fn cat_columns_matches_cat_and_leaves_constants_without_gradients() {
        let (obs, act) = (
            tensor(4, 3, 0.1),
            Var::from_tensor(&tensor(4, 2, 0.2)).unwrap(),
        );
        let weights = tensor(4, 5, 0.3);
        let loss = |y: Tensor| (y * &weights).unwrap().sum_all().unwrap();
        let ours = cat_columns(&obs, &act).unwrap();
        let theirs = Tensor::cat(&[&obs, act.as_tensor()], 1).unwrap();
        close(&ours, &theirs, 0.0);
        let (go, gt) = (
            loss(ours).backward().unwrap(),
            loss(theirs).backward().unwrap(),
        );
        close(go.get(&act).unwrap(), gt.get(&act).unwrap(), 0.0);
        assert!(go.get(&obs).is_none(), "no gradient for the constant");
        assert!(gt.get(&obs).is_some(), "which candle's cat gives it");
        let t = tensor(2, 4, 0.4).t().unwrap();
        close(
            &cat_columns(&t, &obs).unwrap(),
            &Tensor::cat(&[&t.contiguous().unwrap(), &obs], 1).unwrap(),
            0.0,
        );
        assert!(
            cat_columns(&obs, &tensor(3, 2, 0.0)).is_err(),
            "rows differ"
        );
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let (a, b) = (tensor(2, 3, 0.0), tensor(4, 2, 0.0));
        assert!(matmul(&a, &b).is_err());
        let bias = Tensor::zeros(5, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(dense(&a, &tensor(3, 2, 0.0), &bias, Activation::Relu).is_err());
    }
}

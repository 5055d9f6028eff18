//! Stacked networks: `n` MLPs of one architecture held as one `[n, P]`
//! tensor (row `i` is member `i`'s flat parameter vector, in the layout of
//! [`super::mlp`]), run as one candle op forward and one backward.
//!
//! Inside the op each member's whole pass runs on one thread, its working
//! set in that core's cache, and the members side by side over the cores:
//! the same shape of work as training each network as its own task, with
//! one candle op for all of them instead of dozens per network. Each
//! member's pass is the one [`super::ops::dense`] and candle's autograd
//! run alone: the same gemm calls on the same operand layouts, the same
//! element-wise kernels, and gradients accumulated onto zeros as autograd
//! does. So each member's results are bit-identical to training it on its
//! own, as long as its loss is its own (the group's loss is the sum of
//! the members', whose gradient with respect to each member's is exactly 1).

use std::sync::Mutex;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::adam::{Adam, DIVERGED};
use super::mlp::{Mlp, MlpNet};
use super::ops::{gemm_into, product, slices, View};
use super::params::Shapes;
use super::Activation;

/// A group of `n` networks of `len` parameters each: the group's tensor,
/// and the conversion between the members' flat vectors and the group's.
#[derive(Clone, Debug)]
pub struct Stack {
    /// What the members are, for errors ("PG offspring").
    group: String,
    len: usize,
    n: usize,
}

impl Stack {
    pub fn new(group: &str, len: usize, n: usize) -> Self {
        Stack {
            group: group.to_string(),
            len,
            n,
        }
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The group's one tensor, `params [n, len]`.
    pub fn shapes(&self) -> Shapes {
        vec![("params".into(), vec![self.n, self.len])]
    }

    /// The group's flat vector: the members' one after another.
    pub fn join<P: AsRef<[f32]>>(&self, members: &[P]) -> Result<Vec<f32>> {
        if members.len() != self.n {
            candle_core::bail!(
                "{}: {} networks for a group of {}",
                self.group,
                members.len(),
                self.n
            );
        }
        if let Some((i, m)) = members
            .iter()
            .enumerate()
            .find(|(_, m)| m.as_ref().len() != self.len)
        {
            candle_core::bail!(
                "{} {i}: {} parameters, the group's networks have {}",
                self.group,
                m.as_ref().len(),
                self.len
            );
        }
        Ok(members.iter().flat_map(|m| m.as_ref()).copied().collect())
    }

    /// The members' flat vectors from the group's ([`Stack::join`]'s inverse).
    pub fn split(&self, flat: &[f32]) -> Result<Vec<Vec<f32>>> {
        if flat.len() != self.len * self.n {
            candle_core::bail!(
                "{}: {} values for {} networks of {}",
                self.group,
                flat.len(),
                self.n,
                self.len
            );
        }
        Ok(flat
            .chunks_exact(self.len.max(1))
            .take(self.n)
            .map(|c| c.to_vec())
            .collect())
    }

    /// The group's Adam state from the members' (they must share a rate
    /// and a step count: one step moves them all).
    pub fn join_adam(&self, members: &[&Adam]) -> Result<Adam> {
        let (lr, step) = match members.first() {
            Some(a) => (a.parts().0, a.parts().1),
            None => (0.0, 0),
        };
        if let Some(i) = members
            .iter()
            .position(|a| (a.parts().0, a.parts().1) != (lr, step))
        {
            let (l, s, _, _) = members[i].parts();
            candle_core::bail!(
                "{} {i}: Adam at rate {l}, step {s}; the group's first at rate {lr}, step {step}",
                self.group
            );
        }
        let m = self.join(&members.iter().map(|a| a.parts().2).collect::<Vec<_>>())?;
        let v = self.join(&members.iter().map(|a| a.parts().3).collect::<Vec<_>>())?;
        self.adam(lr, step, m, v)
    }

    /// The members' Adam states from the group's ([`Stack::join_adam`]'s inverse).
    pub fn split_adam(&self, adam: &Adam) -> Result<Vec<Adam>> {
        let (lr, step, m, v) = adam.parts();
        self.split(m)?
            .into_iter()
            .zip(self.split(v)?)
            .map(|(m, v)| self.adam(lr, step, m, v))
            .collect()
    }

    fn adam(&self, lr: f32, step: u32, m: Vec<f32>, v: Vec<f32>) -> Result<Adam> {
        Adam::from_parts(lr, step, m, v).ok_or_else(|| {
            candle_core::Error::Msg(format!("{}: Adam moments of two lengths", self.group))
        })
    }

    /// An error naming the first member whose gradient of `params` (the
    /// group's tensor) in `grads` is NaN or infinite: call it before the
    /// step, which then moves nothing.
    pub fn check_gradients(&self, params: &Tensor, grads: &GradStore) -> Result<()> {
        let Some(g) = grads.get(params) else {
            return Ok(());
        };
        if let Some(bad) = first_non_finite(g)? {
            candle_core::bail!(
                "{} {} of {}: {DIVERGED}",
                self.group,
                bad / self.len.max(1),
                self.n
            );
        }
        Ok(())
    }
}

/// The index of `t`'s first NaN or infinity, read in place on the CPU.
fn first_non_finite(t: &Tensor) -> Result<Option<usize>> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(CpuStorage::F32(v)), Some((a, b))) =
            (&*storage, layout.contiguous_offsets())
        {
            return Ok(v[a..b].iter().position(|x| !x.is_finite()));
        }
    }
    let values = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(values.iter().position(|x| !x.is_finite()))
}

/// `n` MLPs of one architecture on `[n, batch, in]` inputs, member `i` on
/// row `i` of `params [n, P]`.
#[derive(Clone, Debug)]
pub struct StackedMlp {
    mlp: Mlp,
    params: Tensor,
}

impl StackedMlp {
    /// The networks whose parameters are the rows of `params [n, P]`
    /// (a variable to train them, a constant to read them).
    pub fn new(mlp: &Mlp, params: Tensor) -> Result<Self> {
        let (_, p) = params.dims2()?;
        if p != mlp.num_params() {
            candle_core::bail!(
                "stacked MLP {:?}: rows of {p} parameters, the network has {}",
                mlp.sizes,
                mlp.num_params()
            );
        }
        Ok(StackedMlp {
            mlp: mlp.clone(),
            params,
        })
    }

    /// One network's `flat [P]` parameters used by all `n` members (a
    /// frozen critic that every PG offspring climbs), without a copy.
    pub fn repeated(mlp: &Mlp, flat: &Tensor, n: usize) -> Result<Self> {
        Self::new(mlp, flat.unsqueeze(0)?.broadcast_as((n, mlp.num_params()))?)
    }

    /// `x [n, batch, in]` -> `[n, batch, out]`, member `i` on `x[i]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() {
            let op = StackedPass {
                mlp: self.mlp.clone(),
                outputs: Mutex::new(Vec::new()),
            };
            x.apply_op2(&self.params, op)
        } else {
            self.forward_composed(x)
        }
    }

    /// The same from candle's own (batched) ops, off the CPU.
    fn forward_composed(&self, x: &Tensor) -> Result<Tensor> {
        let n = self.params.dim(0)?;
        let mut h = x.clone();
        for (l, layer) in layers(&self.mlp).iter().enumerate() {
            let w = self
                .params
                .narrow(1, layer.w, layer.fan_in * layer.fan_out)?
                .reshape((n, layer.fan_in, layer.fan_out))?;
            let b = self
                .params
                .narrow(1, layer.b, layer.fan_out)?
                .unsqueeze(1)?;
            h = activation(&self.mlp, l).apply_tensor(&h.matmul(&w)?.broadcast_add(&b)?)?;
        }
        Ok(h)
    }
}

/// Member `i` of `params [n, P]` as a network of views (no copy; it sees
/// in-place updates of `params`): a frozen one when `params` is detached.
pub fn member(mlp: &Mlp, params: &Tensor, i: usize) -> Result<MlpNet> {
    let row = params.get(i)?;
    let layers = layers(mlp)
        .iter()
        .enumerate()
        .map(|(l, layer)| {
            Ok(super::mlp::Dense {
                w: row
                    .narrow(0, layer.w, layer.fan_in * layer.fan_out)?
                    .reshape((layer.fan_in, layer.fan_out))?,
                b: row.narrow(0, layer.b, layer.fan_out)?,
                act: activation(mlp, l),
            })
        })
        .collect::<Result<_>>()?;
    Ok(MlpNet { layers })
}

/// Where one layer lies in a member's flat vector.
struct LayerAt {
    fan_in: usize,
    fan_out: usize,
    /// Offsets of `W [in, out]` and `b [out]`.
    w: usize,
    b: usize,
}

fn layers(mlp: &Mlp) -> Vec<LayerAt> {
    let mut at = 0;
    mlp.sizes
        .windows(2)
        .map(|s| {
            let l = LayerAt {
                fan_in: s[0],
                fan_out: s[1],
                w: at,
                b: at + s[0] * s[1],
            };
            at = l.b + s[1];
            l
        })
        .collect()
}

fn activation(mlp: &Mlp, l: usize) -> Activation {
    match l + 2 == mlp.sizes.len() {
        true => mlp.output,
        false => mlp.hidden,
    }
}

/// The forward pass of a stack, keeping each member's layer outputs for
/// its backward pass.
struct StackedPass {
    mlp: Mlp,
    /// `outputs[i][l]`: member `i`'s layer `l` after its activation.
    outputs: Mutex<Vec<Vec<Vec<f32>>>>,
}

/// Member `i`'s row of `params [n, P]` (any row stride, 0 included).
fn param_row<'a>(s: &'a CpuStorage, l: &Layout, i: usize) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("stacked MLP: the networks are f32");
    };
    let (_, p) = l.shape().dims2()?;
    if l.stride()[1] != 1 && p > 1 {
        candle_core::bail!("stacked MLP: each member's parameters must be contiguous");
    }
    let start = l.start_offset() + i * l.stride()[0];
    v.get(start..start + p)
        .ok_or_else(|| candle_core::Error::Msg("stacked MLP: parameters past their storage".into()))
}

impl StackedPass {
    /// Member `i`'s forward pass from `x` (as `Dense::cpu_fwd`, layer by layer).
    fn member_forward(&self, x: &View, p: &[f32]) -> Vec<Vec<f32>> {
        let mut outputs: Vec<Vec<f32>> = Vec::new();
        for (l, layer) in layers(&self.mlp).iter().enumerate() {
            let w = View::rows(&p[layer.w..], layer.fan_in, layer.fan_out);
            let bias = &p[layer.b..layer.b + layer.fan_out];
            let y = {
                let input = match outputs.last() {
                    Some(h) => View::rows(h, x.rows, layer.fan_in),
                    None => View { ..*x },
                };
                let mut y = Vec::with_capacity(x.rows * layer.fan_out);
                for _ in 0..x.rows {
                    y.extend_from_slice(bias);
                }
                gemm_into(&mut y, &input, &w, true);
                activation(&self.mlp, l).apply(&mut y);
                y
            };
            outputs.push(y);
        }
        outputs
    }

    /// Member `i`'s backward pass from `grad` (of its output), as autograd
    /// runs `Dense`'s: `(dL/dx, dL/dparams)`, each where asked.
    fn member_backward(
        &self,
        x: &View,
        p: &[f32],
        outputs: &[Vec<f32>],
        grad: &[f32],
        (want_x, want_p): (bool, bool),
    ) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
        let layers = layers(&self.mlp);
        let rows = x.rows;
        let mut dparams = want_p.then(|| vec![0.0f32; p.len()]);
        let mut dx_out = None;
        // The gradient of the layer's output, as autograd holds it.
        let mut g = grad.to_vec();
        for (l, layer) in layers.iter().enumerate().rev() {
            let dz = match activation(&self.mlp, l) {
                Activation::Linear => std::mem::take(&mut g),
                act => act.grad(&g, &outputs[l]),
            };
            let input = match l {
                0 => View { ..*x },
                _ => View::rows(&outputs[l - 1], rows, layer.fan_in),
            };
            let dz_view = View::rows(&dz, rows, layer.fan_out);
            if let Some(dp) = dparams.as_mut() {
                // dW = x^T dz, db = column sums of dz, each added onto zeros.
                let dw = product(&input.t(), &dz_view);
                let w = &mut dp[layer.w..layer.b];
                w.iter_mut().zip(&dw).for_each(|(o, v)| *o += v);
                let db = &mut dp[layer.b..layer.b + layer.fan_out];
                let mut sums = vec![0.0f32; layer.fan_out];
                for row in dz.chunks_exact(layer.fan_out.max(1)).take(rows) {
                    sums.iter_mut().zip(row).for_each(|(s, v)| *s += v);
                }
                db.iter_mut().zip(&sums).for_each(|(o, v)| *o += v);
            }
            if l > 0 || want_x {
                // dx = dz W^T, added onto zeros as autograd adds it.
                let w = View::rows(&p[layer.w..], layer.fan_in, layer.fan_out);
                let mut dx = product(&dz_view, &w.t());
                dx.iter_mut().for_each(|v| *v += 0.0);
                match l {
                    0 => dx_out = Some(dx),
                    _ => g = dx,
                }
            }
        }
        (dx_out, dparams)
    }
}

impl CustomOp2 for StackedPass {
    fn name(&self) -> &'static str {
        "ccqd-stacked-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let xs = slices(s1, l1, "stacked MLP")?;
        let (n, rows, cols) = l1.shape().dims3()?;
        if l2.shape().dims2()?.0 != n || cols != self.mlp.input_dim() {
            candle_core::bail!(
                "stacked MLP {:?}: input {:?} for parameters {:?}",
                self.mlp.sizes,
                l1.shape(),
                l2.shape()
            );
        }
        let rows_p = (0..n)
            .map(|i| param_row(s2, l2, i))
            .collect::<Result<Vec<_>>>()?;
        let outputs: Vec<Vec<Vec<f32>>> = xs
            .par_iter()
            .zip(rows_p.par_iter())
            .map(|(x, p)| self.member_forward(x, p))
            .collect();
        let out = self.mlp.output_dim();
        let mut y = Vec::with_capacity(n * rows * out);
        for o in &outputs {
            y.extend_from_slice(o.last().map(|v| v.as_slice()).unwrap_or_default());
        }
        *self.outputs.lock().unwrap_or_else(|e| e.into_inner()) = outputs;
        Ok((CpuStorage::F32(y), Shape::from((n, rows, out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let want = (x.track_op(), params.track_op());
        if want == (false, false) {
            return Ok((None, None));
        }
        let grad = grad.contiguous()?;
        let (n, rows, cols) = x.dims3()?;
        let out = self.mlp.output_dim();
        let outputs = self.outputs.lock().unwrap_or_else(|e| e.into_inner());
        let (xs, xl) = x.storage_and_layout();
        let (ps, pl) = params.storage_and_layout();
        let (gs, gl) = grad.storage_and_layout();
        let (
            candle_core::Storage::Cpu(xs),
            candle_core::Storage::Cpu(ps),
            candle_core::Storage::Cpu(CpuStorage::F32(gv)),
        ) = (&*xs, &*ps, &*gs)
        else {
            candle_core::bail!("stacked MLP: the backward pass runs on the CPU");
        };
        let xv = slices(xs, xl, "stacked MLP")?;
        let g0 = gl.start_offset();
        let gv = gv.get(g0..g0 + n * rows * out).ok_or_else(|| {
            candle_core::Error::Msg("stacked MLP: gradient past its storage".into())
        })?;
        if outputs.len() != n {
            candle_core::bail!("stacked MLP: the backward pass of a forward pass never run");
        }
        let rows_p = (0..n)
            .map(|i| param_row(ps, pl, i))
            .collect::<Result<Vec<_>>>()?;
        let grads: Vec<(Option<Vec<f32>>, Option<Vec<f32>>)> = (0..n)
            .into_par_iter()
            .map(|i| {
                let g = &gv[i * rows * out..(i + 1) * rows * out];
                self.member_backward(&xv[i], rows_p[i], &outputs[i], g, want)
            })
            .collect();
        let dev = x.device();
        let dx = match want.0 {
            true => {
                let v: Vec<f32> = grads
                    .iter()
                    .flat_map(|(d, _)| d.iter().flatten())
                    .copied()
                    .collect();
                Some(Tensor::from_vec(v, (n, rows, cols), dev)?)
            }
            false => None,
        };
        let dp = match want.1 {
            true => {
                let v: Vec<f32> = grads
                    .iter()
                    .flat_map(|(_, d)| d.iter().flatten())
                    .copied()
                    .collect();
                Some(Tensor::from_vec(v, params.shape(), dev)?)
            }
            false => None,
        };
        Ok((dx, dp))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::params::constants;
    use crate::nn::{ParamSet, Trainable};
    use candle_core::{Device, Module};
    use rand::{Rng, SeedableRng};

    fn mlp() -> Mlp {
        Mlp::new(vec![5, 7, 6, 2], Activation::Tanh, Activation::Tanh)
    }

    fn critic() -> Mlp {
        Mlp::new(
            vec![7, 9, 1],
            Activation::LeakyRelu(0.01),
            Activation::Linear,
        )
    }

    /// Three policies climbing one frozen critic, stacked and each alone:
    /// the same parameters, bit for bit, after several Adam steps.
    #[test]
    fn stacked_members_train_bit_for_bit_as_alone() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let (n, batch) = (3, 8);
        let members: Vec<Vec<f32>> = (0..n).map(|_| mlp().init(&mut rng)).collect();
        let q = critic().init(&mut rng);
        let obs: Vec<Vec<f32>> = (0..n)
            .map(|_| {
                (0..batch * 5)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect()
            })
            .collect();
        let critic_net = critic()
            .build(&constants(&critic().shapes(), &q, &dev).unwrap())
            .unwrap();
        let steps = 4;
        let alone: Vec<Vec<f32>> = (0..n)
            .map(|i| {
                let shapes = mlp().shapes();
                let adam = Adam::new(members[i].len(), 1e-2);
                let mut t = Trainable::load(&shapes, &members[i], &adam, &dev).unwrap();
                let net = mlp().build(&t.params.trainable()).unwrap();
                let x = Tensor::from_slice(&obs[i], (batch, 5), &dev).unwrap();
                for _ in 0..steps {
                    let a = net.forward(&x).unwrap();
                    let sa = crate::nn::ops::cat_columns(&x, &a).unwrap();
                    let loss = critic_net
                        .forward(&sa)
                        .unwrap()
                        .mean_all()
                        .unwrap()
                        .neg()
                        .unwrap();
                    t.step(&loss.backward().unwrap()).unwrap();
                }
                t.params.to_flat().unwrap()
            })
            .collect();
        let stack = Stack::new("test policy", mlp().num_params(), n);
        let flat = stack.join(&members).unwrap();
        let mut t =
            Trainable::load(&stack.shapes(), &flat, &Adam::new(flat.len(), 1e-2), &dev).unwrap();
        let net = StackedMlp::new(&mlp(), t.params.vars()[0].as_tensor().clone()).unwrap();
        let qt = Tensor::from_slice(&q, q.len(), &dev).unwrap();
        let qs = StackedMlp::repeated(&critic(), &qt, n).unwrap();
        let x = Tensor::from_slice(&obs.concat(), (n, batch, 5), &dev).unwrap();
        for _ in 0..steps {
            let a = net.forward(&x).unwrap();
            let sa = crate::nn::ops::cat_columns(&x, &a).unwrap();
            let v = qs.forward(&sa).unwrap();
            let loss = v
                .sum_all()
                .unwrap()
                .affine(-1.0 / batch as f64, 0.0)
                .unwrap();
            let g = loss.backward().unwrap();
            stack
                .check_gradients(t.params.vars()[0].as_tensor(), &g)
                .unwrap();
            t.step(&g).unwrap();
        }
        assert_eq!(stack.split(&t.params.to_flat().unwrap()).unwrap(), alone);
        // A member's view is that member's network.
        let one = member(&mlp(), &t.params.vars()[0].as_detached_tensor(), 1).unwrap();
        let alone1 = mlp()
            .build(&constants(&mlp().shapes(), &alone[1], &dev).unwrap())
            .unwrap();
        let x1 = Tensor::from_slice(&obs[1], (batch, 5), &dev).unwrap();
        assert_eq!(
            one.forward(&x1).unwrap().to_vec2::<f32>().unwrap(),
            alone1.forward(&x1).unwrap().to_vec2::<f32>().unwrap()
        );
    }

    /// Input and parameter gradients of a stack against candle's own ops
    /// on each member, for a trainable input (a critic's actions).
    #[test]
    fn input_and_parameter_gradients_match_each_member_alone() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let (n, batch) = (2, 4);
        let members: Vec<Vec<f32>> = (0..n).map(|_| critic().init(&mut rng)).collect();
        let x: Vec<f32> = (0..n * batch * 7)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let stack = Stack::new("critic", critic().num_params(), n);
        let params =
            ParamSet::from_flat(&stack.shapes(), &stack.join(&members).unwrap(), &dev).unwrap();
        let xv = candle_core::Var::from_slice(&x, (n, batch, 7), &dev).unwrap();
        let net = StackedMlp::new(&critic(), params.vars()[0].as_tensor().clone()).unwrap();
        let g = net
            .forward(&xv)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let dx = g
            .get(&xv)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let dp = g
            .get(params.vars()[0].as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for i in 0..n {
            let p = ParamSet::from_flat(&critic().shapes(), &members[i], &dev).unwrap();
            let one = critic().build(&p.trainable()).unwrap();
            let xi = candle_core::Var::from_slice(
                &x[i * batch * 7..(i + 1) * batch * 7],
                (batch, 7),
                &dev,
            )
            .unwrap();
            let gi = one
                .forward(&xi)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let dxi = gi
                .get(&xi)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(&dx[i * batch * 7..(i + 1) * batch * 7], dxi.as_slice());
            let dpi: Vec<f32> = crate::testing::flat_grads(&p, &gi);
            let len = critic().num_params();
            assert_eq!(&dp[i * len..(i + 1) * len], dpi.as_slice());
        }
    }

    #[test]
    fn join_and_split_round_trip_and_wrong_members_are_named() {
        let len = mlp().num_params();
        let stack = Stack::new("PG offspring", len, 2);
        let members: Vec<Vec<f32>> = (0..2)
            .map(|i| (0..len).map(|k| (i * len + k) as f32).collect())
            .collect();
        let flat = stack.join(&members).unwrap();
        assert_eq!(flat[len], len as f32);
        assert_eq!(stack.split(&flat).unwrap(), members);
        let short = vec![members[0].clone(), members[1][1..].to_vec()];
        let err = stack.join(&short).unwrap_err().to_string();
        assert!(err.contains("PG offspring 1"), "{err}");
        assert!(stack.join(&members[..1]).is_err());
        assert!(stack.split(&flat[1..]).is_err());
        let (a, b) = (Adam::new(len, 0.1), Adam::new(len, 0.2));
        let err = stack.join_adam(&[&a, &b]).unwrap_err().to_string();
        assert!(err.contains("PG offspring 1"), "{err}");
        let joined = stack.join_adam(&[&a, &a]).unwrap();
        assert_eq!(stack.split_adam(&joined).unwrap(), vec![a.clone(), a]);
    }

    #[test]
    fn a_non_finite_gradient_names_its_member() {
        let dev = Device::Cpu;
        let stack = Stack::new("PG offspring", 3, 4);
        let params = ParamSet::from_flat(&stack.shapes(), &[1.0; 12], &dev).unwrap();
        let p = params.vars()[0].as_tensor();
        let mut w = vec![1.0f32; 12];
        w[7] = f32::NAN;
        let w = Tensor::from_slice(&w, (4, 3), &dev).unwrap();
        let g = (p * w).unwrap().sum_all().unwrap().backward().unwrap();
        let err = stack.check_gradients(p, &g).unwrap_err().to_string();
        assert!(
            err.starts_with("PG offspring 2 of 4: training diverged"),
            "{err}"
        );
    }

    #[test]
    fn mismatched_stacks_are_errors() {
        let dev = Device::Cpu;
        let zeros = |s: &[usize]| Tensor::zeros(s, candle_core::DType::F32, &dev).unwrap();
        assert!(
            StackedMlp::new(&mlp(), zeros(&[2, 5])).is_err(),
            "wrong parameter count"
        );
        let net = StackedMlp::new(&mlp(), zeros(&[2, mlp().num_params()])).unwrap();
        assert!(
            net.forward(&zeros(&[3, 4, 5])).is_err(),
            "3 inputs for 2 networks"
        );
        assert!(
            net.forward(&zeros(&[2, 4, 6])).is_err(),
            "inputs of 6 for 5"
        );
    }
}

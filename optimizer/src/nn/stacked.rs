//! Stacked networks: `n` networks of one architecture held as one, each
//! tensor `[n, ..]` with member `i`'s values at index `i`, so that a step
//! of all `n` is one chain of candle ops instead of `n` chains.
//!
//! The products are [`grouped_dense`]'s, which runs each member's product
//! as [`super::ops::dense`] runs it alone (one thread, the same gemm call)
//! and the members side by side over the cores; the element-wise ops and
//! Adam act on each value as they would alone. So each member's results
//! are bit-identical to training it on its own, as long as its loss is its
//! own (the group's loss is the sum of the members', whose gradient with
//! respect to each member's loss is exactly 1).

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::adam::DIVERGED;
use super::mlp::{Mlp, MlpNet};
use super::ops::grouped_dense;
use super::params::{num_values, ParamSet, Shapes};
use super::Activation;

/// A group of `n` same-shaped networks: their stacked shapes, and the
/// conversion between the members' flat vectors and the group's.
#[derive(Clone, Debug)]
pub struct Stack {
    /// What the members are, for errors ("PG offspring").
    group: String,
    /// One member's tensor names and shapes.
    member: Shapes,
    n: usize,
}

impl Stack {
    pub fn new(group: &str, member: Shapes, n: usize) -> Self {
        Stack {
            group: group.to_string(),
            member,
            n,
        }
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The group's tensors: each member tensor `[..]` as `[n, ..]`.
    pub fn shapes(&self) -> Shapes {
        self.member
            .iter()
            .map(|(name, s)| {
                let mut stacked = vec![self.n];
                stacked.extend(s);
                (name.clone(), stacked)
            })
            .collect()
    }

    /// The group's flat vector (tensor by tensor, member by member) from
    /// the members' (each in its own flat order).
    pub fn join<P: AsRef<[f32]>>(&self, members: &[P]) -> Result<Vec<f32>> {
        let len = num_values(&self.member);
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
            .find(|(_, m)| m.as_ref().len() != len)
        {
            candle_core::bail!(
                "{} {i}: {} parameters, the group's networks have {len}",
                self.group,
                m.as_ref().len()
            );
        }
        let mut flat = Vec::with_capacity(len * self.n);
        let mut start = 0;
        for size in self.sizes() {
            for m in members {
                flat.extend_from_slice(&m.as_ref()[start..start + size]);
            }
            start += size;
        }
        Ok(flat)
    }

    /// The members' flat vectors from the group's ([`Stack::join`]'s inverse).
    pub fn split(&self, flat: &[f32]) -> Result<Vec<Vec<f32>>> {
        let len = num_values(&self.member);
        if flat.len() != len * self.n {
            candle_core::bail!(
                "{}: {} values for {} networks of {len}",
                self.group,
                flat.len(),
                self.n
            );
        }
        let mut members = vec![Vec::with_capacity(len); self.n];
        let mut rest = flat;
        for size in self.sizes() {
            for m in members.iter_mut() {
                let (here, tail) = rest.split_at(size);
                m.extend_from_slice(here);
                rest = tail;
            }
        }
        Ok(members)
    }

    /// An error naming the first member whose gradient (in `grads`, for the
    /// group's `params`) is NaN or infinite; nothing is stepped before it.
    pub fn check_gradients(&self, params: &ParamSet, grads: &GradStore) -> Result<()> {
        for v in params.vars() {
            let Some(g) = grads.get(v.as_tensor()) else {
                continue;
            };
            let per_member = g.elem_count() / self.n.max(1);
            if let Some(bad) = first_non_finite(g)? {
                candle_core::bail!(
                    "{} {} of {}: {DIVERGED}",
                    self.group,
                    bad / per_member.max(1),
                    self.n
                );
            }
        }
        Ok(())
    }

    fn sizes(&self) -> impl Iterator<Item = usize> + '_ {
        self.member.iter().map(|(_, s)| s.iter().product())
    }
}

/// The index of `t`'s first NaN or infinity, read in place on the CPU.
fn first_non_finite(t: &Tensor) -> Result<Option<usize>> {
    if let Some(found) = {
        let (storage, layout) = t.storage_and_layout();
        match (&*storage, layout.contiguous_offsets()) {
            (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)), Some((a, b))) => {
                Some(v[a..b].iter().position(|x| !x.is_finite()))
            }
            _ => None,
        }
    } {
        return Ok(found);
    }
    let values = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(values.iter().position(|x| !x.is_finite()))
}

/// One stacked layer: `w [n, in, out]`, `b [n, out]`.
#[derive(Clone, Debug)]
struct StackedDense {
    w: Tensor,
    b: Tensor,
    act: Activation,
}

/// `n` MLPs of one architecture as one module on `[n, batch, in]` inputs.
#[derive(Clone, Debug)]
pub struct StackedMlp {
    layers: Vec<StackedDense>,
}

impl StackedMlp {
    /// The `n` networks whose tensors `vb` holds, named as [`Mlp::shapes`]
    /// with a leading `n` ([`Stack::shapes`]).
    pub fn build(mlp: &Mlp, vb: &VarBuilder, n: usize) -> Result<Self> {
        let layers = mlp
            .sizes
            .windows(2)
            .enumerate()
            .map(|(l, s)| {
                Ok(StackedDense {
                    w: vb.get((n, s[0], s[1]), &format!("{l}.weight"))?,
                    b: vb.get((n, s[1]), &format!("{l}.bias"))?,
                    act: match l + 2 == mlp.sizes.len() {
                        true => mlp.output,
                        false => mlp.hidden,
                    },
                })
            })
            .collect::<Result<_>>()?;
        Ok(StackedMlp { layers })
    }

    /// One network used by all `n` members (a frozen critic that every PG
    /// offspring climbs): its tensors repeated without a copy.
    pub fn repeated(net: &MlpNet, n: usize) -> Result<Self> {
        let layers = net
            .layers
            .iter()
            .map(|d| {
                let (i, o) = d.w.dims2()?;
                Ok(StackedDense {
                    w: d.w.unsqueeze(0)?.broadcast_as((n, i, o))?,
                    b: d.b.unsqueeze(0)?.broadcast_as((n, o))?,
                    act: d.act,
                })
            })
            .collect::<Result<_>>()?;
        Ok(StackedMlp { layers })
    }

    /// `x [n, batch, in]` -> `[n, batch, out]`, member `i` on `x[i]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.layers
            .iter()
            .try_fold(x.clone(), |h, l| grouped_dense(&h, &l.w, &l.b, l.act))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::params::constants;
    use crate::nn::{Adam, Trainable};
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
        let stack = Stack::new("test policy", mlp().shapes(), n);
        let flat = stack.join(&members).unwrap();
        let mut t =
            Trainable::load(&stack.shapes(), &flat, &Adam::new(flat.len(), 1e-2), &dev).unwrap();
        let net = StackedMlp::build(&mlp(), &t.params.trainable(), n).unwrap();
        let q = StackedMlp::repeated(&critic_net, n).unwrap();
        let x = Tensor::from_slice(&obs.concat(), (n, batch, 5), &dev).unwrap();
        for _ in 0..steps {
            let a = net.forward(&x).unwrap();
            let sa = crate::nn::ops::cat_columns(&x, &a).unwrap();
            let v = q.forward(&sa).unwrap();
            let loss = v
                .sum_all()
                .unwrap()
                .affine(-1.0 / batch as f64, 0.0)
                .unwrap();
            let g = loss.backward().unwrap();
            stack.check_gradients(&t.params, &g).unwrap();
            t.step(&g).unwrap();
        }
        assert_eq!(stack.split(&t.params.to_flat().unwrap()).unwrap(), alone);
    }

    #[test]
    fn join_and_split_round_trip_and_wrong_members_are_named() {
        let stack = Stack::new("PG offspring", mlp().shapes(), 2);
        let len = mlp().num_params();
        let members: Vec<Vec<f32>> = (0..2)
            .map(|i| (0..len).map(|k| (i * len + k) as f32).collect())
            .collect();
        let flat = stack.join(&members).unwrap();
        // The first tensor (5 x 7 weights) of member 0, then of member 1.
        assert_eq!(flat[35], len as f32);
        assert_eq!(stack.split(&flat).unwrap(), members);
        let short = vec![members[0].clone(), members[1][1..].to_vec()];
        let err = stack.join(&short).unwrap_err().to_string();
        assert!(err.contains("PG offspring 1"), "{err}");
        assert!(stack.join(&members[..1]).is_err());
        assert!(stack.split(&flat[1..]).is_err());
    }

    #[test]
    fn a_non_finite_gradient_names_its_member() {
        let dev = Device::Cpu;
        let stack = Stack::new("PG offspring", vec![("p".into(), vec![3])], 4);
        let params = ParamSet::from_flat(&stack.shapes(), &[1.0; 12], &dev).unwrap();
        let mut w = vec![1.0f32; 12];
        w[7] = f32::NAN;
        let w = Tensor::from_slice(&w, (4, 3), &dev).unwrap();
        let g = (params.vars()[0].as_tensor() * w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let err = stack.check_gradients(&params, &g).unwrap_err().to_string();
        assert!(
            err.starts_with("PG offspring 2 of 4: training diverged"),
            "{err}"
        );
    }

    #[test]
    fn mismatched_stacks_are_errors() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 4, 5), candle_core::DType::F32, &dev).unwrap();
        let w = Tensor::zeros((3, 5, 6), candle_core::DType::F32, &dev).unwrap();
        let b = Tensor::zeros((3, 6), candle_core::DType::F32, &dev).unwrap();
        assert!(
            grouped_dense(&x, &w, &b, Activation::Tanh).is_err(),
            "2 slices against 3"
        );
        let w = Tensor::zeros((2, 4, 6), candle_core::DType::F32, &dev).unwrap();
        let b = Tensor::zeros((2, 6), candle_core::DType::F32, &dev).unwrap();
        assert!(
            grouped_dense(&x, &w, &b, Activation::Tanh).is_err(),
            "inner dimensions"
        );
    }
}

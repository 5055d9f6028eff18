//! Adam (Kingma & Ba) with bias correction, as optax's `adam`: beta
//! 0.9 / 0.999, eps 1e-8 outside the square root, no weight decay.
//!
//! [`Adam`] is the checkpointed state (flat moments, as the parameters);
//! [`Trainable`] is a network's parameters and moments on the device for
//! the length of a training call. On the CPU a step is three fused
//! in-place passes per tensor; elsewhere it is candle's element-wise ops.

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

use super::params::{contiguous_f32, contiguous_f32_mut, serde_bytes_f32, ParamSet, Shapes};

/// Moments of one parameter vector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    pub lr: f32,
    pub step: u32,
    #[serde(with = "serde_bytes_f32")]
    m: Vec<f32>,
    #[serde(with = "serde_bytes_f32")]
    v: Vec<f32>,
}

const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;
const EPS: f32 = 1e-8;

impl Adam {
    /// Fresh state for `n` parameters.
    pub fn new(n: usize, lr: f32) -> Self {
        Adam {
            lr,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }
}

/// A network's parameters with their Adam moments, live on a device.
pub struct Trainable {
    pub params: ParamSet,
    m: ParamSet,
    v: ParamSet,
    lr: f32,
    step: u32,
}

impl Trainable {
    /// `flat` (cut by `shapes`) with the moments of `adam`.
    pub fn load(
        shapes: &Shapes,
        flat: &[f32],
        adam: &Adam,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        Ok(Trainable {
            params: ParamSet::from_flat(shapes, flat, dev)?,
            m: ParamSet::from_flat(shapes, &adam.m, dev)?,
            v: ParamSet::from_flat(shapes, &adam.v, dev)?,
            lr: adam.lr,
            step: adam.step,
        })
    }

    /// Writes the parameters and moments back.
    pub fn store(&self, flat: &mut Vec<f32>, adam: &mut Adam) -> Result<()> {
        *flat = self.params.to_flat()?;
        adam.m = self.m.to_flat()?;
        adam.v = self.v.to_flat()?;
        adam.step = self.step;
        Ok(())
    }

    pub fn steps(&self) -> u32 {
        self.step
    }

    /// One Adam step on the gradients `grads` holds for these parameters
    /// (a parameter without one has gradient 0, as in optax).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let c1 = 1.0 - BETA1.powi(self.step as i32);
        let c2 = 1.0 - BETA2.powi(self.step as i32);
        let update = AdamUpdate {
            lr: self.lr,
            c1,
            c2,
        };
        for ((p, m), v) in self
            .params
            .vars()
            .iter()
            .zip(self.m.vars())
            .zip(self.v.vars())
        {
            let g = match grads.get(p.as_tensor()) {
                Some(g) => g.contiguous()?,
                None => p.as_tensor().zeros_like()?,
            };
            if p.device().is_cpu() {
                m.as_tensor().inplace_op2(
                    &g,
                    &Moment {
                        beta: BETA1,
                        square: false,
                    },
                )?;
                v.as_tensor().inplace_op2(
                    &g,
                    &Moment {
                        beta: BETA2,
                        square: true,
                    },
                )?;
                p.as_tensor()
                    .inplace_op3(m.as_tensor(), v.as_tensor(), &update)?;
            } else {
                step_with_tensor_ops(p, m, v, &g, &update)?;
            }
        }
        Ok(())
    }
}

/// The same step from candle's element-wise ops (off the CPU).
fn step_with_tensor_ops(p: &Var, m: &Var, v: &Var, g: &Tensor, u: &AdamUpdate) -> Result<()> {
    let m_new = ((m.as_tensor() * BETA1 as f64)? + (g * (1.0 - BETA1) as f64)?)?;
    let v_new = ((v.as_tensor() * BETA2 as f64)? + (g.sqr()? * (1.0 - BETA2) as f64)?)?;
    let denom = ((&v_new / u.c2 as f64)?.sqrt()? + EPS as f64)?;
    let p_new = (p.as_tensor() - ((&m_new / u.c1 as f64)? / denom)?.affine(u.lr as f64, 0.0)?)?;
    m.set(&m_new)?;
    v.set(&v_new)?;
    p.set(&p_new)
}

/// `m = beta * m + (1 - beta) * g` (or `g^2`), in place.
struct Moment {
    beta: f32,
    square: bool,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "ccqd-adam-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let g = contiguous_f32(s2, l2, "Adam gradient")?;
        let m = contiguous_f32_mut(s1, l1, "Adam moment")?;
        if m.len() != g.len() {
            candle_core::bail!("Adam: {} moments for {} gradients", m.len(), g.len());
        }
        let b = self.beta;
        if self.square {
            m.iter_mut()
                .zip(g)
                .for_each(|(m, g)| *m = b * *m + (1.0 - b) * g * g);
        } else {
            m.iter_mut()
                .zip(g)
                .for_each(|(m, g)| *m = b * *m + (1.0 - b) * g);
        }
        Ok(())
    }
}

/// `p -= lr * (m / c1) / (sqrt(v / c2) + eps)`, in place.
struct AdamUpdate {
    lr: f32,
    c1: f32,
    c2: f32,
}

impl InplaceOp3 for AdamUpdate {
    fn name(&self) -> &'static str {
        "ccqd-adam-update"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let m = contiguous_f32(s2, l2, "Adam first moment")?;
        let v = contiguous_f32(s3, l3, "Adam second moment")?;
        let p = contiguous_f32_mut(s1, l1, "Adam parameters")?;
        if p.len() != m.len() || p.len() != v.len() {
            candle_core::bail!(
                "Adam: {} parameters, {} / {} moments",
                p.len(),
                m.len(),
                v.len()
            );
        }
        let (lr, c1, c2) = (self.lr, self.c1, self.c2);
        for ((p, m), v) in p.iter_mut().zip(m).zip(v) {
            *p -= lr * (m / c1) / ((v / c2).sqrt() + EPS);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn shapes(n: usize) -> Shapes {
        vec![("p".into(), vec![n])]
    }

    /// Gradients of `sum(w * p)` are `w`.
    fn grads_of(t: &Trainable, w: &[f32]) -> GradStore {
        let p = t.params.vars()[0].as_tensor();
        let w = Tensor::from_slice(w, w.len(), &Device::Cpu).unwrap();
        (p * w).unwrap().sum_all().unwrap().backward().unwrap()
    }

    #[test]
    fn first_step_moves_each_parameter_by_lr_against_its_gradient_sign() {
        // With bias correction, step 1 is lr * g / (|g| + eps).
        let mut t =
            Trainable::load(&shapes(3), &[1.0; 3], &Adam::new(3, 0.1), &Device::Cpu).unwrap();
        let g = grads_of(&t, &[2.0, -0.5, 0.0]);
        t.step(&g).unwrap();
        let p = t.params.to_flat().unwrap();
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] - 1.1).abs() < 1e-6 && p[2] == 1.0);
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut t =
            Trainable::load(&shapes(2), &[3.0, -2.0], &Adam::new(2, 0.05), &Device::Cpu).unwrap();
        for _ in 0..2000 {
            let p = t.params.vars()[0].as_tensor();
            let loss = (p - 0.5).unwrap().sqr().unwrap().sum_all().unwrap();
            t.step(&loss.backward().unwrap()).unwrap();
        }
        let p = t.params.to_flat().unwrap();
        assert!(p.iter().all(|x| (x - 0.5).abs() < 1e-2), "{p:?}");
    }

    /// The fused CPU step and the tensor-op step give the same parameters
    /// and moments; the state (moments and step count) survives a store,
    /// a MessagePack round trip and a reload.
    #[test]
    fn fused_and_tensor_op_steps_agree_and_the_state_round_trips() {
        let n = 5;
        let flat: Vec<f32> = (0..n).map(|i| i as f32 * 0.3 - 0.5).collect();
        let w: Vec<f32> = (0..n).map(|i| (i as f32).sin()).collect();
        let mut fused =
            Trainable::load(&shapes(n), &flat, &Adam::new(n, 1e-2), &Device::Cpu).unwrap();
        let plain = Trainable::load(&shapes(n), &flat, &Adam::new(n, 1e-2), &Device::Cpu).unwrap();
        for k in 1..=3u32 {
            let g = grads_of(&fused, &w);
            fused.step(&g).unwrap();
            let gp = grads_of(&plain, &w);
            let gt = gp.get(plain.params.vars()[0].as_tensor()).unwrap();
            let (c1, c2) = (1.0 - BETA1.powi(k as i32), 1.0 - BETA2.powi(k as i32));
            let u = AdamUpdate { lr: 1e-2, c1, c2 };
            let (p, m, v) = (
                &plain.params.vars()[0],
                &plain.m.vars()[0],
                &plain.v.vars()[0],
            );
            step_with_tensor_ops(p, m, v, gt, &u).unwrap();
        }
        let (a, b) = (
            fused.params.to_flat().unwrap(),
            plain.params.to_flat().unwrap(),
        );
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
        let (mut back, mut state) = (Vec::new(), Adam::new(n, 1e-2));
        fused.store(&mut back, &mut state).unwrap();
        assert_eq!(back, a);
        assert_eq!(state.step, 3);
        let bytes = rmp_serde::to_vec_named(&state).unwrap();
        let state2: Adam = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(state2, state);
        let mut again = Trainable::load(&shapes(n), &back, &state2, &Device::Cpu).unwrap();
        let g = grads_of(&again, &w);
        again.step(&g).unwrap();
        let g = grads_of(&fused, &w);
        fused.step(&g).unwrap();
        assert_eq!(
            again.params.to_flat().unwrap(),
            fused.params.to_flat().unwrap()
        );
    }
}

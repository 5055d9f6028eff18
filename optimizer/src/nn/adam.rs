//! Adam (Kingma & Ba) with bias correction, as optax's `adam`: beta
//! 0.9 / 0.999, eps 1e-8 outside the square root, no weight decay.

use serde::{Deserialize, Serialize};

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

    /// `params -= lr * m_hat / (sqrt(v_hat) + eps)` after folding in `grads`.
    pub fn update(&mut self, params: &mut [f32], grads: &[f32]) {
        assert_eq!(params.len(), self.m.len(), "Adam state size");
        assert_eq!(grads.len(), self.m.len(), "gradient size");
        self.step += 1;
        let c1 = 1.0 - BETA1.powi(self.step as i32);
        let c2 = 1.0 - BETA2.powi(self.step as i32);
        let lr = self.lr;
        for (((p, g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *p -= lr * (*m / c1) / ((*v / c2).sqrt() + EPS);
        }
    }
}

/// `target = (1 - tau) * target + tau * online` (Polyak averaging).
pub fn soft_update(target: &mut [f32], online: &[f32], tau: f32) {
    assert_eq!(target.len(), online.len());
    target
        .iter_mut()
        .zip(online)
        .for_each(|(t, o)| *t = (1.0 - tau) * *t + tau * o);
}

/// f32 vectors as MessagePack binary (4 bytes per value instead of 5);
/// checkpoints hold millions of them.
pub mod serde_bytes_f32 {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        s.serialize_bytes(&bytes)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        let bytes = serde_bytes::ByteBuf::deserialize(d)?;
        if bytes.len() % 4 != 0 {
            return Err(serde::de::Error::custom(format!(
                "{} bytes is not a whole number of f32 values",
                bytes.len()
            )));
        }
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_parameter_by_lr_against_its_gradient_sign() {
        // With bias correction, step 1 is lr * g / (|g| + eps).
        let mut p = vec![1.0, 1.0, 1.0];
        let mut adam = Adam::new(3, 0.1);
        adam.update(&mut p, &[2.0, -0.5, 0.0]);
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] - 1.1).abs() < 1e-6 && p[2] == 1.0);
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut p = vec![3.0f32, -2.0];
        let mut adam = Adam::new(2, 0.05);
        for _ in 0..2000 {
            let g: Vec<f32> = p.iter().map(|x| 2.0 * (x - 0.5)).collect();
            adam.update(&mut p, &g);
        }
        assert!(p.iter().all(|x| (x - 0.5).abs() < 1e-2), "{p:?}");
    }

    #[test]
    fn state_round_trips_through_msgpack() {
        let mut adam = Adam::new(4, 1e-3);
        adam.update(&mut [0.0; 4], &[1.0, 2.0, 3.0, 4.0]);
        let bytes = rmp_serde::to_vec_named(&adam).unwrap();
        assert_eq!(rmp_serde::from_slice::<Adam>(&bytes).unwrap(), adam);
    }
}

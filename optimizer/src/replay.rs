//! The replay buffer: transitions in FIFO order up to a capacity, sampled
//! uniformly with replacement. Stored as columns so a minibatch is a few
//! contiguous copies.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::evaluator::Transition;
use crate::nn::params::serde_bytes_f32;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayBuffer {
    pub capacity: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Slot the next transition goes to once the buffer is full.
    next: usize,
    len: usize,
    #[serde(with = "serde_bytes_f32")]
    obs: Vec<f32>,
    #[serde(with = "serde_bytes_f32")]
    actions: Vec<f32>,
    #[serde(with = "serde_bytes_f32")]
    rewards: Vec<f32>,
    #[serde(with = "serde_bytes_f32")]
    next_obs: Vec<f32>,
    /// 1.0 where the episode terminated (the MDP ended) at this step.
    #[serde(with = "serde_bytes_f32")]
    dones: Vec<f32>,
    /// 1.0 where the episode was cut by the time limit at this step.
    #[serde(with = "serde_bytes_f32")]
    truncations: Vec<f32>,
}

/// A minibatch, `[batch, ...]` row-major.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub dones: Vec<f32>,
    pub truncations: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(
        "transition has obs {obs} / action {act} values, the buffer holds {want_obs} / {want_act}"
    )]
    Shape {
        obs: usize,
        act: usize,
        want_obs: usize,
        want_act: usize,
    },
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        assert!(capacity > 0, "replay capacity must be positive");
        ReplayBuffer {
            capacity,
            obs_dim,
            act_dim,
            next: 0,
            len: 0,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_obs: Vec::new(),
            dones: Vec::new(),
            truncations: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends transitions, overwriting the oldest once full.
    pub fn push(&mut self, transitions: &[Transition]) -> Result<(), ReplayError> {
        for t in transitions {
            if t.obs.len() != self.obs_dim
                || t.next_obs.len() != self.obs_dim
                || t.action.len() != self.act_dim
            {
                return Err(ReplayError::Shape {
                    obs: t.obs.len(),
                    act: t.action.len(),
                    want_obs: self.obs_dim,
                    want_act: self.act_dim,
                });
            }
        }
        let (d, a) = (self.obs_dim, self.act_dim);
        for t in transitions {
            let flags = (t.terminated as u8 as f32, t.truncated as u8 as f32);
            if self.len < self.capacity {
                self.obs.extend_from_slice(&t.obs);
                self.actions.extend_from_slice(&t.action);
                self.rewards.push(t.reward as f32);
                self.next_obs.extend_from_slice(&t.next_obs);
                self.dones.push(flags.0);
                self.truncations.push(flags.1);
                self.len += 1;
            } else {
                let i = self.next;
                self.obs[i * d..(i + 1) * d].copy_from_slice(&t.obs);
                self.actions[i * a..(i + 1) * a].copy_from_slice(&t.action);
                self.rewards[i] = t.reward as f32;
                self.next_obs[i * d..(i + 1) * d].copy_from_slice(&t.next_obs);
                self.dones[i] = flags.0;
                self.truncations[i] = flags.1;
                self.next = (self.next + 1) % self.capacity;
            }
        }
        Ok(())
    }

    /// `size` transitions drawn uniformly with replacement into `out`.
    /// The buffer must not be empty.
    pub fn sample_into(&self, rng: &mut impl Rng, size: usize, out: &mut Batch) {
        assert!(self.len > 0, "sampling an empty replay buffer");
        let (d, a) = (self.obs_dim, self.act_dim);
        out.size = size;
        for v in [
            &mut out.obs,
            &mut out.actions,
            &mut out.rewards,
            &mut out.next_obs,
            &mut out.dones,
            &mut out.truncations,
        ] {
            v.clear();
        }
        for _ in 0..size {
            let i = rng.random_range(0..self.len);
            out.obs.extend_from_slice(&self.obs[i * d..(i + 1) * d]);
            out.actions
                .extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            out.rewards.push(self.rewards[i]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * d..(i + 1) * d]);
            out.dones.push(self.dones[i]);
            out.truncations.push(self.truncations[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(k: usize) -> Transition {
        Transition {
            obs: vec![k as f32; 2],
            action: vec![-(k as f32)],
            reward: k as f64,
            next_obs: vec![k as f32 + 0.5; 2],
            terminated: k.is_multiple_of(3),
            truncated: k.is_multiple_of(5),
        }
    }

    #[test]
    fn fifo_overwrites_the_oldest_and_samples_whole_transitions() {
        let mut b = ReplayBuffer::new(4, 2, 1);
        b.push(&(0..6).map(t).collect::<Vec<_>>()).unwrap();
        assert_eq!(b.len(), 4);
        let mut batch = Batch::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        b.sample_into(&mut rng, 400, &mut batch);
        let mut seen = std::collections::BTreeSet::new();
        for i in 0..400 {
            let k = batch.rewards[i] as usize;
            seen.insert(k);
            assert_eq!(batch.obs[2 * i], k as f32);
            assert_eq!(batch.actions[i], -(k as f32));
            assert_eq!(batch.next_obs[2 * i + 1], k as f32 + 0.5);
            assert_eq!(batch.dones[i], (k.is_multiple_of(3)) as u8 as f32);
            assert_eq!(batch.truncations[i], (k.is_multiple_of(5)) as u8 as f32);
        }
        assert_eq!(
            seen.into_iter().collect::<Vec<_>>(),
            vec![2, 3, 4, 5],
            "0 and 1 were overwritten"
        );
    }

    #[test]
    fn wrong_shapes_are_rejected_whole() {
        let mut b = ReplayBuffer::new(4, 2, 1);
        let mut bad = t(1);
        bad.action.push(0.0);
        assert!(b.push(&[t(0), bad]).is_err());
        assert!(b.is_empty(), "nothing of a bad batch is stored");
    }

    #[test]
    fn round_trips_through_msgpack() {
        let mut b = ReplayBuffer::new(3, 2, 1);
        b.push(&(0..5).map(t).collect::<Vec<_>>()).unwrap();
        let bytes = rmp_serde::to_vec_named(&b).unwrap();
        assert_eq!(rmp_serde::from_slice::<ReplayBuffer>(&bytes).unwrap(), b);
    }
}

//! The replay buffer: transitions in FIFO order up to a capacity, sampled
//! uniformly with replacement. Stored as columns so a minibatch is a few
//! contiguous copies. A buffer made [`ReplayBuffer::with_state_descs`]
//! also keeps each transition's state descriptor (QD-PG's novelty reward
//! reads them); the others do not pay for that column.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::learn::replay::transition::Transition;
use crate::nn::params::serde_bytes_f32;

/// The last `capacity` transitions of vector observations, as columns
/// (observations, actions, rewards, next observations, termination and
/// truncation flags, and optionally state descriptors). `push` appends a
/// generation's transitions, overwriting the oldest once full; `sample_into`
/// draws a minibatch uniformly with replacement. Checkpointed whole.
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
    /// Width of the state-descriptor column (0: not kept; buffers
    /// checkpointed before it existed have none).
    #[serde(default)]
    pub desc_dim: usize,
    #[serde(default, with = "serde_bytes_f32")]
    state_descs: Vec<f32>,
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
    /// `[batch, desc_dim]` (empty when the buffer keeps no descriptors).
    pub state_descs: Vec<f32>,
}

impl Batch {
    fn columns(&mut self) -> [&mut Vec<f32>; 7] {
        [
            &mut self.obs,
            &mut self.actions,
            &mut self.rewards,
            &mut self.next_obs,
            &mut self.dones,
            &mut self.truncations,
            &mut self.state_descs,
        ]
    }

    /// No rows.
    pub fn clear(&mut self) {
        self.size = 0;
        self.columns().into_iter().for_each(Vec::clear);
    }

    /// `other`'s rows after these (stacked networks' minibatches, member
    /// after member).
    pub fn append(&mut self, other: &Batch) {
        self.size += other.size;
        for (mine, theirs) in self.columns().into_iter().zip([
            &other.obs,
            &other.actions,
            &other.rewards,
            &other.next_obs,
            &other.dones,
            &other.truncations,
            &other.state_descs,
        ]) {
            mine.extend_from_slice(theirs);
        }
    }

    /// `rows` rows of zeros, for observations of `obs_dim`, actions of
    /// `act_dim` and state descriptors of `desc_dim` values: a stacked
    /// network's minibatch on a step it does not take.
    pub fn append_zeros(&mut self, rows: usize, obs_dim: usize, act_dim: usize, desc_dim: usize) {
        self.size += rows;
        let widths = [obs_dim, act_dim, 1, obs_dim, 1, 1, desc_dim];
        for (v, w) in self.columns().into_iter().zip(widths) {
            v.resize(v.len() + rows * w, 0.0);
        }
    }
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
    #[error(
        "an image task's transition (packed frames) cannot enter a buffer of observation vectors"
    )]
    Frames,
    #[error("transition has {got} state-descriptor values, the buffer keeps {want} (an env server whose rollout replies carry no `features` cannot serve this algorithm's server-side rollouts; step its sessions instead)")]
    StateDesc { got: usize, want: usize },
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
            desc_dim: 0,
            state_descs: Vec::new(),
        }
    }

    /// A buffer that also keeps each transition's `desc_dim` state-descriptor values.
    pub fn with_state_descs(
        capacity: usize,
        obs_dim: usize,
        act_dim: usize,
        desc_dim: usize,
    ) -> Self {
        ReplayBuffer {
            desc_dim,
            ..ReplayBuffer::new(capacity, obs_dim, act_dim)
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
            if t.obs.values().is_none() || t.next_obs.values().is_none() {
                return Err(ReplayError::Frames);
            }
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
            if self.desc_dim > 0 && t.state_desc.len() != self.desc_dim {
                return Err(ReplayError::StateDesc {
                    got: t.state_desc.len(),
                    want: self.desc_dim,
                });
            }
        }
        let (d, a, k) = (self.obs_dim, self.act_dim, self.desc_dim);
        for t in transitions {
            let (Some(obs), Some(next_obs)) = (t.obs.values(), t.next_obs.values()) else {
                unreachable!("checked above")
            };
            let flags = (t.terminated as u8 as f32, t.truncated as u8 as f32);
            if self.len < self.capacity {
                self.obs.extend_from_slice(obs);
                self.actions.extend_from_slice(&t.action);
                self.rewards.push(t.reward as f32);
                self.next_obs.extend_from_slice(next_obs);
                self.dones.push(flags.0);
                self.truncations.push(flags.1);
                if k > 0 {
                    self.state_descs.extend_from_slice(&t.state_desc);
                }
                self.len += 1;
            } else {
                let i = self.next;
                self.obs[i * d..(i + 1) * d].copy_from_slice(obs);
                self.actions[i * a..(i + 1) * a].copy_from_slice(&t.action);
                self.rewards[i] = t.reward as f32;
                self.next_obs[i * d..(i + 1) * d].copy_from_slice(next_obs);
                self.dones[i] = flags.0;
                self.truncations[i] = flags.1;
                if k > 0 {
                    self.state_descs[i * k..(i + 1) * k].copy_from_slice(&t.state_desc);
                }
                self.next = (self.next + 1) % self.capacity;
            }
        }
        Ok(())
    }

    /// `size` transitions drawn uniformly with replacement into `out`.
    /// The buffer must not be empty.
    pub fn sample_into(&self, rng: &mut impl Rng, size: usize, out: &mut Batch) {
        assert!(self.len > 0, "sampling an empty replay buffer");
        let (d, a, k) = (self.obs_dim, self.act_dim, self.desc_dim);
        out.size = size;
        for v in [
            &mut out.obs,
            &mut out.actions,
            &mut out.rewards,
            &mut out.next_obs,
            &mut out.dones,
            &mut out.truncations,
            &mut out.state_descs,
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
            out.state_descs
                .extend_from_slice(&self.state_descs[i * k..(i + 1) * k]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(k: usize) -> Transition {
        Transition {
            obs: vec![k as f32; 2].into(),
            action: vec![-(k as f32)],
            reward: k as f64,
            next_obs: vec![k as f32 + 0.5; 2].into(),
            terminated: k.is_multiple_of(3),
            truncated: k.is_multiple_of(5),
            state_desc: vec![k as f32 * 0.1],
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
    fn state_descriptors_travel_with_their_transitions_when_kept() {
        let mut b = ReplayBuffer::with_state_descs(4, 2, 1, 1);
        b.push(&(0..7).map(t).collect::<Vec<_>>()).unwrap();
        let mut batch = Batch::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        b.sample_into(&mut rng, 100, &mut batch);
        assert_eq!(batch.state_descs.len(), 100);
        for i in 0..100 {
            assert_eq!(batch.state_descs[i], batch.rewards[i] * 0.1);
        }
        let mut wide = t(0);
        wide.state_desc.push(1.0);
        assert!(matches!(
            b.push(&[wide]),
            Err(ReplayError::StateDesc { got: 2, want: 1 })
        ));
        // A buffer that keeps none samples none, whatever the transitions carry.
        let mut plain = ReplayBuffer::new(4, 2, 1);
        plain.push(&(0..3).map(t).collect::<Vec<_>>()).unwrap();
        plain.sample_into(&mut rng, 10, &mut batch);
        assert!(batch.state_descs.is_empty());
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

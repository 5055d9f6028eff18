//! Image observations kept for replay: each observation's u8 frame values
//! LZ4-compressed once ([`PackedFrames`]), and a FIFO replay buffer of
//! transitions between them ([`FrameReplay`]), the DQN variation's.
//!
//! Why compressed: a Pong observation is 4 x 84 x 84 = 28,224 values, so
//! 200k transitions of two observations would take 11 GB as u8 and 45 GB as
//! f32. Pong's frames are mostly flat background, and LZ4 packs them about
//! 10x (`frames_pack_pong_like_images` in the tests below measures a real
//! one through the served ALE in `clients/python/tests/test_atari.py`). A
//! step's next observation is the following step's observation: both hold
//! the same [`PackedFrames`] (an `Arc`), so a kept episode stores each
//! observation once, in memory and in checkpoints (which write each
//! distinct frame once and the steps as indices into them).

use std::sync::Arc;

use rand::Rng;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// One observation's frame values (integers 0 to 255), LZ4-compressed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PackedFrames {
    /// Values in the observation.
    len: usize,
    bytes: Arc<[u8]>,
}

#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("frame value {value} at {index} is not an integer from 0 to 255")]
    NotAByte { index: usize, value: f32 },
    #[error("packed frames do not decompress to their {want} values: {message}")]
    Corrupt { want: usize, message: String },
    #[error("an observation of {got} frame values; this buffer holds {want}")]
    Shape { got: usize, want: usize },
    #[error("a transition without packed frames (a vector task's) cannot enter a frame buffer")]
    NotFrames,
    #[error("action index {0} is not one of the task's actions")]
    Action(f32),
}

impl PackedFrames {
    /// Packs frame values read from a u8 array (each an integer 0 to 255).
    pub fn pack(values: &[f32]) -> Result<Self, FrameError> {
        let mut bytes = Vec::with_capacity(values.len());
        for (index, &value) in values.iter().enumerate() {
            if !(0.0..=255.0).contains(&value) || value.fract() != 0.0 {
                return Err(FrameError::NotAByte { index, value });
            }
            bytes.push(value as u8);
        }
        Ok(PackedFrames {
            len: values.len(),
            bytes: lz4_flex::compress(&bytes).into(),
        })
    }

    /// Values in the observation.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Compressed bytes (what it costs to keep).
    pub fn packed_bytes(&self) -> usize {
        self.bytes.len()
    }

    /// Appends the values, as f32 (0 to 255), to `out`.
    pub fn unpack_into(&self, out: &mut Vec<f32>) -> Result<(), FrameError> {
        let raw = lz4_flex::decompress(&self.bytes, self.len).map_err(|e| FrameError::Corrupt {
            want: self.len,
            message: e.to_string(),
        })?;
        if raw.len() != self.len {
            return Err(FrameError::Corrupt {
                want: self.len,
                message: format!("{} values", raw.len()),
            });
        }
        out.extend(raw.iter().map(|&b| b as f32));
        Ok(())
    }
}

/// On disk: `{len, bytes}` with the compressed bytes as MessagePack `bin`.
#[derive(Serialize, Deserialize)]
struct Stored {
    len: usize,
    #[serde(with = "serde_bytes")]
    bytes: Vec<u8>,
}

impl Serialize for PackedFrames {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        Stored {
            len: self.len,
            bytes: self.bytes.to_vec(),
        }
        .serialize(s)
    }
}

impl<'de> Deserialize<'de> for PackedFrames {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = Stored::deserialize(d)?;
        Ok(PackedFrames {
            len: s.len,
            bytes: s.bytes.into(),
        })
    }
}

/// One kept step of an image task.
#[derive(Clone, Debug, PartialEq)]
struct FrameStep {
    obs: PackedFrames,
    next_obs: PackedFrames,
    /// The action index taken.
    action: u32,
    reward: f32,
    terminated: bool,
    truncated: bool,
}

/// Transitions of an image task in FIFO order up to a capacity, sampled
/// uniformly with replacement into f32 columns (a [`crate::learn::replay::buffer::Batch`]:
/// frame values 0 to 255, the action index as one f32 column).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(into = "StoredReplay", try_from = "StoredReplay")]
pub struct FrameReplay {
    pub capacity: usize,
    /// Values per observation (`C * H * W`).
    pub obs_dim: usize,
    /// Actions of the task (indices `0..actions`).
    pub actions: usize,
    /// Slot the next transition goes to once the buffer is full.
    next: usize,
    steps: Vec<FrameStep>,
}

impl FrameReplay {
    pub fn new(capacity: usize, obs_dim: usize, actions: usize) -> Self {
        assert!(capacity > 0, "replay capacity must be positive");
        FrameReplay {
            capacity,
            obs_dim,
            actions,
            next: 0,
            steps: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Compressed bytes held (each distinct frame once).
    pub fn packed_bytes(&self) -> usize {
        self.distinct().1.iter().map(|f| f.packed_bytes()).sum()
    }

    /// Each step's (obs, next_obs) as indices into the distinct frames
    /// (frames shared between steps once), in order of first use.
    fn distinct(&self) -> (Vec<(u32, u32)>, Vec<PackedFrames>) {
        let mut index = std::collections::HashMap::new();
        let mut frames = Vec::new();
        let mut id = |f: &PackedFrames| -> u32 {
            *index.entry(Arc::as_ptr(&f.bytes)).or_insert_with(|| {
                frames.push(f.clone());
                (frames.len() - 1) as u32
            })
        };
        let pairs = self
            .steps
            .iter()
            .map(|s| (id(&s.obs), id(&s.next_obs)))
            .collect();
        (pairs, frames)
    }

    /// Appends transitions, overwriting the oldest once full; checks them
    /// all first, so a bad one adds none.
    pub fn push(
        &mut self,
        transitions: &[crate::learn::replay::transition::Transition],
    ) -> Result<(), FrameError> {
        let mut steps = Vec::with_capacity(transitions.len());
        for t in transitions {
            let (Some(obs), Some(next)) = (t.obs.frames(), t.next_obs.frames()) else {
                return Err(FrameError::NotFrames);
            };
            for f in [obs, next] {
                if f.len() != self.obs_dim {
                    return Err(FrameError::Shape {
                        got: f.len(),
                        want: self.obs_dim,
                    });
                }
            }
            let a = t.action.first().copied().unwrap_or(f32::NAN);
            if t.action.len() != 1 || !(0.0..self.actions as f32).contains(&a) || a.fract() != 0.0 {
                return Err(FrameError::Action(a));
            }
            steps.push(FrameStep {
                obs: obs.clone(),
                next_obs: next.clone(),
                action: a as u32,
                reward: t.reward as f32,
                terminated: t.terminated,
                truncated: t.truncated,
            });
        }
        for s in steps {
            if self.steps.len() < self.capacity {
                self.steps.push(s);
            } else {
                self.steps[self.next] = s;
                self.next = (self.next + 1) % self.capacity;
            }
        }
        Ok(())
    }

    /// `size` transitions drawn uniformly with replacement into `out`
    /// (`state_descs` left empty). The buffer must not be empty.
    pub fn sample_into(
        &self,
        rng: &mut impl Rng,
        size: usize,
        out: &mut crate::learn::replay::buffer::Batch,
    ) -> Result<(), FrameError> {
        assert!(!self.steps.is_empty(), "sampling an empty replay buffer");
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
            let s = &self.steps[rng.random_range(0..self.steps.len())];
            s.obs.unpack_into(&mut out.obs)?;
            s.next_obs.unpack_into(&mut out.next_obs)?;
            out.actions.push(s.action as f32);
            out.rewards.push(s.reward);
            out.dones.push(s.terminated as u8 as f32);
            out.truncations.push(s.truncated as u8 as f32);
        }
        Ok(())
    }
}

/// A [`FrameReplay`] on disk: every distinct frame once, steps by index.
#[derive(Serialize, Deserialize)]
struct StoredReplay {
    capacity: usize,
    obs_dim: usize,
    actions: usize,
    next: usize,
    frames: Vec<PackedFrames>,
    /// Per step: obs and next_obs (indices into `frames`), action, reward,
    /// terminated, truncated.
    steps: Vec<(u32, u32, u32, f32, bool, bool)>,
}

impl From<FrameReplay> for StoredReplay {
    fn from(r: FrameReplay) -> Self {
        let (pairs, frames) = r.distinct();
        StoredReplay {
            capacity: r.capacity,
            obs_dim: r.obs_dim,
            actions: r.actions,
            next: r.next,
            frames,
            steps: r
                .steps
                .iter()
                .zip(pairs)
                .map(|(s, (o, n))| (o, n, s.action, s.reward, s.terminated, s.truncated))
                .collect(),
        }
    }
}

impl TryFrom<StoredReplay> for FrameReplay {
    type Error = String;

    fn try_from(s: StoredReplay) -> Result<Self, String> {
        if s.capacity == 0 || s.steps.len() > s.capacity || s.next >= s.capacity.max(1) {
            return Err(format!(
                "a frame buffer of {} steps, capacity {}, next slot {}",
                s.steps.len(),
                s.capacity,
                s.next
            ));
        }
        if let Some(f) = s.frames.iter().find(|f| f.len != s.obs_dim) {
            return Err(format!(
                "a frame of {} values in a buffer of {}",
                f.len, s.obs_dim
            ));
        }
        let frame = |k: u32| {
            s.frames
                .get(k as usize)
                .cloned()
                .ok_or_else(|| format!("frame {k} of {}", s.frames.len()))
        };
        let steps = s
            .steps
            .iter()
            .map(|&(o, n, action, reward, terminated, truncated)| {
                if action as usize >= s.actions {
                    return Err(format!("action {action} of {}", s.actions));
                }
                Ok(FrameStep {
                    obs: frame(o)?,
                    next_obs: frame(n)?,
                    action,
                    reward,
                    terminated,
                    truncated,
                })
            })
            .collect::<Result<_, String>>()?;
        Ok(FrameReplay {
            capacity: s.capacity,
            obs_dim: s.obs_dim,
            actions: s.actions,
            next: s.next,
            steps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::replay::transition::{Observation, Transition};
    use rand::SeedableRng;

    /// A Pong-like picture: flat background, two paddles and a ball.
    fn picture(shift: usize) -> Vec<f32> {
        let mut v = vec![87.0f32; 4 * 84 * 84];
        for f in 0..4 {
            for r in 30..46 {
                v[f * 84 * 84 + r * 84 + 8] = 147.0;
                v[f * 84 * 84 + (r + shift) * 84 + 75] = 236.0;
            }
            v[f * 84 * 84 + (40 + f) * 84 + 40 + shift] = 236.0;
        }
        v
    }

    fn step(k: usize, obs: &PackedFrames, next: &PackedFrames) -> Transition {
        Transition {
            obs: Observation::Frames(obs.clone()),
            action: vec![(k % 6) as f32],
            reward: k as f64,
            next_obs: Observation::Frames(next.clone()),
            terminated: k == 2,
            truncated: k == 3,
            state_desc: vec![0.5],
        }
    }

    #[test]
    fn frames_pack_pong_like_images_and_unpack_exactly() {
        let v = picture(3);
        let p = PackedFrames::pack(&v).unwrap();
        assert!(
            p.packed_bytes() * 10 < v.len(),
            "{} bytes",
            p.packed_bytes()
        );
        let mut out = vec![1.0];
        p.unpack_into(&mut out).unwrap();
        assert_eq!(out[1..], v[..]);
        assert!(matches!(
            PackedFrames::pack(&[1.0, 256.0]),
            Err(FrameError::NotAByte { index: 1, .. })
        ));
        assert!(PackedFrames::pack(&[0.5]).is_err());
        let back: PackedFrames =
            rmp_serde::from_slice(&rmp_serde::to_vec_named(&p).unwrap()).unwrap();
        assert_eq!(back, p);
        let broken = PackedFrames {
            len: p.len,
            bytes: p.bytes[..p.bytes.len() / 2].into(),
        };
        assert!(broken.unpack_into(&mut Vec::new()).is_err());
    }

    #[test]
    fn the_buffer_keeps_the_newest_and_samples_whole_transitions() {
        let frames: Vec<PackedFrames> = (0..6)
            .map(|k| PackedFrames::pack(&picture(k)).unwrap())
            .collect();
        let mut buf = FrameReplay::new(4, 4 * 84 * 84, 6);
        let ts: Vec<Transition> = (0..5)
            .map(|k| step(k, &frames[k], &frames[k + 1]))
            .collect();
        buf.push(&ts).unwrap();
        assert_eq!(buf.len(), 4);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut b = crate::learn::replay::buffer::Batch::default();
        buf.sample_into(&mut rng, 64, &mut b).unwrap();
        assert_eq!(
            (b.obs.len(), b.next_obs.len(), b.actions.len()),
            (64 * 28224, 64 * 28224, 64)
        );
        let mut seen = std::collections::BTreeSet::new();
        for r in 0..64 {
            let k = b.rewards[r] as usize;
            seen.insert(k);
            assert_eq!(b.actions[r], (k % 6) as f32);
            assert_eq!(b.obs[r * 28224..(r + 1) * 28224], picture(k)[..]);
            assert_eq!(b.next_obs[r * 28224..(r + 1) * 28224], picture(k + 1)[..]);
            assert_eq!(
                (b.dones[r], b.truncations[r]),
                ((k == 2) as u8 as f32, (k == 3) as u8 as f32)
            );
        }
        assert_eq!(seen, (1..5).collect(), "transition 0 was overwritten");
        // Steps 1..5 hold frames 1..6, each once, in memory and on disk.
        let one: usize = frames[1..].iter().map(|f| f.packed_bytes()).sum();
        assert_eq!(buf.packed_bytes(), one);
        let bytes = rmp_serde::to_vec_named(&buf).unwrap();
        assert!(
            bytes.len() < one + 400,
            "{} bytes for {one} of frames",
            bytes.len()
        );
        let back: FrameReplay = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(back, buf);
        assert_eq!(back.packed_bytes(), one, "shared again after loading");
        let mut corrupt = StoredReplay::from(buf.clone());
        corrupt.steps[0].1 = 99;
        assert!(FrameReplay::try_from(corrupt).is_err());
        let mut corrupt = StoredReplay::from(buf.clone());
        corrupt.next = 4;
        assert!(FrameReplay::try_from(corrupt).is_err());
    }

    #[test]
    fn bad_transitions_add_nothing() {
        let f = PackedFrames::pack(&picture(0)).unwrap();
        let mut buf = FrameReplay::new(8, 4 * 84 * 84, 6);
        let good = step(0, &f, &f);
        let mut wrong_action = step(1, &f, &f);
        wrong_action.action = vec![6.0];
        assert!(matches!(
            buf.push(&[good.clone(), wrong_action]),
            Err(FrameError::Action(_))
        ));
        let vector = Transition {
            obs: Observation::Values(vec![0.0; 3]),
            ..good.clone()
        };
        assert!(matches!(buf.push(&[vector]), Err(FrameError::NotFrames)));
        let small = PackedFrames::pack(&[0.0; 10]).unwrap();
        assert!(matches!(
            buf.push(&[step(0, &small, &f)]),
            Err(FrameError::Shape { .. })
        ));
        assert!(buf.is_empty());
        buf.push(&[good]).unwrap();
        assert_eq!(buf.len(), 1);
    }
}

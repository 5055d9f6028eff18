//! The policy-extended value function (PeVFA) `P(s, a, chi(theta))`, and the
//! split of a policy into representation and decision parts.
//!
//! `chi(theta)`: the decision part's LAST layer only (`W [h, A]`, `b [A]`)
//! as `A` rows of `h + 1` values (action unit `j`: column `j` of `W`, then
//! `b[j]`), each through the encoder MLP, averaged over the rows: a vector
//! of the encoder's output size. It does not depend on the order of the
//! action units. The value head is an MLP on `[s, a, chi]`. Gradients flow
//! through `chi` into the encoder and, for policy gradients, into `theta`.

use rand::Rng;

use crate::nn::{Activation, Mlp, Tape};
use crate::policy::MlpLayout;

/// A policy `[obs, h1, ..., A]` cut after `split` layers: the representation
/// is the first `split` dense + tanh layers, the decision part the rest.
/// Flat parameters are the representation's, then the decision part's (the
/// policy layout of `policy.rs`, so `full = rep ++ dec`).
#[derive(Clone, Debug)]
pub struct PolicySplit {
    pub rep: Mlp,
    pub dec: Mlp,
    pub full: Mlp,
}

impl PolicySplit {
    pub fn new(layout: &MlpLayout, split: usize) -> Result<Self, String> {
        let n_layers = layout.sizes.len() - 1;
        if split == 0 || split >= n_layers {
            return Err(format!(
                "ccqd.split = {split}: the policy has {n_layers} layers; the representation takes 1 to {} of them",
                n_layers - 1
            ));
        }
        let mlp = |s: &[usize]| Mlp::new(s.to_vec(), Activation::Tanh, Activation::Tanh);
        Ok(PolicySplit {
            rep: mlp(&layout.sizes[..=split]),
            dec: mlp(&layout.sizes[split..]),
            full: mlp(&layout.sizes),
        })
    }

    pub fn rep_len(&self) -> usize {
        self.rep.num_params()
    }

    pub fn join(&self, rep: &[f32], dec: &[f32]) -> Vec<f32> {
        let mut v = Vec::with_capacity(rep.len() + dec.len());
        v.extend_from_slice(rep);
        v.extend_from_slice(dec);
        v
    }

    /// `(rep, dec)` views of a full policy.
    pub fn parts<'a>(&self, full: &'a [f32]) -> (&'a [f32], &'a [f32]) {
        full.split_at(self.rep_len())
    }

    /// Size of the last layer's input (`h` of `chi`'s rows).
    pub fn last_hidden(&self) -> usize {
        let s = &self.dec.sizes;
        s[s.len() - 2]
    }

    pub fn act_dim(&self) -> usize {
        self.dec.output_dim()
    }

    /// Offset of the last layer's weights within the decision part.
    fn last_layer_offset(&self) -> usize {
        let s = &self.dec.sizes;
        s.windows(2)
            .take(s.len() - 2)
            .map(|w| w[0] * w[1] + w[1])
            .sum()
    }

    /// The `A` rows `[W[:, j], b[j]]` of the decision part's last layer, `[A, h + 1]`.
    pub fn last_layer_rows(&self, dec: &[f32]) -> Vec<f32> {
        let (h, a) = (self.last_hidden(), self.act_dim());
        let off = self.last_layer_offset();
        let (w, b) = (&dec[off..off + h * a], &dec[off + h * a..off + h * a + a]);
        let mut rows = Vec::with_capacity(a * (h + 1));
        for j in 0..a {
            rows.extend((0..h).map(|k| w[k * a + j]));
            rows.push(b[j]);
        }
        rows
    }

    /// Adds `d_rows [A, h + 1]` (a gradient on the rows) into `d_dec`.
    pub fn add_rows_grad(&self, d_rows: &[f32], d_dec: &mut [f32]) {
        let (h, a) = (self.last_hidden(), self.act_dim());
        let off = self.last_layer_offset();
        for j in 0..a {
            let row = &d_rows[j * (h + 1)..(j + 1) * (h + 1)];
            for k in 0..h {
                d_dec[off + k * a + j] += row[k];
            }
            d_dec[off + h * a + j] += row[h];
        }
    }
}

/// One PeVFA: encoder then value head, parameters `encoder ++ head`.
#[derive(Clone, Debug)]
pub struct Pevfa {
    pub encoder: Mlp,
    pub head: Mlp,
    pub obs_dim: usize,
    pub act_dim: usize,
}

/// Buffers of one PeVFA pass.
#[derive(Default)]
pub struct PevfaTape {
    enc: Tape,
    head: Tape,
    rows: Vec<f32>,
    chi: Vec<f32>,
    x: Vec<f32>,
    d_in: Vec<f32>,
    d_rows_out: Vec<f32>,
    d_rows_in: Vec<f32>,
}

impl Pevfa {
    pub fn new(
        split: &PolicySplit,
        obs_dim: usize,
        encoder_hidden: &[usize],
        head_hidden: &[usize],
    ) -> Self {
        let act = Activation::LeakyRelu(0.01);
        let mut enc = vec![split.last_hidden() + 1];
        enc.extend_from_slice(encoder_hidden);
        let chi_dim = *enc.last().unwrap();
        let mut head = vec![obs_dim + split.act_dim() + chi_dim];
        head.extend_from_slice(head_hidden);
        head.push(1);
        Pevfa {
            encoder: Mlp::new(enc, act, Activation::Linear),
            head: Mlp::new(head, act, Activation::Linear),
            obs_dim,
            act_dim: split.act_dim(),
        }
    }

    pub fn num_params(&self) -> usize {
        self.encoder.num_params() + self.head.num_params()
    }

    pub fn chi_dim(&self) -> usize {
        self.encoder.output_dim()
    }

    pub fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        let mut p = self.encoder.init(rng);
        p.extend(self.head.init(rng));
        p
    }

    /// `chi(theta)` for the decision part `dec` (kept in the tape).
    pub fn chi(
        &self,
        params: &[f32],
        split: &PolicySplit,
        dec: &[f32],
        t: &mut PevfaTape,
    ) -> Vec<f32> {
        let (enc_p, _) = params.split_at(self.encoder.num_params());
        t.rows = split.last_layer_rows(dec);
        let a = split.act_dim();
        self.encoder.forward(enc_p, &t.rows, a, &mut t.enc);
        let c = self.chi_dim();
        t.chi = vec![0.0; c];
        for row in t.enc.output().chunks_exact(c) {
            t.chi
                .iter_mut()
                .zip(row)
                .for_each(|(x, v)| *x += v / a as f32);
        }
        t.chi.clone()
    }

    /// `P(s, a, chi)` per row `[batch]`, after [`Pevfa::chi`] on the same tape.
    /// `chi` is the same for every row, so its share of the head's first
    /// layer is computed once ([`Mlp::forward_with_shared`]).
    pub fn value(
        &self,
        params: &[f32],
        obs: &[f32],
        actions: &[f32],
        t: &mut PevfaTape,
    ) -> Vec<f32> {
        let (_, head_p) = params.split_at(self.encoder.num_params());
        let batch = obs.len() / self.obs_dim;
        t.x.clear();
        for (s, a) in obs
            .chunks_exact(self.obs_dim)
            .zip(actions.chunks_exact(self.act_dim))
        {
            t.x.extend_from_slice(s);
            t.x.extend_from_slice(a);
        }
        self.head
            .forward_with_shared(head_p, &t.x, &t.chi, batch, &mut t.head);
        t.head.output().to_vec()
    }

    /// Backward from `d_q [batch]` after `chi` + `value`: PeVFA parameter
    /// gradients into `grads` (if given), and returns `(d_actions [batch, A],
    /// d_rows [A, h + 1])` (the gradient on the policy's last-layer rows).
    pub fn backward(
        &self,
        params: &[f32],
        t: &mut PevfaTape,
        d_q: &[f32],
        grads: Option<&mut [f32]>,
    ) -> (Vec<f32>, Vec<f32>) {
        let n_enc = self.encoder.num_params();
        let (enc_p, head_p) = params.split_at(n_enc);
        let (g_enc, g_head) = match grads {
            Some(g) => {
                let (a, b) = g.split_at_mut(n_enc);
                (Some(a), Some(b))
            }
            None => (None, None),
        };
        let mut d_chi = Vec::new();
        self.head.backward_with_shared(
            head_p,
            &mut t.head,
            d_q,
            g_head,
            Some(&mut t.d_in),
            Some(&mut d_chi),
        );
        let (d, a) = (self.obs_dim, self.act_dim);
        let mut d_actions = Vec::with_capacity(d_q.len() * a);
        for row in t.d_in.chunks_exact(d + a) {
            d_actions.extend_from_slice(&row[d..]);
        }
        // chi is the mean of the encoder's rows: each row gets d_chi / A.
        let rows = t.rows.len() / self.encoder.input_dim();
        t.d_rows_out.clear();
        for _ in 0..rows {
            t.d_rows_out.extend(d_chi.iter().map(|v| v / rows as f32));
        }
        let d_rows_out = std::mem::take(&mut t.d_rows_out);
        self.encoder.backward(
            enc_p,
            &mut t.enc,
            &d_rows_out,
            g_enc,
            Some(&mut t.d_rows_in),
        );
        t.d_rows_out = d_rows_out;
        (d_actions, t.d_rows_in.clone())
    }
}

//! The policy-extended value function (PeVFA) `P(s, a, chi(theta))`, and the
//! split of a policy into representation and decision parts.
//!
//! `chi(theta)`: the decision part's LAST layer only (`W [h, A]`, `b [A]`)
//! as `A` rows of `h + 1` values (action unit `j`: column `j` of `W`, then
//! `b[j]`), each through the encoder MLP, averaged over the rows: a vector
//! of the encoder's output size. It does not depend on the order of the
//! action units. The value head is an MLP on `[s, a, chi]`. Gradients flow
//! through `chi` into the encoder and, for policy gradients, into `theta`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;

use crate::nn::mlp::{Dense, SharedSuffixNet};
use crate::nn::ops::cat_columns;
use crate::nn::{Activation, Mlp, MlpNet, Shapes};
use crate::policy::MlpLayout;

/// A policy `[obs, h1, ..., A]` cut after `split` layers: the representation
/// is the first `split` dense + tanh layers, the decision part the rest.
/// Flat parameters are the representation's, then the decision part's (the
/// policy layout of [`crate::policy`], so `full = rep ++ dec`).
#[derive(Clone, Debug)]
pub struct PolicySplit {
    pub rep: Mlp,
    pub dec: Mlp,
}

impl PolicySplit {
    pub fn new(layout: &MlpLayout, split: usize) -> std::result::Result<Self, String> {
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
}

/// One PeVFA's architecture: encoder then value head, parameters
/// `encoder ++ head`.
#[derive(Clone, Debug)]
pub struct Pevfa {
    pub encoder: Mlp,
    pub head: Mlp,
    pub obs_dim: usize,
    pub act_dim: usize,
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

    /// Tensor names and shapes in flat order: `encoder.*`, then `head.*`,
    /// the head's first weight in two (its rows for `[s, a]`, then for `chi`).
    pub fn shapes(&self) -> Shapes {
        let prefixed = |p: &str, shapes: Shapes| {
            shapes
                .into_iter()
                .map(|(n, s)| (format!("{p}.{n}"), s))
                .collect::<Shapes>()
        };
        let mut s = prefixed("encoder", self.encoder.shapes());
        s.extend(prefixed(
            "head",
            self.head.shapes_with_shared_suffix(self.chi_dim()),
        ));
        s
    }

    pub fn build(&self, vb: &VarBuilder) -> Result<PevfaNet> {
        Ok(PevfaNet {
            encoder: self.encoder.build(&vb.pp("encoder"))?,
            head: self
                .head
                .build_with_shared_suffix(&vb.pp("head"), self.chi_dim())?,
        })
    }
}

/// A PeVFA as candle modules.
pub struct PevfaNet {
    pub encoder: MlpNet,
    pub head: SharedSuffixNet,
}

impl PevfaNet {
    /// `chi(theta)` `[chi_dim]` from a decision part's rows ([`chi_rows`]):
    /// their mean through the encoder.
    pub fn chi(&self, rows: &Tensor) -> Result<Tensor> {
        self.encoder.forward(rows)?.mean(0)
    }

    /// `P(s, a, chi)` `[batch, 1]`. `chi` is the same for every row, so its
    /// share of the head's first layer is computed once ([`SharedSuffixNet`]).
    pub fn value(&self, obs: &Tensor, actions: &Tensor, chi: &Tensor) -> Result<Tensor> {
        self.value_of_obs_actions(&cat_columns(obs, actions)?, chi)
    }

    /// [`PevfaNet::value`] of the rows `obs_actions = [s, a]`.
    pub fn value_of_obs_actions(&self, obs_actions: &Tensor, chi: &Tensor) -> Result<Tensor> {
        self.head.forward(obs_actions, chi)
    }
}

/// What `chi` reads of a decision part: its last layer (`W [h, A]`, `b
/// [A]`) as the `A` rows `[W[:, j], b[j]]`, `[A, h + 1]`.
pub fn chi_rows(last: &Dense) -> Result<Tensor> {
    Tensor::cat(&[&last.w.t()?, &last.b.unsqueeze(1)?], 1)
}

/// A decision part as the policy losses read it: its network and, for a
/// frozen one (an archive cell's), `chi`'s rows computed once, not once per
/// use; a trained one's rows are read from its current weights.
#[derive(Clone)]
pub struct DecisionPart {
    pub net: MlpNet,
    rows: Option<Tensor>,
}

impl DecisionPart {
    /// A decision part whose weights change as it trains.
    pub fn live(net: MlpNet) -> Self {
        DecisionPart { net, rows: None }
    }

    /// A decision part that stays as it is.
    pub fn frozen(net: MlpNet) -> Result<Self> {
        let rows = Some(chi_rows(net.last())?);
        Ok(DecisionPart { net, rows })
    }

    pub fn chi_rows(&self) -> Result<Tensor> {
        match &self.rows {
            Some(rows) => Ok(rows.clone()),
            None => chi_rows(self.net.last()),
        }
    }
}

//! Which network a policy is: the tanh MLP of [`crate::nets::mlp`] (vector
//! observations, continuous actions) or the conv net of [`crate::nets::conv`]
//! (image observations, one Q-value per discrete action, acting by argmax).
//!
//! Encoded as a map with a `kind` tag: `{kind: "mlp", sizes: [...]}` or
//! `{kind: "conv", input, convs, hidden, outputs, conv_activation,
//! hidden_activation}`. A map without `kind` is an MLP layout (`{sizes}`),
//! as archives and checkpoints written before conv policies hold it.

use serde::{Deserialize, Serialize};

use crate::messages::env::TaskSpec;
use crate::nets::conv::ConvLayout;
use crate::nets::mlp::MlpLayout;
use crate::wire::array::DType;

/// A policy network's layout.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "Tagged", from = "Stored")]
pub enum PolicyLayout {
    Mlp(MlpLayout),
    Conv(ConvLayout),
}

#[derive(Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum Tagged {
    Mlp(MlpLayout),
    Conv(ConvLayout),
}

#[derive(Deserialize)]
#[serde(untagged)]
enum Stored {
    Tagged(Tagged),
    /// Before conv policies: an MLP's `{sizes}` alone.
    Untagged(LegacyMlp),
}

/// Exactly `{sizes}`: a map with any other key (an unknown `kind`) is an error.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LegacyMlp {
    sizes: Vec<usize>,
}

impl From<PolicyLayout> for Tagged {
    fn from(l: PolicyLayout) -> Self {
        match l {
            PolicyLayout::Mlp(m) => Tagged::Mlp(m),
            PolicyLayout::Conv(c) => Tagged::Conv(c),
        }
    }
}

impl From<Stored> for PolicyLayout {
    fn from(s: Stored) -> Self {
        match s {
            Stored::Tagged(Tagged::Mlp(m)) => PolicyLayout::Mlp(m),
            Stored::Untagged(LegacyMlp { sizes }) => PolicyLayout::Mlp(MlpLayout { sizes }),
            Stored::Tagged(Tagged::Conv(c)) => PolicyLayout::Conv(c),
        }
    }
}

impl From<MlpLayout> for PolicyLayout {
    fn from(m: MlpLayout) -> Self {
        PolicyLayout::Mlp(m)
    }
}

impl From<ConvLayout> for PolicyLayout {
    fn from(c: ConvLayout) -> Self {
        PolicyLayout::Conv(c)
    }
}

impl PolicyLayout {
    /// `"mlp"` or `"conv"`, as the encoding's tag.
    pub fn kind(&self) -> &'static str {
        match self {
            PolicyLayout::Mlp(_) => "mlp",
            PolicyLayout::Conv(_) => "conv",
        }
    }

    pub fn mlp(&self) -> Option<&MlpLayout> {
        match self {
            PolicyLayout::Mlp(m) => Some(m),
            PolicyLayout::Conv(_) => None,
        }
    }

    pub fn conv(&self) -> Option<&ConvLayout> {
        match self {
            PolicyLayout::Conv(c) => Some(c),
            PolicyLayout::Mlp(_) => None,
        }
    }

    /// Values in one observation.
    pub fn obs_dim(&self) -> usize {
        match self {
            PolicyLayout::Mlp(m) => m.obs_dim(),
            PolicyLayout::Conv(c) => c.obs_dim(),
        }
    }

    /// Values in one action on the wire: the MLP's outputs, or one action
    /// index for the conv net.
    pub fn act_dim(&self) -> usize {
        match self {
            PolicyLayout::Mlp(m) => m.act_dim(),
            PolicyLayout::Conv(_) => 1,
        }
    }

    /// Parameters of one policy (0 for a conv layout that does not fit together).
    pub fn num_params(&self) -> usize {
        match self {
            PolicyLayout::Mlp(m) => m.num_params(),
            PolicyLayout::Conv(c) => c.num_params(),
        }
    }

    /// The protocol's `layout` field: the MLP's sizes, empty for other networks.
    pub fn mlp_sizes(&self) -> Vec<u32> {
        self.mlp()
            .map(|m| m.sizes.iter().map(|&s| s as u32).collect())
            .unwrap_or_default()
    }

    /// One line for people: `mlp [11, 256, 256, 3]` or `conv [4, 84, 84] -> ... -> 6`.
    pub fn describe(&self) -> String {
        match self {
            PolicyLayout::Mlp(m) => format!("mlp {:?}", m.sizes),
            PolicyLayout::Conv(c) => {
                let convs: Vec<String> = c
                    .convs
                    .iter()
                    .map(|l| format!("{}x{}x{}/{}", l.filters, l.kernel, l.kernel, l.stride))
                    .collect();
                format!(
                    "conv {:?} -> {} -> dense {:?} -> {} Q-values",
                    c.input,
                    convs.join(" -> "),
                    c.hidden,
                    c.outputs
                )
            }
        }
    }

    /// Why this layout cannot drive `spec`'s task, if it cannot. The MLP
    /// reads f32 vectors and writes f32 actions; the conv net reads u8
    /// `[C, H, W]` frames and writes one action index (i64) of `outputs`
    /// actions.
    pub fn fits(&self, spec: &TaskSpec) -> Result<(), String> {
        let (obs, act) = (&spec.observation_space, &spec.action_space);
        let mut not = Vec::new();
        match self {
            PolicyLayout::Mlp(m) => {
                if !m.is_valid() {
                    not.push(format!("its layer sizes {:?} are not a network", m.sizes));
                }
                if obs.dtype != DType::F32 || obs.dim() != m.obs_dim() {
                    not.push(format!(
                        "it reads {} f32 observation values, the task sends {} {}",
                        m.obs_dim(),
                        obs.dim(),
                        obs.dtype.name()
                    ));
                }
                if act.dtype != DType::F32 || act.dim() != m.act_dim() {
                    not.push(format!(
                        "it writes {} continuous f32 action values, the task takes {} {}",
                        m.act_dim(),
                        act.dim(),
                        act.dtype.name()
                    ));
                }
            }
            PolicyLayout::Conv(c) => {
                if let Err(e) = c.places() {
                    not.push(e);
                }
                let shape: Vec<u64> = c.input.iter().map(|&d| d as u64).collect();
                if obs.dtype != DType::U8 || obs.shape != shape {
                    not.push(format!(
                        "it reads u8 frames {:?}, the task sends {} {:?}",
                        c.input,
                        obs.dtype.name(),
                        obs.shape
                    ));
                }
                let actions = discrete_actions(spec);
                if actions != Some(c.outputs) {
                    not.push(format!(
                        "it chooses among {} discrete actions, the task takes {}",
                        c.outputs,
                        match actions {
                            Some(k) => format!("{k} discrete actions"),
                            None => format!("{} {:?} actions", act.dtype.name(), act.shape),
                        }
                    ));
                }
            }
        }
        match not.is_empty() {
            true => Ok(()),
            false => Err(format!(
                "a {} policy cannot drive task {}: {}",
                self.kind(),
                spec.name,
                not.join("; ")
            )),
        }
    }
}

/// The number of actions of a discrete task (an i64 action of shape `[1]`
/// with bounds `[0, k - 1]`), or `None` for any other action space.
pub fn discrete_actions(spec: &TaskSpec) -> Option<usize> {
    let a = &spec.action_space;
    let (low, high) = (a.low.first()?, a.high.first()?);
    let k = high + 1.0;
    (a.dtype == DType::I64
        && a.shape == [1]
        && *low == 0.0
        && k >= 1.0
        && k.fract() == 0.0
        && k <= u32::MAX as f64)
        .then_some(k as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_round_trip_with_their_kind() {
        for l in [
            PolicyLayout::Mlp(MlpLayout::new(3, &[8], 2)),
            PolicyLayout::Conv(ConvLayout::dqn([4, 84, 84], 6)),
        ] {
            let bytes = rmp_serde::to_vec_named(&l).unwrap();
            let map = rmpv::decode::read_value(&mut bytes.as_slice()).unwrap();
            let kind = map
                .as_map()
                .unwrap()
                .iter()
                .find(|(k, _)| k.as_str() == Some("kind"))
                .map(|(_, v)| v.as_str().unwrap().to_string());
            assert_eq!(kind.as_deref(), Some(l.kind()));
            assert_eq!(rmp_serde::from_slice::<PolicyLayout>(&bytes).unwrap(), l);
        }
    }

    #[test]
    fn an_mlp_layout_without_a_kind_still_reads() {
        let old = rmp_serde::to_vec_named(&MlpLayout::new(3, &[8], 2)).unwrap();
        assert_eq!(
            rmp_serde::from_slice::<PolicyLayout>(&old).unwrap(),
            PolicyLayout::Mlp(MlpLayout::new(3, &[8], 2))
        );
        assert!(rmp_serde::from_slice::<PolicyLayout>(&[0x80]).is_err());
        #[derive(Serialize)]
        struct Unknown {
            kind: &'static str,
            sizes: Vec<usize>,
        }
        let unknown = Unknown {
            kind: "transformer",
            sizes: vec![3, 2],
        };
        let bytes = rmp_serde::to_vec_named(&unknown).unwrap();
        assert!(
            rmp_serde::from_slice::<PolicyLayout>(&bytes).is_err(),
            "an unknown kind is not an MLP"
        );
    }

    #[test]
    fn dims_and_sizes() {
        let c = PolicyLayout::Conv(ConvLayout::dqn([4, 84, 84], 6));
        assert_eq!((c.obs_dim(), c.act_dim()), (4 * 84 * 84, 1));
        assert!(c.mlp_sizes().is_empty());
        assert!(c.describe().starts_with("conv [4, 84, 84] -> 32x8x8/4"));
        let m = PolicyLayout::Mlp(MlpLayout::new(3, &[8], 2));
        assert_eq!(
            (m.obs_dim(), m.act_dim(), m.mlp_sizes()),
            (3, 2, vec![3, 8, 2])
        );
    }

    #[test]
    fn fits_says_what_does_not_match() {
        use crate::messages::env::BoxSpace;
        let hopper = crate::golden::task_spec();
        let mlp = PolicyLayout::Mlp(MlpLayout::new(11, &[8], 3));
        assert_eq!(mlp.fits(&hopper), Ok(()));
        let wrong = PolicyLayout::Mlp(MlpLayout::new(10, &[8], 3));
        assert!(wrong.fits(&hopper).unwrap_err().contains("reads 10 f32"));
        let conv = PolicyLayout::Conv(ConvLayout::dqn([2, 36, 36], 6));
        let err = conv.fits(&hopper).unwrap_err();
        assert!(
            err.contains("u8 frames") && err.contains("discrete"),
            "{err}"
        );
        let mut pong = hopper.clone();
        pong.observation_space = BoxSpace {
            shape: vec![2, 36, 36],
            low: vec![0.0; 2 * 36 * 36],
            high: vec![255.0; 2 * 36 * 36],
            dtype: DType::U8,
        };
        pong.action_space = BoxSpace {
            shape: vec![1],
            low: vec![0.0],
            high: vec![5.0],
            dtype: DType::I64,
        };
        assert_eq!(discrete_actions(&pong), Some(6));
        assert_eq!(conv.fits(&pong), Ok(()));
        assert!(mlp.fits(&pong).is_err());
        let mut float_frames = pong.clone();
        float_frames.observation_space.dtype = DType::F32;
        assert!(conv.fits(&float_frames).unwrap_err().contains("f32"));
        let five = PolicyLayout::Conv(ConvLayout::dqn([2, 36, 36], 5));
        assert!(five.fits(&pong).unwrap_err().contains("among 5"));
        assert_eq!(discrete_actions(&hopper), None);
    }
}

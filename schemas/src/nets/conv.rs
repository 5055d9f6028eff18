//! The convolutional policy network for image observations (Atari): convs,
//! then dense layers, then one output per discrete action (Q-values; the
//! action is their argmax):
//!
//! ```text
//! frames [C, H, W] (u8) / 255 -> Conv(f1, k1, s1) -> act -> ... -> Conv(fn, kn, sn) -> act
//!   -> flatten (channel, row, column) -> Dense(h1) -> act -> ... -> Dense(actions)
//! ```
//!
//! Convolutions are "valid" (no padding): an input of side `n` gives
//! `(n - k) / s + 1` (rounded down). Parameters are one flat `f32` vector,
//! layer by layer: a conv's `W [filters, in_channels, k, k]` row-major then
//! `b [filters]`; a dense layer's `W [in, out]` row-major then `b [out]`
//! (as [`crate::nets::mlp`]). [`forward`] is the reference arithmetic, in plain
//! loops: the optimizer's batched networks agree with it to about 1e-5.
//!
//! The paper's Pong network (van Hasselt et al. 2016, as the paper cites
//! it) is [`ConvLayout::dqn`]: convs of 32 8x8 filters at stride 4, 64 4x4
//! at 2, 64 3x3 at 1, a dense layer of 512, ReLU after each. The official
//! CCQD code applies no activation after its convs and a leaky ReLU after
//! the dense layer: `conv_activation = Linear`, `hidden_activation = LeakyRelu`.

use serde::{Deserialize, Serialize};

/// A nonlinearity of the conv network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Nonlinearity {
    Linear,
    Relu,
    /// Slope 0.01 below zero (flax's and PyTorch's default).
    LeakyRelu,
}

impl Nonlinearity {
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Nonlinearity::Linear => x,
            Nonlinearity::Relu => x.max(0.0),
            Nonlinearity::LeakyRelu => {
                if x > 0.0 {
                    x
                } else {
                    0.01 * x
                }
            }
        }
    }
}

/// One convolution: `filters` output channels, a `kernel x kernel` window
/// moved by `stride`, no padding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvLayer {
    pub filters: usize,
    pub kernel: usize,
    pub stride: usize,
}

/// The layout of a conv policy.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvLayout {
    /// `[channels, height, width]` of one observation.
    pub input: [usize; 3],
    pub convs: Vec<ConvLayer>,
    /// Dense hidden layer sizes after the convs.
    pub hidden: Vec<usize>,
    /// One output per action.
    pub outputs: usize,
    pub conv_activation: Nonlinearity,
    pub hidden_activation: Nonlinearity,
}

/// A layer's place in the flat parameter vector and its shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerPlace {
    /// Weight offset, bias offset, input `[c, h, w]`, the conv, output `[f, h', w']`.
    Conv {
        w: usize,
        b: usize,
        input: [usize; 3],
        conv: ConvLayer,
        output: [usize; 3],
    },
    /// Weight offset, bias offset, fan in, fan out.
    Dense {
        w: usize,
        b: usize,
        fan_in: usize,
        fan_out: usize,
    },
}

impl ConvLayout {
    /// The paper's Pong network for `input` frames and `actions` actions.
    pub fn dqn(input: [usize; 3], actions: usize) -> Self {
        ConvLayout {
            input,
            convs: vec![
                ConvLayer {
                    filters: 32,
                    kernel: 8,
                    stride: 4,
                },
                ConvLayer {
                    filters: 64,
                    kernel: 4,
                    stride: 2,
                },
                ConvLayer {
                    filters: 64,
                    kernel: 3,
                    stride: 1,
                },
            ],
            hidden: vec![512],
            outputs: actions,
            conv_activation: Nonlinearity::Relu,
            hidden_activation: Nonlinearity::Relu,
        }
    }

    /// Every layer in order, or why the layout does not fit together.
    pub fn places(&self) -> Result<Vec<LayerPlace>, String> {
        let [c, h, w] = self.input;
        if c == 0 || h == 0 || w == 0 {
            return Err(format!("input {:?} has a zero side", self.input));
        }
        if self.outputs == 0 || self.hidden.contains(&0) {
            return Err("dense layers and outputs need at least one unit".into());
        }
        let mut out = Vec::new();
        let (mut off, mut shape) = (0, self.input);
        for (l, &conv) in self.convs.iter().enumerate() {
            let ConvLayer {
                filters,
                kernel,
                stride,
            } = conv;
            if filters == 0 || kernel == 0 || stride == 0 {
                return Err(format!(
                    "conv {l}: filters, kernel and stride must be positive"
                ));
            }
            let [ci, hi, wi] = shape;
            if kernel > hi || kernel > wi {
                return Err(format!(
                    "conv {l}: a {kernel}x{kernel} kernel does not fit its {hi}x{wi} input"
                ));
            }
            let output = [
                filters,
                (hi - kernel) / stride + 1,
                (wi - kernel) / stride + 1,
            ];
            let n_w = [filters, ci, kernel, kernel]
                .iter()
                .try_fold(1usize, |a, &d| a.checked_mul(d))
                .ok_or_else(|| format!("conv {l}: too many weights"))?;
            out.push(LayerPlace::Conv {
                w: off,
                b: off + n_w,
                input: shape,
                conv,
                output,
            });
            off = off
                .checked_add(n_w + filters)
                .ok_or("too many parameters")?;
            shape = output;
        }
        let too_many = || "too many parameters".to_string();
        let mut fan_in = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(too_many)?;
        for &fan_out in self.hidden.iter().chain(std::iter::once(&self.outputs)) {
            let n_w = fan_in.checked_mul(fan_out).ok_or_else(too_many)?;
            out.push(LayerPlace::Dense {
                w: off,
                b: off.checked_add(n_w).ok_or_else(too_many)?,
                fan_in,
                fan_out,
            });
            off = off.checked_add(n_w + fan_out).ok_or_else(too_many)?;
            fan_in = fan_out;
        }
        Ok(out)
    }

    /// Values in one observation (`C * H * W`).
    pub fn obs_dim(&self) -> usize {
        self.input.iter().product()
    }

    /// Number of parameters of one policy (0 for a layout that does not fit).
    pub fn num_params(&self) -> usize {
        self.places().map_or(0, |places| match places.last() {
            Some(LayerPlace::Dense { b, fan_out, .. }) => b + fan_out,
            _ => 0,
        })
    }
}

/// Q-values of one observation (`obs`: the frame values, `C * H * W` of
/// them in `[0, 255]`, channel-major), by the reference arithmetic. `places`
/// comes from [`ConvLayout::places`]; `theta` must hold exactly the
/// layout's parameters and `obs` one observation, else an error says which.
pub fn forward(
    layout: &ConvLayout,
    places: &[LayerPlace],
    theta: &[f32],
    obs: &[f32],
) -> Result<Vec<f32>, String> {
    if theta.len() != layout.num_params() || obs.len() != layout.obs_dim() || places.is_empty() {
        return Err(format!(
            "{} parameters and {} observation values for a layout of {} and {}",
            theta.len(),
            obs.len(),
            layout.num_params(),
            layout.obs_dim()
        ));
    }
    let mut x: Vec<f32> = obs.iter().map(|v| v / 255.0).collect();
    let last = places.len().saturating_sub(1);
    for (l, place) in places.iter().enumerate() {
        x = match *place {
            LayerPlace::Conv {
                w,
                b,
                input: [ci, hi, wi],
                conv:
                    ConvLayer {
                        kernel: k,
                        stride: s,
                        ..
                    },
                output: [f, ho, wo],
            } => {
                let mut y = vec![0.0f32; f * ho * wo];
                for o in 0..f {
                    for r in 0..ho {
                        for c in 0..wo {
                            let mut acc = theta[b + o];
                            for i in 0..ci {
                                for dr in 0..k {
                                    let row = &x[(i * hi + r * s + dr) * wi + c * s..][..k];
                                    let wrow = &theta[w + ((o * ci + i) * k + dr) * k..][..k];
                                    for (xv, wv) in row.iter().zip(wrow) {
                                        acc += xv * wv;
                                    }
                                }
                            }
                            y[(o * ho + r) * wo + c] = layout.conv_activation.apply(acc);
                        }
                    }
                }
                y
            }
            LayerPlace::Dense {
                w,
                b,
                fan_in,
                fan_out,
            } => {
                let mut y = theta[b..b + fan_out].to_vec();
                for (xk, row) in x
                    .iter()
                    .zip(theta[w..w + fan_in * fan_out].chunks_exact(fan_out))
                {
                    for (yj, wj) in y.iter_mut().zip(row) {
                        *yj += xk * wj;
                    }
                }
                if l < last {
                    y.iter_mut()
                        .for_each(|v| *v = layout.hidden_activation.apply(*v));
                }
                y
            }
        };
    }
    Ok(x)
}

/// The greedy action: the first index of the largest Q-value.
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dqn_layout_has_the_papers_shapes_and_size() {
        let l = ConvLayout::dqn([4, 84, 84], 6);
        let places = l.places().unwrap();
        let outputs: Vec<[usize; 3]> = places
            .iter()
            .filter_map(|p| match p {
                LayerPlace::Conv { output, .. } => Some(*output),
                _ => None,
            })
            .collect();
        assert_eq!(outputs, vec![[32, 20, 20], [64, 9, 9], [64, 7, 7]]);
        // 32*4*8*8+32 + 64*32*4*4+64 + 64*64*3*3+64 + 3136*512+512 + 512*6+6
        assert_eq!(l.num_params(), 1_687_206);
        // One frame, as the official code: its 1.68 M parameters (less its
        // unused 2-unit layer), the paper's "1.6 million".
        assert_eq!(ConvLayout::dqn([1, 84, 84], 6).num_params(), 1_681_062);
    }

    #[test]
    fn layouts_that_do_not_fit_say_why() {
        let mut l = ConvLayout::dqn([1, 8, 8], 2);
        assert!(l.places().unwrap_err().contains("does not fit"));
        assert_eq!(l.num_params(), 0);
        l = ConvLayout::dqn([0, 84, 84], 2);
        assert!(l.places().unwrap_err().contains("zero side"));
        l = ConvLayout::dqn([1, 84, 84], 0);
        assert!(l.places().is_err());
    }

    #[test]
    fn forward_matches_a_hand_computed_net() {
        // One 2x2 conv at stride 1 on a 1x3x3 input (a 1x2x2 map), then 2 outputs.
        let l = ConvLayout {
            input: [1, 3, 3],
            convs: vec![ConvLayer {
                filters: 1,
                kernel: 2,
                stride: 1,
            }],
            hidden: vec![],
            outputs: 2,
            conv_activation: Nonlinearity::Relu,
            hidden_activation: Nonlinearity::Relu,
        };
        let places = l.places().unwrap();
        assert_eq!(l.num_params(), 4 + 1 + 4 * 2 + 2);
        let conv_w = [1.0, -1.0, 0.5, 2.0];
        let conv_b = -0.01;
        let dense_w = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0, -1.0, 2.0]; // [4, 2]
        let dense_b = [0.1, -0.1];
        let theta: Vec<f32> = conv_w
            .iter()
            .chain([conv_b].iter())
            .chain(dense_w.iter())
            .chain(dense_b.iter())
            .copied()
            .collect();
        let obs: Vec<f32> = (0..9).map(|v| (v * 25) as f32).collect();
        let x: Vec<f32> = obs.iter().map(|v| v / 255.0).collect();
        let mut h = [0.0f32; 4];
        for r in 0..2 {
            for c in 0..2 {
                let v = conv_b
                    + x[r * 3 + c] * conv_w[0]
                    + x[r * 3 + c + 1] * conv_w[1]
                    + x[(r + 1) * 3 + c] * conv_w[2]
                    + x[(r + 1) * 3 + c + 1] * conv_w[3];
                h[r * 2 + c] = v.max(0.0);
            }
        }
        let want: Vec<f32> = (0..2)
            .map(|j| dense_b[j] + (0..4).map(|k| h[k] * dense_w[k * 2 + j]).sum::<f32>())
            .collect();
        let got = forward(&l, &places, &theta, &obs).unwrap();
        assert!(forward(&l, &places, &theta[1..], &obs).is_err());
        assert!(forward(&l, &places, &theta, &obs[1..]).is_err());
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
        }
        assert_eq!(argmax(&[0.1, 0.3, 0.3, -1.0]), 1);
        assert_eq!(Nonlinearity::LeakyRelu.apply(-2.0), -0.02);
    }
}

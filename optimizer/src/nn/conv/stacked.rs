//! `n` conv networks of one architecture as one ([`Stack`]'s layout: each
//! tensor `[n, ...]`), for the paths off the CPU. A convolution of every
//! member is one gather of all their patches by a fixed index (the
//! unfolding of [`super::im2col`]; its backward pass adds each patch's
//! gradient back, as [`super::col2im`]) and one batched product with the
//! members' weights: two kernels a layer on a GPU, where one network at a
//! time takes a few per member.
//!
//! Between convolutions a sample's values stay as the product leaves them,
//! position-major (`[H', W', F]`), and the next layer's index reads them
//! so; the first dense layer gets them channel-major, as the protocol
//! flattens them.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use ccqd_schemas::nets::conv::LayerPlace;

use super::{activation, Conv};
use crate::nn::activation::Activation;
use crate::nn::stacked::{Stack, StackedDense};

/// How a sample's values are laid out.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Order {
    /// `[C, H, W]`: the frames, and the protocol's flattening.
    ChannelMajor,
    /// `[H, W, C]`: a stacked convolution's output.
    PositionMajor,
}

/// One convolution of every member: `x [n * batch, values]` (member-major)
/// -> `[n * batch, H' * W' * F]`, position-major.
#[derive(Clone, Debug)]
struct StackedConv2d {
    /// Per output position and weight column `(channel, dr, dc)`, the
    /// input value it reads: a u32 `[H' * W' * C * k * k]`.
    patches: Tensor,
    /// `[n, F, C, k, k]`.
    w: Tensor,
    /// `[n, 1, F]`.
    b: Tensor,
    positions: usize,
    width: usize,
    filters: usize,
    act: Activation,
}

impl StackedConv2d {
    fn forward(&self, x: &Tensor, n: usize) -> Result<Tensor> {
        let rows = x.dim(0)?;
        let batch = rows / n;
        let cols =
            x.index_select(&self.patches, 1)?
                .reshape((n, batch * self.positions, self.width))?;
        // `[n, C k k, F]`: the weights read transposed in place.
        let w = self
            .w
            .reshape((n, self.filters, self.width))?
            .transpose(1, 2)?;
        let y = self
            .act
            .apply_tensor(&cols.matmul(&w)?.broadcast_add(&self.b)?)?;
        y.reshape((rows, self.positions * self.filters))
    }
}

/// For a convolution of `input [c, h, w]` (laid out as `order`) by a
/// `k x k` window at stride `s`: per output position, row-major, and per
/// weight column `(channel, dr, dc)`, the offset of the value it reads.
fn patch_index(input: [usize; 3], k: usize, s: usize, order: Order) -> Vec<u32> {
    let [c, h, w] = input;
    let (ho, wo) = ((h - k) / s + 1, (w - k) / s + 1);
    let mut index = Vec::with_capacity(ho * wo * c * k * k);
    for r in 0..ho {
        for q in 0..wo {
            for i in 0..c {
                for dr in 0..k {
                    for dc in 0..k {
                        let (y, x) = (r * s + dr, q * s + dc);
                        let at = match order {
                            Order::ChannelMajor => (i * h + y) * w + x,
                            Order::PositionMajor => (y * w + x) * c + i,
                        };
                        index.push(at as u32);
                    }
                }
            }
        }
    }
    index
}

#[derive(Clone, Debug)]
enum StackedLayer {
    Conv(StackedConv2d),
    Dense(StackedDense),
}

/// `n` conv networks as one module: `frames [n, batch, C * H * W]` (member
/// `k`'s rows through member `k`'s weights) -> `[n, batch, actions]`.
#[derive(Clone, Debug)]
pub struct StackedConvNet {
    input: [usize; 3],
    layers: Vec<StackedLayer>,
    n: usize,
    what: &'static str,
}

impl Conv {
    /// The `stack` of these networks on the tensors `vb` holds (named as
    /// [`Conv::shapes`], shaped as [`Stack::shapes`]).
    pub fn build_stacked(&self, stack: &Stack, vb: &VarBuilder) -> Result<StackedConvNet> {
        let (n, shapes) = (stack.len(), stack.shapes());
        if shapes.len() != 2 * self.places.len() {
            candle_core::bail!(
                "{}: a stack of {} tensors for a conv network of {}",
                stack.what(),
                shapes.len(),
                2 * self.places.len()
            );
        }
        let last = self.places.len() - 1;
        let mut order = Order::ChannelMajor;
        let layers = self
            .places
            .iter()
            .enumerate()
            .map(|(l, place)| {
                let (wn, ws) = &shapes[2 * l];
                let (bn, bs) = &shapes[2 * l + 1];
                let (w, b) = (vb.get(ws.as_slice(), wn)?, vb.get(bs.as_slice(), bn)?);
                Ok(match *place {
                    LayerPlace::Conv {
                        input,
                        conv,
                        output: [f, ho, wo],
                        ..
                    } => {
                        let index = patch_index(input, conv.kernel, conv.stride, order);
                        order = Order::PositionMajor;
                        StackedLayer::Conv(StackedConv2d {
                            patches: Tensor::from_vec(index.clone(), index.len(), w.device())?,
                            w,
                            b,
                            positions: ho * wo,
                            width: input[0] * conv.kernel * conv.kernel,
                            filters: f,
                            act: activation(self.layout.conv_activation),
                        })
                    }
                    LayerPlace::Dense { .. } => StackedLayer::Dense(StackedDense {
                        w,
                        b,
                        act: match l == last {
                            true => Activation::Linear,
                            false => activation(self.layout.hidden_activation),
                        },
                    }),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(StackedConvNet {
            input: self.layout.input,
            layers,
            n,
            what: stack.what(),
        })
    }
}

impl Module for StackedConvNet {
    fn forward(&self, frames: &Tensor) -> Result<Tensor> {
        let (n, batch, values) = frames.dims3()?;
        let [c, h, w] = self.input;
        if n != self.n || values != c * h * w {
            candle_core::bail!(
                "{}: frames of shape {:?} for a stack of {} networks of {c}x{h}x{w} frames",
                self.what,
                frames.shape(),
                self.n
            );
        }
        // `[n * batch, values]` through the convolutions, `[n, batch, values]` after.
        let mut x = (frames / 255.0)?.reshape((n * batch, values))?;
        let mut last_conv = None;
        let mut dense_yet = false;
        for layer in &self.layers {
            x = match layer {
                StackedLayer::Conv(conv) => {
                    last_conv = Some(conv);
                    conv.forward(&x, n)?
                }
                StackedLayer::Dense(dense) => {
                    if !dense_yet {
                        // The first dense layer reads the protocol's flattening.
                        if let Some(conv) = last_conv {
                            x = x
                                .reshape((n * batch, conv.positions, conv.filters))?
                                .transpose(1, 2)?
                                .contiguous()?;
                        }
                        x = x.reshape((n, batch, ()))?;
                        dense_yet = true;
                    }
                    dense.forward(&x)?
                }
            };
        }
        Ok(x)
    }
}

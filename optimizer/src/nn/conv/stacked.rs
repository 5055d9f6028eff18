//! `n` conv networks of one architecture as one ([`Stack`]'s layout: each
//! tensor `[n, ...]`), for the paths off the CPU. A convolution of every
//! member is one unfolding of all their inputs into patches (the patches
//! of [`super::im2col`]) and one batched product with the members'
//! weights, a handful of kernels a layer on a GPU, where one network at a
//! time takes a few per member.
//!
//! The unfolding is two gathers by fixed indices, of the window rows and
//! then of the window columns, and a copy into the weights' column order.
//! A gather's backward pass is candle's `index_add`, which runs a thread
//! per value beside the gathered axis and loops over the gathered
//! indices: gathering one axis at a time keeps those loops at `H' k` (or
//! `W' k`) with a thread per other value, where one gather of whole
//! patches would loop over every patch value of a sample on a thread per
//! sample.
//!
//! A sample's values go in and out channel-major, as the protocol lays
//! them out.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use ccqd_schemas::nets::conv::LayerPlace;

use super::Conv;
use crate::nn::activation::Activation;
use crate::nn::ops::dense_on_backend;
use crate::nn::stacked::{Stack, StackedDense};

/// One convolution of every member: `x [n * batch, C * H * W]`
/// (member-major, channel-major) -> `[n * batch, F * H' * W']`.
#[derive(Clone, Debug)]
struct StackedConv2d {
    /// The input rows each window row reads, per output row: a u32
    /// `[H' * k]`; likewise the columns, `[W' * k]`.
    rows: Tensor,
    cols: Tensor,
    /// `[n, F, C, k, k]`.
    w: Tensor,
    /// `[n, 1, F]`.
    b: Tensor,
    input: [usize; 3],
    kernel: usize,
    output: [usize; 3],
    act: Activation,
}

impl StackedConv2d {
    fn new(
        input: [usize; 3],
        kernel: usize,
        stride: usize,
        output: [usize; 3],
        w: Tensor,
        b: Tensor,
        act: Activation,
    ) -> Result<Self> {
        let [_, ho, wo] = output;
        let window = |outputs: usize| -> Vec<u32> {
            (0..outputs)
                .flat_map(|o| (0..kernel).map(move |d| (o * stride + d) as u32))
                .collect()
        };
        let (rows, cols) = (window(ho), window(wo));
        Ok(StackedConv2d {
            rows: Tensor::from_vec(rows, ho * kernel, w.device())?,
            cols: Tensor::from_vec(cols, wo * kernel, w.device())?,
            w,
            b,
            input,
            kernel,
            output,
            act,
        })
    }

    fn forward(&self, x: &Tensor, n: usize) -> Result<Tensor> {
        let rows = x.dim(0)?;
        let (batch, k) = (rows / n, self.kernel);
        let ([c, h, w], [f, ho, wo]) = (self.input, self.output);
        // `[rows, C, H' k, W' k]`, then each patch's values in the weights'
        // order `(c, dr, dc)`: `[n, batch H' W', C k k]`.
        let windows = x
            .reshape((rows, c, h, w))?
            .index_select(&self.rows, 2)?
            .index_select(&self.cols, 3)?;
        let patches = windows
            .reshape(vec![rows, c, ho, k, wo, k])?
            .permute([0, 2, 4, 1, 3, 5])?
            .contiguous()?
            .reshape((n, batch * ho * wo, c * k * k))?;
        // `[n, C k k, F]`: the weights read transposed in place.
        let w = self.w.reshape((n, f, c * k * k))?.transpose(1, 2)?;
        let y = dense_on_backend(&patches, &w, &self.b, self.act)?;
        // Channel-major again: `[rows, F H' W']`.
        y.reshape((rows, ho * wo, f))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((rows, f * ho * wo))
    }
}

#[derive(Clone, Debug)]
enum StackedLayer {
    Conv(StackedConv2d),
    Dense(StackedDense),
}

/// `n` conv networks (or a range of their layers, [`Conv::build_stacked_layers`])
/// as one module: `x [n, batch, values]` (member `k`'s rows through member
/// `k`'s weights) -> `[n, batch, values']`. The values in and out are as
/// the protocol lays them out, channel-major: the frames (in `[0, 255]`)
/// for a part from layer 0, the previous layer's output for a later part.
#[derive(Clone, Debug)]
pub struct StackedConvNet {
    /// Whether the first layer reads frames (values in `[0, 255]`).
    frames_in: bool,
    inputs: usize,
    layers: Vec<StackedLayer>,
    n: usize,
    what: &'static str,
}

impl Conv {
    /// The `stack` of these networks on the tensors `vb` holds (named as
    /// [`Conv::shapes`], shaped as [`Stack::shapes`]).
    pub fn build_stacked(&self, stack: &Stack, vb: &VarBuilder) -> Result<StackedConvNet> {
        self.build_stacked_layers(stack, vb, 0..self.places.len())
    }

    /// Layers `range` of the `stack` of these networks (a stack of those
    /// layers' tensors, named as [`Conv::shapes`] names them), as
    /// [`Conv::build_layers`] builds one network's.
    pub fn build_stacked_layers(
        &self,
        stack: &Stack,
        vb: &VarBuilder,
        range: std::ops::Range<usize>,
    ) -> Result<StackedConvNet> {
        let (n, shapes) = (stack.len(), stack.shapes());
        if shapes.len() != 2 * range.len() {
            candle_core::bail!(
                "{}: a stack of {} tensors for {} layers",
                stack.what(),
                shapes.len(),
                range.len()
            );
        }
        let first = range.start;
        let what = format!("{}: ", stack.what());
        let layers = self
            .layer_tensors(vb, range, &shapes, &what)?
            .into_iter()
            .map(|(place, w, b, act)| match place {
                LayerPlace::Conv {
                    input,
                    conv,
                    output,
                    ..
                } => StackedConv2d::new(input, conv.kernel, conv.stride, output, w, b, act)
                    .map(StackedLayer::Conv),
                LayerPlace::Dense { .. } => Ok(StackedLayer::Dense(StackedDense { w, b, act })),
            })
            .collect::<Result<Vec<_>>>()?;
        let inputs = match self.places[first] {
            LayerPlace::Conv {
                input: [c, h, w], ..
            } => c * h * w,
            LayerPlace::Dense { fan_in, .. } => fan_in,
        };
        Ok(StackedConvNet {
            frames_in: first == 0,
            inputs,
            layers,
            n,
            what: stack.what(),
        })
    }
}

impl StackedConvNet {
    /// The members `ids` (a u32 `[k]`, repeats allowed) as a stack of
    /// `k`: one gather per tensor, and each member's gradient is the sum
    /// of its copies'.
    pub fn select(&self, ids: &Tensor) -> Result<Self> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(match l {
                    StackedLayer::Conv(c) => StackedLayer::Conv(StackedConv2d {
                        w: c.w.index_select(ids, 0)?,
                        b: c.b.index_select(ids, 0)?,
                        ..c.clone()
                    }),
                    StackedLayer::Dense(d) => StackedLayer::Dense(StackedDense {
                        w: d.w.index_select(ids, 0)?,
                        b: d.b.index_select(ids, 0)?,
                        act: d.act,
                    }),
                })
            })
            .collect::<Result<_>>()?;
        Ok(StackedConvNet {
            layers,
            n: ids.dim(0)?,
            ..self.clone()
        })
    }
}

impl Module for StackedConvNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, batch, values) = x.dims3()?;
        if n == 0 || n != self.n || values != self.inputs {
            candle_core::bail!(
                "{}: input of shape {:?} for a stack of {} networks of {} inputs",
                self.what,
                x.shape(),
                self.n,
                self.inputs
            );
        }
        let x = match self.frames_in {
            true => (x / 255.0)?,
            false => x.clone(),
        };
        // `[n * batch, values]` through the convolutions, `[n, batch,
        // values]` through the dense layers.
        let mut x = x.reshape((n * batch, values))?;
        for layer in &self.layers {
            x = match layer {
                StackedLayer::Conv(conv) => conv.forward(&x, n)?,
                StackedLayer::Dense(dense) => dense.forward(&x.reshape((n, batch, ()))?)?,
            };
        }
        x.reshape((n, batch, ()))
    }
}

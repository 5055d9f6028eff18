//! Convolutional networks (the Atari policy, `ccqd_schemas::nets::conv`): [`Conv`]
//! is the architecture (its flat parameter layout, the protocol's, and
//! initialisation); [`ConvNet`] the network as a candle `Module`, its
//! tensors taken from a `VarBuilder`.
//!
//! A convolution is an unfolding of its input into patches ([`im2col`],
//! one row per output position, one column per weight) and a product with
//! the weights, so it runs on the same single-threaded product as every
//! dense layer ([`super::ops::dense`]) and keeps the one-thread-per-network
//! rule of [`super`]; the unfolding's backward pass folds the gradients back
//! ([`col2im`], adding overlapping patches). Off the CPU it is candle's own
//! `conv2d`. `tests` checks both against each other and against the
//! protocol's reference forward.

use candle_core::{CpuStorage, CustomOp1, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use ccqd_schemas::nets::conv::{ConvLayout, LayerPlace, Nonlinearity};
use rand::Rng;

use super::activation::Activation;
use super::ops::dense;
use super::params::Shapes;

/// The activation of the protocol's nonlinearity.
fn activation(n: Nonlinearity) -> Activation {
    match n {
        Nonlinearity::Linear => Activation::Linear,
        Nonlinearity::Relu => Activation::Relu,
        Nonlinearity::LeakyRelu => Activation::LeakyRelu(0.01),
    }
}

/// A conv policy's architecture: the protocol's layout, checked.
#[derive(Clone, Debug, PartialEq)]
pub struct Conv {
    pub layout: ConvLayout,
    places: Vec<LayerPlace>,
}

impl Conv {
    pub fn new(layout: ConvLayout) -> std::result::Result<Self, String> {
        let places = layout.places()?;
        Ok(Conv { layout, places })
    }

    pub fn num_params(&self) -> usize {
        self.layout.num_params()
    }

    /// Tensor names and shapes in flat order: `{l}.weight`, `{l}.bias` per
    /// layer (a conv's weight `[filters, channels, k, k]`, a dense one's `[in, out]`).
    pub fn shapes(&self) -> Shapes {
        self.places
            .iter()
            .enumerate()
            .flat_map(|(l, p)| {
                let (w, b) = match *p {
                    LayerPlace::Conv {
                        input: [c, _, _],
                        conv,
                        ..
                    } => (
                        vec![conv.filters, c, conv.kernel, conv.kernel],
                        conv.filters,
                    ),
                    LayerPlace::Dense {
                        fan_in, fan_out, ..
                    } => (vec![fan_in, fan_out], fan_out),
                };
                [(format!("{l}.weight"), w), (format!("{l}.bias"), vec![b])]
            })
            .collect()
    }

    /// LeCun-uniform weights U(+-sqrt(3 / fan_in)) (a conv's fan in is
    /// `channels * k * k`), zero biases: the MLPs' initialisation.
    pub fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        let mut p = Vec::with_capacity(self.num_params());
        for (_, shape) in self.shapes() {
            if shape.len() == 1 {
                p.extend(std::iter::repeat_n(0.0, shape[0]));
            } else {
                let n: usize = shape.iter().product();
                let fan_in = if shape.len() == 4 {
                    n / shape[0]
                } else {
                    shape[0]
                };
                let lim = (3.0 / fan_in as f32).sqrt();
                p.extend((0..n).map(|_| rng.random_range(-lim..lim)));
            }
        }
        p
    }

    /// Layers in the network (convolutions and dense layers).
    pub fn num_layers(&self) -> usize {
        self.places.len()
    }

    /// Parameters of the first `k` layers (a representation's, cut at `k`).
    pub fn params_before(&self, k: usize) -> usize {
        self.shapes()
            .iter()
            .take(2 * k)
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// The network on the tensors `vb` holds (names as [`Conv::shapes`]).
    pub fn build(&self, vb: &VarBuilder) -> Result<ConvNet> {
        self.build_layers(vb, 0..self.places.len())
    }

    /// Layers `range` of the network, on the tensors `vb` holds for them
    /// (names as [`Conv::shapes`], `{l}.weight` with `l` the layer's index
    /// in the whole network). A part from layer 0 takes frames; a later one
    /// the previous layer's output.
    pub fn build_layers(&self, vb: &VarBuilder, range: std::ops::Range<usize>) -> Result<ConvNet> {
        let shapes = self.shapes();
        let first = range.start;
        let layers = self
            .layer_tensors(vb, range, shapes.get(2 * first..).unwrap_or(&[]), "")?
            .into_iter()
            .map(|(place, w, b, act)| match place {
                LayerPlace::Conv {
                    input,
                    conv,
                    output,
                    ..
                } => Layer::Conv(Conv2d {
                    w,
                    b,
                    input,
                    kernel: conv.kernel,
                    stride: conv.stride,
                    output,
                    act,
                }),
                LayerPlace::Dense { .. } => Layer::Dense { w, b, act },
            })
            .collect();
        Ok(ConvNet {
            input: self.layout.input,
            frames_in: first == 0,
            layers,
        })
    }

    /// Layers `range`, each with its weight and bias from `vb` (named and
    /// shaped as `shapes`, the range's tensors in order) and its
    /// activation (the output layer's is linear); `what` names a stack in
    /// errors.
    fn layer_tensors(
        &self,
        vb: &VarBuilder,
        range: std::ops::Range<usize>,
        shapes: &[(String, Vec<usize>)],
        what: &str,
    ) -> Result<Vec<(LayerPlace, Tensor, Tensor, Activation)>> {
        if range.start >= range.end || range.end > self.places.len() {
            candle_core::bail!(
                "{what}layers {range:?} of a network of {} layers",
                self.places.len()
            );
        }
        if shapes.len() < 2 * range.len() {
            candle_core::bail!("{what}{} tensors for {} layers", shapes.len(), range.len());
        }
        let last = self.places.len() - 1;
        let first = range.start;
        self.places[range]
            .iter()
            .enumerate()
            .map(|(k, &place)| {
                let (wn, ws) = &shapes[2 * k];
                let (bn, bs) = &shapes[2 * k + 1];
                let act = match place {
                    LayerPlace::Conv { .. } => activation(self.layout.conv_activation),
                    LayerPlace::Dense { .. } if first + k == last => Activation::Linear,
                    LayerPlace::Dense { .. } => activation(self.layout.hidden_activation),
                };
                Ok((
                    place,
                    vb.get(ws.as_slice(), wn)?,
                    vb.get(bs.as_slice(), bn)?,
                    act,
                ))
            })
            .collect()
    }
}

#[derive(Clone, Debug)]
enum Layer {
    Conv(Conv2d),
    Dense {
        w: Tensor,
        b: Tensor,
        act: Activation,
    },
}

/// One convolution layer: `act(conv(x, w) + b)`, `x [batch, C, H, W]` ->
/// `[batch, F, H', W']`.
#[derive(Clone, Debug)]
pub struct Conv2d {
    /// `[F, C, k, k]`.
    pub w: Tensor,
    /// `[F]`.
    pub b: Tensor,
    pub input: [usize; 3],
    pub kernel: usize,
    pub stride: usize,
    pub output: [usize; 3],
    pub act: Activation,
}

impl Module for Conv2d {
    /// Unfolded on the CPU, candle's `conv2d` elsewhere.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match x.device().is_cpu() {
            true => self.unfolded(x),
            false => self.composed(x),
        }
    }
}

impl Conv2d {
    /// The convolution as patches times weights, on one thread.
    fn unfolded(&self, x: &Tensor) -> Result<Tensor> {
        let batch = x.dim(0)?;
        let [f, ho, wo] = self.output;
        let cols = im2col(&x.contiguous()?, self.input, self.kernel, self.stride)?;
        // [batch * H' * W', C k k] x [C k k, F]: the weights read transposed in place.
        let y = dense(&cols, &self.w.flatten_from(1)?.t()?, &self.b, self.act)?;
        y.reshape((batch, ho, wo, f))?
            .permute((0, 3, 1, 2))?
            .contiguous()
    }

    /// The convolution from candle's own ops (the path off the CPU).
    fn composed(&self, x: &Tensor) -> Result<Tensor> {
        let f = self.output[0];
        let z = x.conv2d(&self.w, 0, self.stride, 1, 1)?;
        self.act
            .apply_tensor(&z.broadcast_add(&self.b.reshape((1, f, 1, 1))?)?)
    }
}

/// A conv policy as a candle module: `frames [batch, C * H * W]` (values in
/// `[0, 255]`, as f32) -> Q-values `[batch, actions]`.
#[derive(Clone, Debug)]
pub struct ConvNet {
    input: [usize; 3],
    /// Whether the first layer is the network's (its input frames), not a
    /// later part's (see [`Conv::build_layers`]).
    frames_in: bool,
    layers: Vec<Layer>,
}

impl Module for ConvNet {
    fn forward(&self, frames: &Tensor) -> Result<Tensor> {
        let batch = frames.dim(0)?;
        let [c, h, w] = self.input;
        let mut x = match self.frames_in {
            true => (frames / 255.0)?.reshape((batch, c, h, w))?,
            false => frames.clone(),
        };
        for layer in &self.layers {
            x = match layer {
                Layer::Conv(conv) => {
                    let [c, h, w] = conv.input;
                    conv.forward(&x.reshape((batch, c, h, w))?)?
                }
                Layer::Dense { w, b, act } => dense(&x.flatten_from(1)?, w, b, *act)?,
            };
        }
        Ok(x)
    }
}

/// The patches of `x [batch, C, H, W]` (contiguous): `[batch * H' * W', C * k * k]`,
/// row `(n, r, c)`, column `(channel, dr, dc)`, as the weights are laid out.
pub fn im2col(x: &Tensor, input: [usize; 3], kernel: usize, stride: usize) -> Result<Tensor> {
    x.apply_op1(Im2Col::new(input, kernel, stride)?)
}

/// [`im2col`]'s adjoint: patch gradients `[batch * H' * W', C * k * k]`
/// added back into `[batch, C, H, W]`.
pub fn col2im(cols: &Tensor, input: [usize; 3], kernel: usize, stride: usize) -> Result<Tensor> {
    cols.apply_op1_no_bwd(&Col2Im(Im2Col::new(input, kernel, stride)?))
}

#[derive(Clone, Copy)]
struct Im2Col {
    input: [usize; 3],
    kernel: usize,
    stride: usize,
}

impl Im2Col {
    fn new(input: [usize; 3], kernel: usize, stride: usize) -> Result<Self> {
        let [c, h, w] = input;
        if c == 0 || kernel == 0 || stride == 0 || kernel > h || kernel > w {
            candle_core::bail!(
                "unfolding {input:?} by a {kernel}x{kernel} window at stride {stride}: it does not fit"
            );
        }
        Ok(Im2Col {
            input,
            kernel,
            stride,
        })
    }

    fn out_side(&self) -> (usize, usize) {
        let [_, h, w] = self.input;
        (
            (h - self.kernel) / self.stride + 1,
            (w - self.kernel) / self.stride + 1,
        )
    }

    /// For every (patch row, column): the offset of its input value within
    /// one sample, visited in the cols' row-major order.
    fn for_each(&self, mut visit: impl FnMut(usize, usize)) {
        let [c, h, w] = self.input;
        let (k, s) = (self.kernel, self.stride);
        let (ho, wo) = self.out_side();
        let width = c * k * k;
        for r in 0..ho {
            for q in 0..wo {
                let row = (r * wo + q) * width;
                for i in 0..c {
                    for dr in 0..k {
                        let src = (i * h + r * s + dr) * w + q * s;
                        let dst = row + (i * k + dr) * k;
                        for dc in 0..k {
                            visit(dst + dc, src + dc);
                        }
                    }
                }
            }
        }
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{what}: a contiguous f32 tensor is required"),
    }
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "ccqd-im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "im2col")?;
        let [c, h, w] = self.input;
        let per = c * h * w;
        let dims = l.dims();
        if dims.len() != 4 || dims[1..] != [c, h, w] {
            candle_core::bail!("im2col: input {dims:?}, expected [batch, {c}, {h}, {w}]");
        }
        let batch = dims[0];
        let (ho, wo) = self.out_side();
        let width = c * self.kernel * self.kernel;
        let mut cols = vec![0.0f32; batch * ho * wo * width];
        for (sample, out) in x
            .chunks_exact(per)
            .zip(cols.chunks_exact_mut(ho * wo * width))
        {
            self.for_each(|dst, src| out[dst] = sample[src]);
        }
        Ok((CpuStorage::F32(cols), Shape::from((batch * ho * wo, width))))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im(*self))?))
    }
}

/// The adjoint of [`Im2Col`].
struct Col2Im(Im2Col);

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "ccqd-col2im"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s, l, "col2im")?;
        let op = &self.0;
        let [c, h, w] = op.input;
        let (ho, wo) = op.out_side();
        let width = c * op.kernel * op.kernel;
        let (rows, cols) = l.shape().dims2()?;
        if cols != width || rows % (ho * wo) != 0 {
            candle_core::bail!("col2im: patches [{rows}, {cols}] do not fit {:?}", op.input);
        }
        let batch = rows / (ho * wo);
        let mut x = vec![0.0f32; batch * c * h * w];
        for (sample, patches) in x
            .chunks_exact_mut(c * h * w)
            .zip(g.chunks_exact(ho * wo * width))
        {
            op.for_each(|dst, src| sample[src] += patches[dst]);
        }
        Ok((CpuStorage::F32(x), Shape::from((batch, c, h, w))))
    }
}

/// Two convs (4x4 at 2, 3x3 at 1) on 2x12x15 frames (not square, so rows
/// and columns cannot be mixed up), a dense layer of 5, 3 outputs.
#[cfg(test)]
pub(crate) fn small_test_layout(
    conv_activation: Nonlinearity,
    hidden_activation: Nonlinearity,
) -> ConvLayout {
    ConvLayout {
        input: [2, 12, 15],
        convs: vec![
            ccqd_schemas::nets::conv::ConvLayer {
                filters: 3,
                kernel: 4,
                stride: 2,
            },
            ccqd_schemas::nets::conv::ConvLayer {
                filters: 4,
                kernel: 3,
                stride: 1,
            },
        ],
        hidden: vec![5],
        outputs: 3,
        conv_activation,
        hidden_activation,
    }
}

pub mod stacked;

#[cfg(test)]
mod tests;

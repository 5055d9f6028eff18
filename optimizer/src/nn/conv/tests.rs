use candle_core::{Device, Module, Tensor, Var};
use ccqd_schemas::nets::conv::{forward, ConvLayout, Nonlinearity};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::nn::params::ParamSet;

use super::small_test_layout as small;

fn frames(layout: &ConvLayout, batch: usize, rng: &mut impl Rng) -> Vec<f32> {
    (0..batch * layout.obs_dim())
        .map(|_| rng.random_range(0..=255u8) as f32)
        .collect()
}

/// Parameters as trainable variables and the network on them.
fn net(conv: &Conv, theta: &[f32]) -> (ParamSet, ConvNet) {
    let vars = ParamSet::from_flat(&conv.shapes(), theta, &Device::Cpu).unwrap();
    let net = conv.build(&vars.trainable()).unwrap();
    (vars, net)
}

/// The largest absolute difference between two tensors of one shape.
fn max_gap(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn the_network_computes_the_protocols_reference_forward() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for layout in [
        small(Nonlinearity::Relu, Nonlinearity::Relu),
        small(Nonlinearity::Linear, Nonlinearity::LeakyRelu),
        ConvLayout::dqn([4, 84, 84], 6),
    ] {
        let conv = Conv::new(layout.clone()).unwrap();
        let theta = conv.init(&mut rng);
        assert_eq!(theta.len(), layout.num_params());
        let (_, net) = net(&conv, &theta);
        let batch = 3;
        let x = frames(&layout, batch, &mut rng);
        let q = net
            .forward(&Tensor::from_slice(&x, (batch, layout.obs_dim()), &Device::Cpu).unwrap())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let places = layout.places().unwrap();
        for (n, row) in q.iter().enumerate() {
            let obs = &x[n * layout.obs_dim()..(n + 1) * layout.obs_dim()];
            let want = forward(&layout, &places, &theta, obs).unwrap();
            for (g, w) in row.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                    "{:?}: {row:?} vs {want:?}",
                    layout.input
                );
            }
        }
    }
}

#[test]
fn a_network_cut_into_two_parts_computes_the_whole() {
    use crate::nn::constants;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let layout = small(Nonlinearity::Relu, Nonlinearity::LeakyRelu);
    let conv = Conv::new(layout.clone()).unwrap();
    let theta = conv.init(&mut rng);
    let (_, whole) = net(&conv, &theta);
    let x = Tensor::from_slice(
        &frames(&layout, 2, &mut rng),
        (2, layout.obs_dim()),
        &Device::Cpu,
    )
    .unwrap();
    let want = whole.forward(&x).unwrap().to_vec2::<f32>().unwrap();
    let shapes = conv.shapes();
    let l = conv.num_layers();
    assert_eq!(l, 4);
    for k in 1..l {
        let cut = conv.params_before(k);
        let rep = constants(&shapes[..2 * k].to_vec(), &theta[..cut], &Device::Cpu).unwrap();
        let dec = constants(&shapes[2 * k..].to_vec(), &theta[cut..], &Device::Cpu).unwrap();
        let rep = conv.build_layers(&rep, 0..k).unwrap();
        let dec = conv.build_layers(&dec, k..l).unwrap();
        let got = dec.forward(&rep.forward(&x).unwrap()).unwrap();
        assert_eq!(got.to_vec2::<f32>().unwrap(), want, "cut at layer {k}");
    }
    assert_eq!(conv.params_before(l), theta.len());
    assert_eq!(conv.params_before(0), 0);
    let vb = constants(&shapes, &theta, &Device::Cpu).unwrap();
    assert!(conv.build_layers(&vb, 2..2).is_err());
    assert!(conv.build_layers(&vb, 1..9).is_err());
}

#[test]
fn unfolded_convolutions_match_candles_conv2d_in_values_and_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (c, h, w, f, k, s) = (3, 9, 11, 4, 3, 2);
    let (ho, wo) = ((h - k) / s + 1, (w - k) / s + 1);
    let xs: Vec<f32> = (0..2 * c * h * w)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let ws: Vec<f32> = (0..f * c * k * k)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let bs: Vec<f32> = (0..f).map(|_| rng.random_range(-0.5..0.5)).collect();
    let coef = Tensor::from_vec(
        (0..2 * f * ho * wo)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect::<Vec<_>>(),
        (2, f, ho, wo),
        &Device::Cpu,
    )
    .unwrap();
    let run = |unfolded: bool| {
        let x = Var::from_slice(&xs, (2, c, h, w), &Device::Cpu).unwrap();
        let wt = Var::from_slice(&ws, (f, c, k, k), &Device::Cpu).unwrap();
        let b = Var::from_slice(&bs, f, &Device::Cpu).unwrap();
        let layer = Conv2d {
            w: wt.as_tensor().clone(),
            b: b.as_tensor().clone(),
            input: [c, h, w],
            kernel: k,
            stride: s,
            output: [f, ho, wo],
            act: Activation::Relu,
        };
        let y = match unfolded {
            true => layer.unfolded(x.as_tensor()),
            false => layer.composed(x.as_tensor()),
        }
        .unwrap();
        let loss = (&y * &coef).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        [
            flat(&y),
            flat(g.get(x.as_tensor()).unwrap()),
            flat(g.get(wt.as_tensor()).unwrap()),
            flat(g.get(b.as_tensor()).unwrap()),
        ]
    };
    let (ours, candle) = (run(true), run(false));
    for (what, (a, b)) in ["output", "input grad", "weight grad", "bias grad"]
        .iter()
        .zip(ours.iter().zip(&candle))
    {
        assert_eq!(a.len(), b.len(), "{what}");
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                "{what}: {x} vs {y}"
            );
        }
    }
}

#[test]
fn col2im_is_the_adjoint_of_im2col() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (input, k, s) = ([2, 7, 8], 3, 2);
    let n = 2 * input.iter().product::<usize>();
    let x: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let xt = Tensor::from_slice(&x, (2, 2, 7, 8), &Device::Cpu).unwrap();
    let cols = im2col(&xt, input, k, s).unwrap();
    assert!(
        im2col(&xt, input, 8, 1).is_err(),
        "a window wider than the input"
    );
    assert!(im2col(&xt, input, 3, 0).is_err(), "stride 0");
    assert!(
        im2col(&xt, [2, 8, 7], 3, 2).is_err(),
        "the tensor is not that shape"
    );
    let g: Vec<f32> = (0..cols.elem_count())
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let gt = Tensor::from_slice(&g, cols.shape(), &Device::Cpu).unwrap();
    let folded = col2im(&gt, input, k, s).unwrap();
    let dot = |a: &Tensor, b: &Tensor| -> f64 {
        let (a, b) = (
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum()
    };
    let (lhs, rhs) = (dot(&cols, &gt), dot(&xt, &folded));
    assert!(
        (lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0),
        "{lhs} vs {rhs}"
    );
    // A window at stride 2 of side 3 overlaps its neighbour: some inputs are read twice.
    let ones = Tensor::ones(cols.shape(), candle_core::DType::F32, &Device::Cpu).unwrap();
    let counts = col2im(&ones, input, k, s)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(counts.contains(&2.0) && counts.contains(&4.0), "{counts:?}");
}

#[test]
fn parameter_gradients_match_finite_differences() {
    // Linear everywhere: no kinks, so central differences are exact up to
    // rounding (the ReLU paths are checked against candle's own autograd).
    let layout = small(Nonlinearity::Linear, Nonlinearity::Linear);
    let conv = Conv::new(layout.clone()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let theta = conv.init(&mut rng);
    let x = frames(&layout, 2, &mut rng);
    let xt = Tensor::from_slice(&x, (2, layout.obs_dim()), &Device::Cpu).unwrap();
    let coef =
        Tensor::from_slice(&[0.3f32, -1.0, 0.7, 1.1, 0.2, -0.4], (2, 3), &Device::Cpu).unwrap();
    let loss = |theta: &[f32]| -> (f32, Option<Vec<f32>>) {
        let (vars, net) = net(&conv, theta);
        let l = (net.forward(&xt).unwrap() * &coef)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = l.backward().unwrap();
        let grads = vars
            .vars()
            .iter()
            .flat_map(|v| {
                g.get(v.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect();
        (l.to_scalar::<f32>().unwrap(), Some(grads))
    };
    let (_, grads) = loss(&theta);
    let grads = grads.unwrap();
    // Every layer's weights and biases: a few entries of each tensor.
    let mut off = 0;
    for (name, shape) in conv.shapes() {
        let n: usize = shape.iter().product();
        for j in [0, n / 2, n - 1] {
            let i = off + j;
            let eps = 1e-2;
            let (mut up, mut down) = (theta.clone(), theta.clone());
            up[i] += eps;
            down[i] -= eps;
            let fd = (loss(&up).0 - loss(&down).0) / (2.0 * eps);
            assert!(
                (fd - grads[i]).abs() <= 2e-3 + 2e-2 * grads[i].abs(),
                "{name}[{j}]: autograd {} vs finite differences {fd}",
                grads[i]
            );
        }
        off += n;
    }
}

/// A stack of conv networks (the path off the CPU) gives each member's
/// rows what the member alone gives them, forward and backward, for
/// layouts with and without activations after the convolutions.
#[test]
fn a_stacked_pass_is_each_members_own_pass() {
    use crate::nn::stacked::Stack;
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for layout in [
        small(Nonlinearity::Relu, Nonlinearity::LeakyRelu),
        small(Nonlinearity::Linear, Nonlinearity::Relu),
    ] {
        let (n, batch) = (3, 2);
        let conv = Conv::new(layout.clone()).unwrap();
        let members: Vec<Vec<f32>> = (0..n).map(|_| conv.init(&mut rng)).collect();
        // Non-zero biases, so that a bias read from the wrong member shows.
        let members: Vec<Vec<f32>> = members
            .into_iter()
            .map(|m| m.iter().map(|x| x + rng.random_range(-0.1..0.1)).collect())
            .collect();
        let stack = Stack::new(conv.shapes(), n, "conv member");
        let vars = ParamSet::from_flat(
            &stack.shapes(),
            &stack.join(&members).unwrap(),
            &Device::Cpu,
        )
        .unwrap();
        let stacked = conv.build_stacked(&stack, &vars.trainable()).unwrap();
        let x = frames(&layout, n * batch, &mut rng);
        let xs = Tensor::from_slice(&x, (n, batch, layout.obs_dim()), &Device::Cpu).unwrap();
        let q = stacked.forward(&xs).unwrap();
        assert_eq!(q.dims(), &[n, batch, layout.outputs]);
        // A loss that weighs each output differently, so that every
        // gradient is its own.
        let weights: Vec<f32> = (0..n * batch * layout.outputs)
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let w = Tensor::from_slice(&weights, q.dims(), &Device::Cpu).unwrap();
        let grads = (&q * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let stacked_grads = crate::testing::flat_grads(&vars, &grads);
        let stacked_grads = stack.split(&stacked_grads).unwrap();
        for k in 0..n {
            let (own_vars, own) = net(&conv, &members[k]);
            let xk = xs.get(k).unwrap();
            let qk = own.forward(&xk).unwrap();
            assert!(
                max_gap(&qk, &q.get(k).unwrap()) < 1e-5,
                "member {k}'s values"
            );
            let own_grads = (&qk * w.get(k).unwrap())
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let own_grads = crate::testing::flat_grads(&own_vars, &own_grads);
            let scale = own_grads.iter().fold(1e-3f32, |m, g| m.max(g.abs()));
            for (i, (a, b)) in stacked_grads[k].iter().zip(&own_grads).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-5 * scale,
                    "member {k}, gradient {i}: {a} vs {b}"
                );
            }
        }
        let e = stacked
            .forward(
                &Tensor::zeros(
                    (n + 1, batch, layout.obs_dim()),
                    candle_core::DType::F32,
                    &Device::Cpu,
                )
                .unwrap(),
            )
            .unwrap_err()
            .to_string();
        assert!(e.contains("conv member") && e.contains("stack of 3"), "{e}");
    }
}

/// A stack of the first layers and a stack of the rest compute the whole
/// stack, cut after a convolution or after a dense layer; a member
/// selected (twice) from a stack is that member.
#[test]
fn stacked_parts_compute_the_whole_and_a_selection_its_members() {
    use crate::nn::stacked::Stack;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let layout = small(Nonlinearity::Relu, Nonlinearity::Relu);
    let conv = Conv::new(layout.clone()).unwrap();
    let (n, batch) = (2, 3);
    let members: Vec<Vec<f32>> = (0..n).map(|_| conv.init(&mut rng)).collect();
    let whole_stack = Stack::new(conv.shapes(), n, "conv member");
    let vb = crate::nn::constants(
        &whole_stack.shapes(),
        &whole_stack.join(&members).unwrap(),
        &Device::Cpu,
    )
    .unwrap();
    let whole = conv.build_stacked(&whole_stack, &vb).unwrap();
    let x = frames(&layout, n * batch, &mut rng);
    let xs = Tensor::from_slice(&x, (n, batch, layout.obs_dim()), &Device::Cpu).unwrap();
    let want = whole.forward(&xs).unwrap();
    for k in 1..conv.num_layers() {
        let cut = conv.params_before(k);
        let part = |range: std::ops::Range<usize>, m: Vec<Vec<f32>>| {
            let shapes = conv.shapes()[2 * range.start..2 * range.end].to_vec();
            let stack = Stack::new(shapes, n, "conv part");
            let vb = crate::nn::constants(&stack.shapes(), &stack.join(&m).unwrap(), &Device::Cpu)
                .unwrap();
            conv.build_stacked_layers(&stack, &vb, range).unwrap()
        };
        let rep = part(0..k, members.iter().map(|m| m[..cut].to_vec()).collect());
        let dec = part(
            k..conv.num_layers(),
            members.iter().map(|m| m[cut..].to_vec()).collect(),
        );
        let got = dec.forward(&rep.forward(&xs).unwrap()).unwrap();
        assert!(max_gap(&got, &want) < 1e-5, "cut after layer {k}");
        // What one network's part gives, as the protocol lays it out.
        let own_rep = conv
            .build_layers(
                &crate::nn::constants(
                    &conv.shapes()[..2 * k].to_vec(),
                    &members[1][..cut],
                    &Device::Cpu,
                )
                .unwrap(),
                0..k,
            )
            .unwrap()
            .forward(&xs.get(1).unwrap())
            .unwrap()
            .flatten_from(1)
            .unwrap();
        let stacked_rep = rep.forward(&xs).unwrap().get(1).unwrap();
        assert!(
            max_gap(&own_rep, &stacked_rep) < 1e-5,
            "layers 0..{k} of member 1"
        );
    }
    let ids = Tensor::new(&[1u32, 1, 0], &Device::Cpu).unwrap();
    let picked = whole.select(&ids).unwrap();
    let xs3 = Tensor::cat(
        &[
            xs.get(1).unwrap().unsqueeze(0).unwrap(),
            xs.get(1).unwrap().unsqueeze(0).unwrap(),
            xs.get(0).unwrap().unsqueeze(0).unwrap(),
        ],
        0,
    )
    .unwrap();
    let got = picked.forward(&xs3).unwrap();
    for (row, k) in [(0, 1), (1, 1), (2, 0)] {
        let gap = max_gap(&got.get(row).unwrap(), &want.get(k).unwrap());
        assert!(gap < 1e-6, "selected row {row}");
    }
}

//! The networks' pieces on a CUDA GPU against the CPU's: `scripts/check-cuda.sh`
//! runs these with `--ignored` in a build with `--features cuda`
//! (CONTRIBUTING.md, "The CUDA path"). On the GPU every op is a composition
//! of candle's own (cuBLAS products, candle's kernels); on the CPU they are
//! this crate's fused ops, so the two agree to rounding, not bit for bit.

use candle_core::{Device, Tensor, Var};

use super::activation::Activation;
use super::adam::{Adam, Trainable};
use super::device::DeviceKind;
use super::ops::{cat_columns, dense, matmul};
use super::params::ParamSet;

const IGNORED: &str = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh";

fn gpu() -> Device {
    DeviceKind::Cuda
        .open()
        .unwrap_or_else(|e| panic!("{e} ({IGNORED})"))
}

fn values(rows: usize, cols: usize, k: f32) -> Vec<f32> {
    (0..rows * cols)
        .map(|i| ((i as f32 + 1.0) * 0.37 + k).sin())
        .collect()
}

fn on(dev: &Device, rows: usize, cols: usize, k: f32) -> Tensor {
    Tensor::from_vec(values(rows, cols, k), (rows, cols), dev).unwrap()
}

fn close(a: &Tensor, b: &Tensor, tol: f32, what: &str) {
    let read = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let (a, b) = (read(a), read(b));
    assert_eq!(a.len(), b.len(), "{what}");
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{what}: {x} vs {y}");
    }
}

#[test]
#[ignore = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh"]
fn dense_matmul_and_cat_columns_match_the_cpu_with_gradients() {
    let (cpu, gpu) = (Device::Cpu, gpu());
    for act in [
        Activation::Tanh,
        Activation::Relu,
        Activation::LeakyRelu(0.01),
        Activation::Linear,
    ] {
        // A critic's first layer: [s, a] of 256 rows through 14 -> 256.
        let run = |dev: &Device| {
            let s = on(dev, 256, 11, 0.1);
            let a = Var::from_tensor(&on(dev, 256, 3, 0.2)).unwrap();
            let w = Var::from_tensor(&(on(dev, 14, 256, 0.3) * 0.2).unwrap()).unwrap();
            let b = Var::from_tensor(&on(dev, 1, 256, 0.4).flatten_all().unwrap()).unwrap();
            let x = cat_columns(&s, &a).unwrap();
            let y = dense(&x, &w, &b, act).unwrap();
            let z = matmul(&y, &on(dev, 256, 1, 0.5)).unwrap();
            let g = z.sum_all().unwrap().backward().unwrap();
            let grads = [&a, &w, &b].map(|v| g.get(v).unwrap().to_device(&Device::Cpu).unwrap());
            (z.to_device(&Device::Cpu).unwrap(), grads)
        };
        let ((zc, gc), (zg, gg)) = (run(&cpu), run(&gpu));
        close(&zg, &zc, 1e-4, &format!("{act:?} output"));
        for (k, (g, c)) in gg.iter().zip(&gc).enumerate() {
            close(g, c, 1e-4, &format!("{act:?} gradient {k}"));
        }
    }
}

#[test]
#[ignore = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh"]
fn adam_polyak_and_the_divergence_check_match_the_cpu() {
    let gpu = gpu();
    let shapes = vec![("w".to_string(), vec![4, 8]), ("b".to_string(), vec![8])];
    let flat = values(1, 40, 0.6);
    let target = values(1, 40, 0.7);
    let train = |dev: &Device| {
        let mut t = Trainable::load(&shapes, &flat, &Adam::new(40, 1e-2), dev).unwrap();
        let weights = on(dev, 4, 8, 0.8);
        for _ in 0..5 {
            let w = t.params.vars()[0].as_tensor();
            let loss = (w * &weights).unwrap().sqr().unwrap().sum_all().unwrap();
            t.step(&loss.backward().unwrap()).unwrap(); // "b" has no gradient
        }
        let tp = ParamSet::from_flat(&shapes, &target, dev).unwrap();
        tp.soft_update(&t.params, 0.005).unwrap();
        let (mut p, mut adam) = (Vec::new(), Adam::new(40, 1e-2));
        t.store(&mut p, &mut adam).unwrap();
        (p, adam, tp.to_flat().unwrap())
    };
    let ((pc, ac, tc), (pg, ag, tg)) = (train(&Device::Cpu), train(&gpu));
    // A target network's copy on the GPU keeps its values while the online
    // network steps.
    let mut t = Trainable::load(&shapes, &flat, &Adam::new(40, 1e-2), &gpu).unwrap();
    let copy = t.params.copy().unwrap();
    let w = t.params.vars()[0].as_tensor();
    t.step(&w.sum_all().unwrap().backward().unwrap()).unwrap();
    assert_eq!(copy.to_flat().unwrap(), flat);
    assert_ne!(t.flat().unwrap(), flat);
    let cpu = |v: &[f32]| Tensor::new(v, &Device::Cpu).unwrap();
    close(&cpu(&pg), &cpu(&pc), 1e-5, "Adam's parameters");
    close(&cpu(&tg), &cpu(&tc), 1e-5, "Polyak's target");
    assert_eq!(ag.step, ac.step);
    // A NaN gradient on the GPU: no error until the parameters are read,
    // and nothing moves from that step on.
    let mut t = Trainable::load(&shapes, &flat, &Adam::new(40, 1e-2), &gpu).unwrap();
    let w = t.params.vars()[0].as_tensor();
    let nan = Tensor::new(&[[f32::NAN; 8]; 4], &gpu).unwrap();
    t.step(&(w * nan).unwrap().sum_all().unwrap().backward().unwrap())
        .unwrap();
    assert_eq!(t.params.to_flat().unwrap(), flat);
    let err = t.flat().unwrap_err().to_string();
    assert!(err.contains("training diverged"), "{err}");
}

/// A stack with a rate and step count per member (PBT-ME's agents) steps
/// on the GPU as on the CPU, a member left out of some steps included;
/// so does the stacked convolution, values and gradients.
#[test]
#[ignore = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh"]
fn members_rates_and_the_stacked_convolution_match_the_cpu() {
    use super::conv::Conv;
    use super::stacked::Stack;
    use candle_core::Module;
    let gpu = gpu();
    let member = vec![("w".to_string(), vec![4, 8]), ("b".to_string(), vec![8])];
    let stack = Stack::new(member, 3, "test member");
    let members = [values(1, 40, 0.1), values(1, 40, 0.2), values(1, 40, 0.3)];
    let members: Vec<&[f32]> = members.iter().map(Vec::as_slice).collect();
    let adams = [
        Adam::new(40, 1e-2),
        Adam::new(40, 3e-3),
        Adam::new(40, 1e-4),
    ];
    let train = |dev: &Device| {
        let mut t =
            Trainable::load_members(&stack, &members, &[&adams[0], &adams[1], &adams[2]], dev)
                .unwrap();
        let weights = Tensor::from_vec(values(12, 8, 0.8), (3, 4, 8), dev).unwrap();
        for k in 0..5 {
            let w = t.params.vars()[0].as_tensor();
            let loss = (w * &weights).unwrap().sqr().unwrap().sum_all().unwrap();
            t.step_members(&loss.backward().unwrap(), &[true, k < 2, k != 3])
                .unwrap();
        }
        t.store_members(&stack).unwrap()
    };
    let ((pc, ac), (pg, ag)) = (train(&Device::Cpu), train(&gpu));
    let cpu = |v: &[f32]| Tensor::new(v, &Device::Cpu).unwrap();
    for k in 0..3 {
        close(
            &cpu(&pg[k]),
            &cpu(&pc[k]),
            1e-5,
            &format!("member {k}'s parameters"),
        );
        assert_eq!(ag[k].step, ac[k].step);
    }
    let conv = Conv::new(super::conv::small_test_layout(
        ccqd_schemas::nets::conv::Nonlinearity::Relu,
        ccqd_schemas::nets::conv::Nonlinearity::LeakyRelu,
    ))
    .unwrap();
    let stack = Stack::new(conv.shapes(), 2, "conv member");
    let flat: Vec<f32> = values(1, 2 * conv.num_params(), 0.4)
        .iter()
        .map(|v| v * 0.3)
        .collect();
    let obs = conv.layout.obs_dim();
    let frames: Vec<f32> = values(2 * 3, obs, 0.5)
        .iter()
        .map(|v| (v + 1.0) * 127.0)
        .collect();
    let pass = |dev: &Device| {
        let vars = ParamSet::from_flat(&stack.shapes(), &flat, dev).unwrap();
        let net = conv.build_stacked(&stack, &vars.trainable()).unwrap();
        let x = Tensor::from_vec(frames.clone(), (2, 3, obs), dev).unwrap();
        let q = net.forward(&x).unwrap();
        let g = q.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let grads: Vec<Tensor> = vars
            .vars()
            .iter()
            .map(|v| {
                g.get(v.as_tensor())
                    .unwrap()
                    .to_device(&Device::Cpu)
                    .unwrap()
            })
            .collect();
        (q.to_device(&Device::Cpu).unwrap(), grads)
    };
    let ((qc, gc), (qg, gg)) = (pass(&Device::Cpu), pass(&gpu));
    close(&qg, &qc, 1e-4, "the stacked convolution's values");
    for (k, (g, c)) in gg.iter().zip(&gc).enumerate() {
        close(
            g,
            c,
            1e-4,
            &format!("the stacked convolution's gradient {k}"),
        );
    }
}

#[test]
#[ignore = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh"]
fn tf32_is_off_unless_the_device_asks_for_it() {
    DeviceKind::CudaTf32.open().unwrap();
    assert!(candle_core::cuda::gemm_reduced_precision_f32());
    DeviceKind::Cuda.open().unwrap();
    assert!(!candle_core::cuda::gemm_reduced_precision_f32());
}

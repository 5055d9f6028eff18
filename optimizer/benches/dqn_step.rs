//! What a conv policy costs on this machine, for sizing the Atari presets:
//! milliseconds per double-DQN update (online network on `s` and `s'`,
//! target network on `s'`, backward, Adam) at the official code's batch of
//! 32, and per greedy forward pass of one policy on one observation (what
//! an evaluation step costs per env), for the paper's network and a
//! smaller one. Medians of several repeats, all in this one run.
//!
//! `cargo bench -p ccqd-optimizer --bench dqn_step`

use std::time::Instant;

use candle_core::{Device, Module, Tensor};
use ccqd_optimizer::learn::dqn::DqnTarget;
use ccqd_optimizer::learn::td3::MiniBatch;
use ccqd_optimizer::nn::conv::Conv;
use ccqd_optimizer::nn::{Adam, Trainable};
use ccqd_schemas::nets::conv::{ConvLayer, ConvLayout, Nonlinearity};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn small(frames: usize) -> ConvLayout {
    let conv = |filters, kernel, stride| ConvLayer {
        filters,
        kernel,
        stride,
    };
    ConvLayout {
        input: [frames, 84, 84],
        convs: vec![conv(16, 8, 4), conv(32, 4, 2), conv(32, 3, 1)],
        hidden: vec![256],
        outputs: 6,
        conv_activation: Nonlinearity::Relu,
        hidden_activation: Nonlinearity::Relu,
    }
}

fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    println!("| network | parameters | ms per DQN update (batch 32) | ms per greedy forward (1 observation) |");
    println!("|---|---:|---:|---:|");
    for (name, layout) in [
        (
            "paper (32/64/64 filters, 512), 4 frames",
            ConvLayout::dqn([4, 84, 84], 6),
        ),
        ("small (16/32/32 filters, 256), 4 frames", small(4)),
        ("small (16/32/32 filters, 256), 1 frame", small(1)),
    ] {
        let conv = Conv::new(layout.clone()).map_err(candle_core::Error::msg)?;
        let theta = conv.init(&mut rng);
        let adam = Adam::new(theta.len(), 3e-4);
        let mut online = Trainable::load(&conv.shapes(), &theta, &adam, &dev)?;
        let net = conv.build(&online.params.trainable())?;
        let target = conv.build(&online.params.frozen())?;
        let batch = 32;
        let frames = |n: usize, rng: &mut ChaCha8Rng| {
            let v: Vec<f32> = (0..n * layout.obs_dim())
                .map(|_| rng.random_range(0..=255u8) as f32)
                .collect();
            Tensor::from_vec(v, (n, layout.obs_dim()), &dev)
        };
        let col = |v: Vec<f32>| Tensor::from_vec(v, (batch, 1), &dev);
        let mb = MiniBatch::from_tensors(
            frames(batch, &mut rng)?,
            col((0..batch).map(|k| (k % 6) as f32).collect())?,
            col((0..batch).map(|k| (k % 3) as f32 - 1.0).collect())?,
            col(vec![1.0; batch])?,
            col(vec![1.0; batch])?,
            frames(batch, &mut rng)?,
        );
        let rule = DqnTarget {
            discount: 0.99,
            reward_scale: 1.0,
        };
        let mut update = Vec::new();
        for _ in 0..7 {
            let t = Instant::now();
            let y = rule.targets(&net, &target, &mb)?;
            let loss = rule.loss(&net, &mb, &y)?;
            online.step(&loss.backward()?)?;
            update.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let one = frames(1, &mut rng)?;
        let mut act = Vec::new();
        for _ in 0..21 {
            let t = Instant::now();
            let q = target.forward(&one)?;
            let _ = q.argmax(1)?.to_vec1::<u32>()?;
            act.push(t.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "| {name} | {} | {:.1} | {:.2} |",
            theta.len(),
            median(update),
            median(act)
        );
    }
    Ok(())
}

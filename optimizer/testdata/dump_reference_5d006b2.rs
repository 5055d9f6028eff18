// Appended to optimizer/src/ccqd/tests.rs at commit 5d006b2 (the hand-written
// networks) to write hand-written-5d006b2.json; see README.md here.

/// Dumps the previous implementation's losses and gradients on a fixed
/// minibatch (inputs from closed-form formulas) for the candle port's test.
#[test]
fn dump_reference() {
    use crate::td3::{critic_loss_and_grad, policy_loss_and_grad, q_values, td_targets, Td3Config};
    let fill = |n: usize, k: f32, s: f32| -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + 1.0) * 0.7 + k).sin() * s).collect()
    };
    let mut out = serde_json::Map::new();
    let mut put = |name: &str, v: Vec<f32>| {
        out.insert(name.to_string(), serde_json::json!(v));
    };
    // TD3 (PGA-ME's networks): actor 3 -> 5 -> 2 tanh, critic [s, a] -> 6 -> 4 -> 1 ReLU.
    let layout = MlpLayout::new(3, &[5], 2);
    let nets = Nets::new(&layout, &[6, 4]);
    let theta = fill(layout.num_params(), 0.1, 0.5);
    let q1 = fill(nets.critic.num_params(), 0.2, 0.5);
    let q2 = fill(nets.critic.num_params(), 0.3, 0.5);
    let b = 4;
    let batch = Batch {
        size: b,
        obs: fill(b * 3, 0.4, 1.0),
        actions: fill(b * 2, 0.5, 0.9),
        rewards: fill(b, 0.6, 2.0),
        dones: vec![0.0, 1.0, 0.0, 0.0],
        truncations: vec![0.0, 0.0, 1.0, 0.0],
        next_obs: fill(b * 3, 0.7, 1.0),
    };
    let mut ws = Workspace::default();
    let mut g = vec![0.0; theta.len()];
    let l = policy_loss_and_grad(&nets, &theta, &q1, &batch.obs, &mut ws, &mut g);
    put("td3_policy_loss", vec![l]);
    put("td3_policy_grad", g);
    let cfg = Td3Config {
        critic_hidden: vec![6, 4],
        critic_lr: 3e-4,
        greedy_lr: 3e-4,
        batch_size: b,
        discount: 0.99,
        reward_scale: 1.5,
        policy_noise: 0.2,
        noise_clip: 0.5,
        tau: 0.005,
        policy_delay: 2,
    };
    let noise = fill(b * 2, 0.8, 0.6);
    let y = td_targets(&nets, &cfg, &theta, [&q1, &q2], &batch, &noise, &mut ws);
    put("td3_targets", y.clone());
    let mut gc = vec![0.0; q1.len()];
    let l = critic_loss_and_grad(&nets, &q1, &batch, &y, &mut ws, &mut gc);
    put("td3_critic_loss", vec![l]);
    put("td3_critic_grad", gc);
    // CCQD: policy 3 -> 6 -> 5 -> 2 split after layer 1; PeVFA encoder [6, 5], head [8].
    let layout = MlpLayout::new(3, &[6, 5], 2);
    let split = PolicySplit::new(&layout, 1).unwrap();
    let pv = Pevfa::new(&split, 3, &[6, 5], &[8]);
    let mut cnets = Nets::new(&layout, &[6, 4]);
    cnets.critic = Mlp::new(cnets.critic.sizes.clone(), Activation::LeakyRelu(0.01), Activation::Linear);
    let rep = fill(split.rep_len(), 0.9, 0.5);
    let dec = fill(split.dec.num_params(), 1.0, 0.5);
    let pp = fill(pv.num_params(), 1.1, 0.4);
    let qc = fill(cnets.critic.num_params(), 1.2, 0.5);
    let mut pws = PolicyWs::default();
    let (g_rep, g_dec) = policy_value_grads(&split, &cnets, Value::Pevfa(&pv, &pp), &rep, &dec, &batch.obs, &mut pws, true);
    put("ccqd_pevfa_grad_rep", g_rep);
    put("ccqd_pevfa_grad_dec", g_dec);
    // the loss itself: -mean P(s, pi(s), chi(dec))
    let full = split.join(&rep, &dec);
    let mut tape = Tape::default();
    split.full.forward(&full, &batch.obs, b, &mut tape);
    let acts = tape.output().to_vec();
    let mut pt = PevfaTape::default();
    let chi = pv.chi(&pp, &split, &dec, &mut pt);
    put("ccqd_chi", chi);
    let v = pv.value(&pp, &batch.obs, &acts, &mut pt);
    put("ccqd_pevfa_loss", vec![-v.iter().sum::<f32>() / b as f32]);
    let (g_rep, g_dec) = policy_value_grads(&split, &cnets, Value::Critic(&qc), &rep, &dec, &batch.obs, &mut pws, true);
    put("ccqd_critic_grad_rep", g_rep);
    put("ccqd_critic_grad_dec", g_dec);
    let qv = q_values(&cnets, &qc, &batch.obs, &acts, &mut ws);
    put("ccqd_critic_loss", vec![-qv.iter().sum::<f32>() / b as f32]);
    std::fs::write("/tmp/ref/reference.json", serde_json::to_string_pretty(&serde_json::Value::Object(out)).unwrap()).unwrap();
}

#!/usr/bin/env python3
"""For scripts/stacked-op-census.sh, which runs it on copies under target/:
`candle DIR` rewrites a copy of candle-core 0.10.2 so that it counts the
tensors that are views (they share their input's storage) and the zeros
its backward pass makes for each node's first gradient
(`candle_core::census()`); `probes DIR` adds to a worktree of this
repository a count of each phase of a stacked CCQD training step (around
the losses, the backward passes, Adam steps and soft updates) and the test
`census_probe`, which prints them for one tell of the unit tests' config.
Every rewrite is of an exact text: a change there makes it fail, naming it.
Usage: scripts/stacked-op-census.py candle|probes DIR"""
import os, re, sys

def edit(path, reps):
    s = open(path).read()
    for a, b in reps:
        if s.count(a) != 1:
            sys.exit(f"stacked-op-census.py: {path} no longer has the text {a[:60]!r}")
        s = s.replace(a, b)
    open(path, "w").write(s)

def candle(d):
    p = os.path.join(d, "src/tensor.rs")
    s = open(p).read()
    s, n = re.subn(r"id: TensorId::new\(\),(\s*)storage: self\.storage\.clone\(\),",
                   r"id: TensorId::new_view(),\1storage: self.storage.clone(),", s)
    if n == 0:
        sys.exit("stacked-op-census.py: no view site in candle's tensor.rs (this is for candle-core 0.10.2)")
    open(p, "w").write(s)
    edit(p, [("impl TensorId {\n    fn new() -> Self {",
              "pub static CENSUS_VIEWS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);\n"
              "pub static CENSUS_FIRST: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);\n"
              "impl TensorId {\n"
              "    fn new_view() -> Self { CENSUS_VIEWS.fetch_add(1, std::sync::atomic::Ordering::Relaxed); Self::new() }\n"
              "    fn new() -> Self {")])
    edit(os.path.join(d, "src/backprop.rs"), [(
        "            Entry::Vacant(entry) => {\n                let grad = tensor.zeros_like()?;",
        "            Entry::Vacant(entry) => {\n"
        "                crate::tensor::CENSUS_FIRST.fetch_add(1, std::sync::atomic::Ordering::Relaxed);\n"
        "                let grad = tensor.zeros_like()?;")])
    with open(os.path.join(d, "src/lib.rs"), "a") as f:
        f.write("\n/// (views, first-gradient zeros) made so far.\npub fn census() -> (u64, u64) {\n"
                "    use std::sync::atomic::Ordering::Relaxed;\n"
                "    (tensor::CENSUS_VIEWS.load(Relaxed), tensor::CENSUS_FIRST.load(Relaxed))\n}\n")

P = "crate::nn::count::phase"
COUNT_RS = ('''
/// scripts/stacked-op-census.sh: per phase (calls, ops, views, first-gradient zeros).
pub static PHASES: Mutex<BTreeMap<String, [u64; 4]>> = Mutex::new(BTreeMap::new());
pub fn phase<T>(name: impl Into<String>, f: impl FnOnce() -> T) -> T {
    let c0 = Counts::now();
    let (v0, z0) = candle_core::census();
    let out = f();
    let c1 = Counts::now();
    let (v1, z1) = candle_core::census();
    let ops = c1.since(c0).ops;
    let mut all = PHASES.lock().unwrap();
    let e = all.entry(name.into()).or_insert([0; 4]);
    e[0] += 1; e[1] += ops; e[2] += v1 - v0; e[3] += z1 - z0;
    out
}
pub fn print_phases() {
    let all = PHASES.lock().unwrap();
    let mut tot = [0u64; 4];
    println!("| phase | calls | ops | views | first-grad zeros | non-views |");
    for (k, v) in all.iter() {
        println!("| {k} | {} | {} | {} | {} | {} |", v[0], v[1], v[2], v[3], v[1] - v[2]);
        for i in 0..4 { tot[i] += v[i]; }
    }
    println!("| total | {} | {} | {} | {} | {} |", tot[0], tot[1], tot[2], tot[3], tot[1] - tot[2]);
}
pub fn clear_phases() { PHASES.lock().unwrap().clear(); }
''')
CCQD_STACKED = [
("""        let obs = per_member(&b.obs, n)?;
        // Phase 1""", f"""        let obs = {P}("a prep", || per_member(&b.obs, n))?;
        // Phase 1"""),
("""            true => Some(self.actor_loss(u, cells, step, &obs)?.backward()?),""",
 f"""            true => {{ let l = {P}("actor fwd", || self.actor_loss(u, cells, step, &obs))?; Some({P}("actor bwd", || l.backward())?) }}"""),
("""        let next_obs = per_member(&b.next_obs, n)?;
        let next_h = u.rep_target_net.forward(&next_obs)?;""",
 f"""        let (next_obs, next_h) = {P}("b next_h", || {{ let next_obs = per_member(&b.next_obs, n)?; let h = u.rep_target_net.forward(&next_obs)?; Ok::<_, candle_core::Error>((next_obs, h)) }})?;"""),
("""        let next_a = smoothed_action(
            &self.td3,
            &u.greedy_target_net.forward(&next_h)?,
            &step.noise.critics(n)?,
        )?;""", f"""        let loss = {P}("critic fwd", || {{
        let next_a = smoothed_action(
            &self.td3,
            &u.greedy_target_net.forward(&next_h)?,
            &step.noise.critics(n)?,
        )?;"""),
("""            .forward(&per_member(&b.obs_actions()?, 2 * n)?)?;
        let grads = regression_losses(&q, &b.not_truncated, &y)?.backward()?;""",
 f"""            .forward(&per_member(&b.obs_actions()?, 2 * n)?)?;
        regression_losses(&q, &b.not_truncated, &y) }})?;
        let grads = {P}("critic bwd", || loss.backward())?;"""),
("""        let j = pairs.len();
        let reps = ids(""", f"""        let loss = {P}("pevfa fwd", || {{
        let j = pairs.len();
        let reps = ids("""),
("""        let grads = regression_losses(&q, &b.not_truncated, &y)?.backward()?;
        match u.pevfas_apart {""", f"""        regression_losses(&q, &b.not_truncated, &y) }})?;
        let grads = {P}("pevfa bwd", || loss.backward())?;
        match u.pevfas_apart {{"""),
]
NN_STACKED = [
("""    pub fn step_online(&mut self, grads: &GradStore) -> Result<()> {
        self.online.step(grads)""", f"""    pub fn step_online(&mut self, grads: &GradStore) -> Result<()> {{
        let what = self.stack.what();
        {P}(format!("adam {{what}}"), || self.online.step(grads))"""),
("""    fn soft_update(&mut self, tau: f32, flags: Option<&Tensor>) -> Result<()> {
        let t = &self.target_rows;""", f"""    fn soft_update(&mut self, tau: f32, flags: Option<&Tensor>) -> Result<()> {{
        let what = self.stack.what();
        {P}(format!("polyak {{what}}"), || self.soft_update_(tau, flags))
    }}
    fn soft_update_(&mut self, tau: f32, flags: Option<&Tensor>) -> Result<()> {{
        let t = &self.target_rows;"""),
]
CCQD_TESTS = ('''
#[test]
fn census_probe() {
    let c = config(&["ccqd.train_steps=6"]);
    let (mut e, state, archive) = run(&c, 1);
    e.nets.stacked = true;
    let mut s = state.clone();
    assert!(e.stacks(&s.units));
    crate::nn::count::clear_phases();
    let c0 = crate::nn::count::Counts::now();
    let (v0, z0) = candle_core::census();
    tell_again(&e, &mut s, &archive).unwrap();
    let d = crate::nn::count::Counts::now().since(c0);
    let (v1, z1) = candle_core::census();
    crate::nn::count::print_phases();
    println!("whole tell: ops {} views {} zeros {} (6 steps)", d.ops, v1 - v0, z1 - z0);
}
''')


def probes(d):
    with open(os.path.join(d, "optimizer/src/nn/count.rs"), "a") as f:
        f.write(COUNT_RS)
    edit(os.path.join(d, "optimizer/src/algos/ccqd/stacked.rs"), CCQD_STACKED)
    edit(os.path.join(d, "optimizer/src/nn/stacked.rs"), NN_STACKED)
    with open(os.path.join(d, "optimizer/src/algos/ccqd/tests.rs"), "a") as f:
        f.write(CCQD_TESTS)


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("candle", "probes"):
        sys.exit(__doc__)
    {"candle": candle, "probes": probes}[sys.argv[1]](sys.argv[2])

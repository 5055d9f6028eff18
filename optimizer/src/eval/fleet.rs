//! The env servers a run evaluates on. Servers are found by their
//! liveliness tokens (`ccqd/alive/env/*`), admitted once they answer a spec
//! query serving the run's task with the same spaces, weighted by the
//! throughput measured on them, and benched for a while after a failure.
//! Servers may come and go at any time; [`Fleet::usable`] reflects the
//! latest tokens every time it is asked.

use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ccqd_schemas::messages::env::TaskSpec;
use ccqd_schemas::wire::keys;
use ccqd_schemas::wire::net::{EnvClient, NetError};
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

use crate::eval::envproc::EnvServerProcess;

/// How the optimizer uses env servers.
#[derive(Clone, Debug)]
pub struct FleetOptions {
    /// Only these server ids; empty: every server serving the task.
    pub only: Vec<String>,
    /// Every reply to open/reset/step/close must come within this.
    pub request_timeout: Duration,
    /// A whole server-side rollout must come back within this.
    pub rollout_timeout: Duration,
    /// How long to wait for a usable server before giving up.
    pub wait: Duration,
}

impl Default for FleetOptions {
    fn default() -> Self {
        FleetOptions {
            only: Vec::new(),
            request_timeout: Duration::from_secs(30),
            rollout_timeout: Duration::from_secs(600),
            wait: Duration::from_secs(60),
        }
    }
}

#[derive(Debug)]
enum Event {
    Up(String),
    Down(String),
}

/// One admitted env server.
pub struct Member {
    pub id: String,
    pub client: Arc<EnvClient>,
    /// Stepping threads the server reported.
    pub threads: u32,
    /// Env steps per second measured on it (exponential average).
    pub throughput: Option<f64>,
    /// Episodes it evaluated (shares that failed not counted).
    pub episodes: u64,
    /// Does it run server-side rollouts (until it says it does not)?
    pub rollouts: bool,
    /// The evaluator's open sessions on it, one per share in flight (lane):
    /// (session id, envs). Forgotten when the server fails or comes back (a
    /// restarted server knows none).
    pub sessions: Vec<Option<(u64, usize)>>,
    alive: bool,
    failures: u32,
    benched_until: Option<Instant>,
}

impl Member {
    fn usable(&self, now: Instant) -> bool {
        self.alive && self.benched_until.is_none_or(|t| now >= t)
    }
}

pub struct Fleet {
    session: Session,
    task: String,
    spec: Option<TaskSpec>,
    pub options: FleetOptions,
    members: Vec<Member>,
    events: mpsc::Receiver<Event>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    _children: Vec<EnvServerProcess>,
}

impl Fleet {
    /// Watches the network of `session` for servers of `task` and waits
    /// (up to `options.wait`) until one is admitted. `children` are local
    /// server processes that must live as long as the fleet.
    pub fn open(
        session: Session,
        task: &str,
        options: FleetOptions,
        children: Vec<EnvServerProcess>,
    ) -> anyhow::Result<Fleet> {
        let (tx, events) = mpsc::channel();
        // The callback runs on zenoh's thread: it only forwards, never queries.
        let subscriber = session
            .liveliness()
            .declare_subscriber(keys::env_alive_all())
            .history(true)
            .callback(move |sample| {
                if let Some(id) = keys::server_id_from_alive(sample.key_expr().as_str()) {
                    let _ = tx.send(match sample.kind() {
                        SampleKind::Put => Event::Up(id.to_string()),
                        SampleKind::Delete => Event::Down(id.to_string()),
                    });
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot watch for env servers: {e}"))?;
        let mut fleet = Fleet {
            session,
            task: task.to_string(),
            spec: None,
            options,
            members: Vec::new(),
            events,
            _subscriber: subscriber,
            _children: children,
        };
        fleet.wait_usable()?;
        Ok(fleet)
    }

    /// The task as the first admitted server described it.
    pub fn spec(&self) -> &TaskSpec {
        self.spec.as_ref().expect("a fleet has admitted a server")
    }

    pub fn members(&self) -> &[Member] {
        &self.members
    }

    pub fn member(&self, i: usize) -> &Member {
        &self.members[i]
    }

    /// Logs what each server did (at the end of a run).
    pub fn log_summary(&self) {
        for m in &self.members {
            tracing::info!(
                server = %m.id,
                episodes = m.episodes,
                steps_per_s = format!("{:.0}", m.throughput.unwrap_or(0.0)),
                alive = m.alive,
                "env server summary"
            );
        }
    }

    /// Applies the liveliness changes seen since the last call.
    fn poll(&mut self) {
        while let Ok(ev) = self.events.try_recv() {
            match ev {
                Event::Up(id) => self.admit(&id),
                Event::Down(id) => {
                    if let Some(m) = self.members.iter_mut().find(|m| m.id == id && m.alive) {
                        m.alive = false;
                        tracing::warn!(server = %id, "env server left");
                    }
                }
            }
        }
    }

    fn admit(&mut self, id: &str) {
        if !self.options.only.is_empty() && !self.options.only.iter().any(|o| o == id) {
            return;
        }
        let (client, threads) = match self.probe(id) {
            Ok(Some(admitted)) => admitted,
            Ok(None) => return,
            Err(e) => {
                tracing::warn!(server = %id, "env server does not answer its spec query: {e}");
                return;
            }
        };
        let client = Arc::new(client);
        match self.members.iter_mut().find(|m| m.id == id) {
            Some(m) => {
                // Back (restarted, or reconnected): a fresh start.
                m.client = client;
                m.sessions.clear();
                m.rollouts = true;
                m.alive = true;
                m.failures = 0;
                m.benched_until = None;
                m.threads = threads;
            }
            None => {
                self.members.push(Member {
                    id: id.to_string(),
                    client,
                    threads,
                    throughput: None,
                    episodes: 0,
                    rollouts: true,
                    sessions: Vec::new(),
                    alive: true,
                    failures: 0,
                    benched_until: None,
                });
                self.members.sort_by(|a, b| a.id.cmp(&b.id));
            }
        }
        tracing::info!(server = %id, threads, "env server joined");
    }

    /// A client of server `id` and its thread count, if it serves the run's
    /// task with the run's spaces (`None`, logged, if not).
    fn probe(&mut self, id: &str) -> Result<Option<(EnvClient, u32)>, NetError> {
        let (timeout, rollout) = (self.options.request_timeout, self.options.rollout_timeout);
        // A short limit for the spec query; evaluation gets the full one.
        let quick = EnvClient::with_timeouts(
            &self.session,
            id,
            timeout.min(Duration::from_secs(10)),
            rollout,
        )?;
        let info = quick.info()?;
        let Some(task) = info.tasks.into_iter().find(|t| t.name == self.task) else {
            tracing::debug!(server = %id, task = %self.task, "env server does not serve the task");
            return Ok(None);
        };
        if let Some(problem) = task.descriptor.problem() {
            tracing::warn!(server = %id, task = %self.task, "env server's descriptor spec is unusable ({problem}); not used");
            return Ok(None);
        }
        match &self.spec {
            Some(spec) if !same_spaces(spec, &task) => {
                tracing::warn!(server = %id, task = %self.task, "env server serves the task with other spaces or descriptor; not used");
                return Ok(None);
            }
            Some(_) => {}
            None => self.spec = Some(task),
        }
        let client = EnvClient::with_timeouts(&self.session, id, timeout, rollout)?;
        client.limit_requests(info.max_request_bytes);
        Ok(Some((client, info.threads)))
    }

    /// Indices of the members usable now.
    pub fn usable(&mut self) -> Vec<usize> {
        self.poll();
        let now = Instant::now();
        (0..self.members.len())
            .filter(|&i| self.members[i].usable(now))
            .collect()
    }

    /// Waits (up to `options.wait`) until a member is usable.
    pub fn wait_usable(&mut self) -> anyhow::Result<Vec<usize>> {
        let start = Instant::now();
        loop {
            let usable = self.usable();
            if !usable.is_empty() {
                return Ok(usable);
            }
            if start.elapsed() >= self.options.wait {
                let seen: Vec<String> = self
                    .members
                    .iter()
                    .map(|m| {
                        format!(
                            "{} ({})",
                            m.id,
                            if m.alive {
                                "benched after failures"
                            } else {
                                "gone"
                            }
                        )
                    })
                    .collect();
                anyhow::bail!(
                    "no usable env server serving {} after waiting {:?} (servers seen: {}); \
                     start one, then continue with `ccqd resume RUN_DIR`",
                    self.task,
                    self.options.wait,
                    if seen.is_empty() {
                        "none".into()
                    } else {
                        seen.join(", ")
                    }
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Records a successful share: `episodes` with `env_steps` in `seconds`.
    pub fn report_ok(&mut self, i: usize, episodes: usize, env_steps: u64, seconds: f64) {
        let m = &mut self.members[i];
        m.failures = 0;
        m.episodes += episodes as u64;
        if env_steps > 0 && seconds > 0.0 {
            let rate = env_steps as f64 / seconds;
            m.throughput = Some(match m.throughput {
                Some(old) => 0.5 * old + 0.5 * rate,
                None => rate,
            });
        }
    }

    pub fn set_sessions(&mut self, i: usize, sessions: Vec<Option<(u64, usize)>>) {
        self.members[i].sessions = sessions;
    }

    /// The member answered that it runs no server-side rollouts.
    pub fn no_rollouts(&mut self, i: usize) {
        self.members[i].rollouts = false;
    }

    /// Records a failure: the member sits out for a while (doubling with
    /// each failure in a row, at most two minutes).
    pub fn report_failure(&mut self, i: usize) -> Duration {
        let m = &mut self.members[i];
        m.failures += 1;
        let pause = Duration::from_secs(5)
            .saturating_mul(1 << (m.failures - 1).min(5))
            .min(Duration::from_secs(120));
        m.benched_until = Some(Instant::now() + pause);
        pause
    }

    /// Relative weights of `members` for splitting a batch: measured
    /// throughput, or for a server not measured yet the mean of the
    /// measured ones (its thread count before anything is measured).
    pub fn weights(&self, members: &[usize]) -> Vec<f64> {
        let measured: Vec<f64> = members
            .iter()
            .filter_map(|&i| self.members[i].throughput)
            .collect();
        let mean =
            (!measured.is_empty()).then(|| measured.iter().sum::<f64>() / measured.len() as f64);
        members
            .iter()
            .map(|&i| {
                let m = &self.members[i];
                match (m.throughput, mean) {
                    (Some(t), _) => t,
                    (None, Some(mean)) => mean,
                    (None, None) => m.threads.max(1) as f64,
                }
            })
            .collect()
    }
}

/// Do two specs of a task describe the same observations, actions and descriptor?
fn same_spaces(a: &TaskSpec, b: &TaskSpec) -> bool {
    a.observation_space == b.observation_space
        && a.action_space == b.action_space
        && a.descriptor == b.descriptor
        && a.reward_offset == b.reward_offset
}

/// Splits `n` items in proportion to `weights` (largest remainder). When
/// `n` allows, every weight gets at least one item, so every server keeps
/// being measured.
pub fn apportion(n: usize, weights: &[f64]) -> Vec<usize> {
    let k = weights.len();
    if k == 0 {
        return Vec::new();
    }
    let w: Vec<f64> = weights
        .iter()
        .map(|&w| if w.is_finite() && w > 0.0 { w } else { 0.0 })
        .collect();
    let total: f64 = w.iter().sum();
    let w: Vec<f64> = if total > 0.0 {
        w.iter().map(|x| x / total).collect()
    } else {
        vec![1.0 / k as f64; k]
    };
    let floor = if n >= k { 1 } else { 0 };
    let rest = n - floor * k;
    let exact: Vec<f64> = w.iter().map(|x| x * rest as f64).collect();
    let mut out: Vec<usize> = exact.iter().map(|x| floor + x.floor() as usize).collect();
    let mut left = n - out.iter().sum::<usize>();
    let mut order: Vec<usize> = (0..k).collect();
    // Largest remainder first; ties to the larger weight, then the lower index.
    order.sort_by(|&a, &b| {
        let (ra, rb) = (exact[a] - exact[a].floor(), exact[b] - exact[b].floor());
        rb.total_cmp(&ra)
            .then(w[b].total_cmp(&w[a]))
            .then(a.cmp(&b))
    });
    for &i in order.iter().cycle() {
        if left == 0 {
            break;
        }
        out[i] += 1;
        left -= 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apportion_follows_the_weights_and_sums_to_n() {
        assert_eq!(apportion(100, &[1.0, 1.0]), vec![50, 50]);
        assert_eq!(apportion(100, &[3.0, 1.0]), vec![75, 25]);
        assert_eq!(apportion(10, &[1.0, 1.0, 1.0]).iter().sum::<usize>(), 10);
        // Everyone gets one when there are enough items, however slow.
        assert_eq!(apportion(10, &[1000.0, 1e-9]), vec![9, 1]);
        // Fewer items than servers: the fastest get them.
        assert_eq!(apportion(1, &[1.0, 5.0]), vec![0, 1]);
        // Bad weights count as zero; all zero splits evenly.
        assert_eq!(apportion(4, &[f64::NAN, 0.0]), vec![2, 2]);
        assert_eq!(apportion(0, &[1.0]), vec![0]);
        assert!(apportion(3, &[]).is_empty());
    }
}

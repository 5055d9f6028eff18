//! The policy service without a transport: a snapshot of a run's archive
//! and one function from request bytes to reply bytes. Every failure is a
//! typed error reply; nothing a client sends can stop the service.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::RwLock;

use ccqd_schemas::messages::policy::*;
use ccqd_schemas::wire::codec::{self, Reply};
use ccqd_schemas::wire::keys::PolicyOp;
use ccqd_schemas::{Array, ErrorCode, ErrorReply};
use serde::Serialize;

use crate::policy::{act_shared, action_indices, PolicyLayout};
use crate::qd::archive::Archive;
use crate::runs::rundir::ArchiveFile;

/// One served elite.
#[derive(Clone, Debug, PartialEq)]
struct Served {
    descriptor: Vec<f32>,
    fitness: f64,
    params: Vec<f32>,
    reset_seed: Option<u64>,
}

/// The archive as served: one slot per cell.
#[derive(Clone, Debug)]
pub struct Snapshot {
    pub run_id: String,
    pub task: String,
    pub layout: PolicyLayout,
    pub generation: u64,
    cells: Vec<Option<Served>>,
}

impl Snapshot {
    pub fn from_export(run_id: &str, export: &ArchiveFile, generation: u64) -> Self {
        let mut cells: Vec<Option<Served>> = vec![None; export.tessellation.num_cells()];
        // A DNS population may hold several elites of one cell: the fittest is served.
        for e in export.cell_elites() {
            if let Some(slot) = cells.get_mut(e.cell as usize) {
                *slot = Some(Served {
                    descriptor: e.descriptor.clone(),
                    fitness: e.fitness,
                    params: e.params.clone(),
                    reset_seed: e.reset_seed,
                });
            }
        }
        Snapshot {
            run_id: run_id.into(),
            task: export.task.clone(),
            layout: export.layout.clone(),
            generation,
            cells,
        }
    }

    pub fn empty(run_id: &str, task: &str, layout: PolicyLayout, num_cells: usize) -> Self {
        Snapshot {
            run_id: run_id.into(),
            task: task.into(),
            layout,
            generation: 0,
            cells: vec![None; num_cells],
        }
    }

    /// Brings the snapshot up to `archive`'s elite per cell
    /// ([`Archive::cell_elites`]), copying only cells whose elite changed
    /// (one of another fitness or descriptor), and emptying cells a DNS
    /// population left.
    pub fn update(&mut self, archive: &Archive, generation: u64) {
        self.generation = generation;
        let cells = archive.cell_elites();
        self.cells.resize(cells.len(), None);
        for (cell, e) in cells.into_iter().enumerate() {
            let Some(e) = e else {
                self.cells[cell] = None;
                continue;
            };
            let stale = self.cells[cell]
                .as_ref()
                .is_none_or(|s| s.fitness != e.fitness || s.descriptor != e.descriptor);
            if stale {
                self.cells[cell] = Some(Served {
                    descriptor: e.descriptor.clone(),
                    fitness: e.fitness,
                    params: e.params.clone(),
                    reset_seed: e.reset_seed,
                });
            }
        }
    }

    fn info(cell: usize, s: &Served) -> EliteInfo {
        EliteInfo {
            cell: cell as u32,
            descriptor: s.descriptor.clone(),
            fitness: s.fitness,
            reset_seed: s.reset_seed,
        }
    }

    fn select(&self, sel: &EliteSelector) -> Result<(usize, &Served), ErrorReply> {
        let filled = || {
            self.cells
                .iter()
                .enumerate()
                .filter_map(|(c, s)| s.as_ref().map(|s| (c, s)))
        };
        let none = |what: String| ErrorReply::new(ErrorCode::UnknownElite, what);
        match sel {
            EliteSelector::Cell(c) => {
                let c = *c as usize;
                if c >= self.cells.len() {
                    return Err(none(format!(
                        "cell {c} is out of range: the archive has {} cells",
                        self.cells.len()
                    )));
                }
                self.cells[c]
                    .as_ref()
                    .map(|s| (c, s))
                    .ok_or_else(|| none(format!("cell {c} is empty")))
            }
            EliteSelector::Best => filled()
                .max_by(|a, b| a.1.fitness.total_cmp(&b.1.fitness))
                .ok_or_else(|| none("the archive is empty".into())),
            EliteSelector::Nearest(d) => {
                let dim = filled().next().map_or(d.len(), |(_, s)| s.descriptor.len());
                if d.len() != dim {
                    return Err(ErrorReply::new(
                        ErrorCode::InvalidShape,
                        format!(
                            "target descriptor has {} values, the archive's have {dim}",
                            d.len()
                        ),
                    ));
                }
                if d.iter().any(|v| !v.is_finite()) {
                    return Err(ErrorReply::new(
                        ErrorCode::InvalidValue,
                        "target descriptor is not finite",
                    ));
                }
                let dist = |s: &Served| -> f32 {
                    s.descriptor
                        .iter()
                        .zip(d)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum()
                };
                filled()
                    .min_by(|a, b| dist(a.1).total_cmp(&dist(b.1)))
                    .ok_or_else(|| none("the archive is empty".into()))
            }
        }
    }
}

/// Limits of a policy service.
#[derive(Clone, Debug)]
pub struct PolicyLimits {
    /// Requests larger than this are refused (`too_large`).
    pub max_request_bytes: usize,
    /// Observation rows per act request.
    pub max_rows: usize,
}

impl Default for PolicyLimits {
    fn default() -> Self {
        PolicyLimits {
            max_request_bytes: 64 << 20,
            max_rows: 100_000,
        }
    }
}

pub struct PolicyService {
    snapshot: RwLock<Snapshot>,
    limits: PolicyLimits,
}

fn ok<T: Serialize>(t: T) -> Result<Vec<u8>, ErrorReply> {
    codec::encode(&Reply::Ok(t)).map_err(|e| ErrorReply::new(ErrorCode::Internal, e.to_string()))
}

impl PolicyService {
    pub fn new(snapshot: Snapshot, limits: PolicyLimits) -> Self {
        PolicyService {
            snapshot: RwLock::new(snapshot),
            limits,
        }
    }

    /// Replaces what is served by the state of `archive` (while a run goes on).
    pub fn update(&self, archive: &Archive, generation: u64) {
        let mut s = self.snapshot.write().unwrap_or_else(|p| p.into_inner());
        s.update(archive, generation);
    }

    pub fn run_id(&self) -> String {
        self.read().run_id.clone()
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, Snapshot> {
        self.snapshot.read().unwrap_or_else(|p| p.into_inner())
    }

    /// Answers one request: always returns an encoded reply.
    pub fn handle(&self, op: PolicyOp, bytes: &[u8]) -> Vec<u8> {
        let result = catch_unwind(AssertUnwindSafe(|| self.dispatch(op, bytes)));
        let e = match result {
            Ok(Ok(reply)) => return reply,
            Ok(Err(e)) => e,
            Err(_) => ErrorReply::new(
                ErrorCode::Internal,
                format!("internal error answering {}", op.as_str()),
            ),
        };
        codec::encode(&Reply::<()>::Error(e)).expect("error replies always encode")
    }

    /// The actions of the requested elite for the request's observations,
    /// as `act` answers them; for a caller in this process (`ccqd act`),
    /// no encoding on the way. A panic is an `internal` error, as in `handle`.
    pub fn act(&self, req: &ActRequest) -> Result<ActReply, ErrorReply> {
        catch_unwind(AssertUnwindSafe(|| self.act_checked(req))).unwrap_or_else(|_| {
            Err(ErrorReply::new(
                ErrorCode::Internal,
                "internal error answering act",
            ))
        })
    }

    /// [`Self::act`], unguarded: `handle` guards the whole dispatch.
    fn act_checked(&self, req: &ActRequest) -> Result<ActReply, ErrorReply> {
        let snap = self.read();
        let (obs_dim, act_dim) = (snap.layout.obs_dim(), snap.layout.act_dim());
        let shape = &req.observations.shape;
        if shape.len() != 2 || shape[1] != obs_dim as u64 {
            return Err(ErrorReply::new(
                ErrorCode::InvalidShape,
                format!("observations have shape {shape:?}, [n, {obs_dim}] expected"),
            ));
        }
        let n = shape[0] as usize;
        if n == 0 || n > self.limits.max_rows {
            return Err(ErrorReply::new(
                ErrorCode::InvalidValue,
                format!(
                    "{n} observation rows: 1 to {} allowed",
                    self.limits.max_rows
                ),
            ));
        }
        let frames = snap.layout.conv().is_some();
        let obs = match frames {
            true => req.observations.to_f32_with_u8(),
            false => req.observations.to_f32(),
        }
        .map_err(|e| ErrorReply::new(ErrorCode::InvalidShape, e.to_string()))?;
        if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
            return Err(ErrorReply::new(
                ErrorCode::InvalidValue,
                format!("observation row {} holds a non-finite value", i / obs_dim),
            ));
        }
        if let Some(i) = obs
            .iter()
            .position(|v| frames && !(0.0..=255.0).contains(v))
        {
            return Err(ErrorReply::new(
                ErrorCode::InvalidValue,
                format!(
                    "observation row {} holds {}: frame values are 0 to 255",
                    i / obs_dim,
                    obs[i]
                ),
            ));
        }
        let (cell, s) = snap.select(&req.elite)?;
        let actions = act_shared(&snap.layout, &s.params, &obs)
            .map_err(|e| ErrorReply::new(ErrorCode::Internal, e.to_string()))?;
        let shape = vec![n as u64, act_dim as u64];
        Ok(ActReply {
            elite: Snapshot::info(cell, s),
            actions: match frames {
                true => Array::from_i64(shape, &action_indices(&actions)),
                false => Array::from_f32(shape, &actions),
            },
        })
    }

    fn dispatch(&self, op: PolicyOp, bytes: &[u8]) -> Result<Vec<u8>, ErrorReply> {
        if bytes.len() > self.limits.max_request_bytes {
            return Err(ErrorReply::new(
                ErrorCode::TooLarge,
                format!(
                    "request of {} bytes exceeds this service's limit of {}",
                    bytes.len(),
                    self.limits.max_request_bytes
                ),
            ));
        }
        let decode_err = |e: codec::CodecError| e.to_reply();
        let snap = self.read();
        let (layout, network) = (snap.layout.mlp_sizes(), Some(snap.layout.clone()));
        match op {
            PolicyOp::List => {
                let _: ListRequest = codec::decode_request(bytes).map_err(decode_err)?;
                ok(ListReply {
                    run_id: snap.run_id.clone(),
                    task: snap.task.clone(),
                    layout,
                    network,
                    num_cells: snap.cells.len() as u32,
                    generation: snap.generation,
                    elites: snap
                        .cells
                        .iter()
                        .enumerate()
                        .filter_map(|(c, s)| s.as_ref().map(|s| Snapshot::info(c, s)))
                        .collect(),
                })
            }
            PolicyOp::Params => {
                let req: ParamsRequest = codec::decode_request(bytes).map_err(decode_err)?;
                let (cell, s) = snap.select(&req.elite)?;
                ok(ParamsReply {
                    elite: Snapshot::info(cell, s),
                    layout,
                    network,
                    params: Array::from_f32(vec![s.params.len() as u64], &s.params),
                })
            }
            PolicyOp::Act => {
                let req: ActRequest = codec::decode_request(bytes).map_err(decode_err)?;
                drop(snap);
                ok(self.act_checked(&req)?)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::MlpLayout;
    use crate::qd::archive::{Elite, Tessellation};

    fn e(fitness: f64, d: f32) -> Elite {
        Elite {
            params: vec![fitness as f32],
            fitness,
            descriptor: vec![d],
            reset_seed: None,
        }
    }

    fn fitness(s: &Snapshot) -> Vec<Option<f64>> {
        s.cells
            .iter()
            .map(|c| c.as_ref().map(|c| c.fitness))
            .collect()
    }

    /// A DNS population is served per cell: the fittest of each, and a
    /// cell its last solution left is emptied.
    #[test]
    fn a_population_is_served_by_its_fittest_per_cell() {
        let grid = Tessellation::Grid {
            cells: vec![4],
            low: vec![0.0],
            high: vec![1.0],
        };
        let mut a = Archive::dominated(grid, 1).unwrap();
        let layout = PolicyLayout::Mlp(MlpLayout::new(1, &[], 1));
        let mut s = Snapshot::empty("r", "t", layout, 4);
        a.add(vec![e(5.0, 0.05), e(4.0, 0.49), e(1.0, 0.51), e(2.0, 0.9)])
            .unwrap();
        s.update(&a, 1);
        assert_eq!(
            fitness(&s),
            vec![Some(5.0), Some(4.0), Some(1.0), Some(2.0)]
        );
        // k = 1: the solution at 0.51 is 0.02 from a fitter one, the least
        // of all, and gives its slot to the offspring at 0.2 (cell 0, where
        // 5 stays the fittest): cell 2 empties.
        let added = a.add(vec![e(3.0, 0.2)]).unwrap();
        assert_eq!(added.slots, vec![Some(2)]);
        s.update(&a, 2);
        assert_eq!(fitness(&s), vec![Some(5.0), Some(4.0), None, Some(2.0)]);
        // An export of the population serves the same.
        let file = crate::runs::rundir::ArchiveFile {
            elites: crate::runs::rundir::archive_elites(&a, None),
            tessellation: a.tessellation.clone(),
            competition: a.competition,
            ..crate::testing::one_elite_archive_file(s.layout.clone(), vec![])
        };
        assert_eq!(fitness(&Snapshot::from_export("r", &file, 2)), fitness(&s));
    }
}

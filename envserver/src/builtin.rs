//! The built-in tasks: the paper's QD tasks on Gymnasium v5 robots. Models
//! and task files are embedded, so the binary needs no files at run time.

use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::task::Task;
use crate::taskdef::TaskDef;
use crate::Error;

/// (file name, MJCF text) of every embedded model.
const MODELS: &[(&str, &str)] = &[
    ("hopper.xml", include_str!("../assets/hopper.xml")),
    ("walker2d.xml", include_str!("../assets/walker2d.xml")),
    ("halfcheetah.xml", include_str!("../assets/halfcheetah.xml")),
    ("ant.xml", include_str!("../assets/ant.xml")),
    ("humanoid.xml", include_str!("../assets/humanoid.xml")),
    ("point_maze.xml", include_str!("../assets/point_maze.xml")),
    ("ant_maze.xml", include_str!("../assets/ant_maze.xml")),
];

/// (task name, TOML text) of every built-in task, in the paper's order.
pub const TASKS: &[(&str, &str)] = &[
    ("hopper_uni", include_str!("../tasks/hopper_uni.toml")),
    ("walker2d_uni", include_str!("../tasks/walker2d_uni.toml")),
    (
        "halfcheetah_uni",
        include_str!("../tasks/halfcheetah_uni.toml"),
    ),
    ("ant_uni", include_str!("../tasks/ant_uni.toml")),
    ("humanoid_uni", include_str!("../tasks/humanoid_uni.toml")),
    ("ant_omni", include_str!("../tasks/ant_omni.toml")),
    ("humanoid_omni", include_str!("../tasks/humanoid_omni.toml")),
    ("point_maze", include_str!("../tasks/point_maze.toml")),
    ("ant_maze", include_str!("../tasks/ant_maze.toml")),
];

/// Names of the built-in tasks.
pub fn names() -> impl Iterator<Item = &'static str> {
    TASKS.iter().map(|(n, _)| *n)
}

/// The embedded MJCF of a built-in model.
pub fn model_xml(file: &str) -> Option<&'static str> {
    MODELS.iter().find(|(f, _)| *f == file).map(|(_, x)| *x)
}

/// Compiles an MJCF string, naming its origin in errors.
pub fn load_model(xml: &str, origin: &str) -> Result<MjModel, Error> {
    MjModel::from_xml_string(xml).map_err(|e| Error::Model {
        origin: origin.to_string(),
        message: e.to_string(),
    })
}

/// Loads one built-in task.
pub fn task(name: &str) -> Result<Task, Error> {
    let (_, toml) = TASKS
        .iter()
        .find(|(n, _)| *n == name)
        .ok_or_else(|| Error::UnknownTask {
            name: name.to_string(),
            known: names().collect::<Vec<_>>().join(", "),
        })?;
    let def = TaskDef::from_toml(toml, &format!("tasks/{name}.toml"))?;
    let xml = model_xml(&def.model).ok_or_else(|| Error::Model {
        origin: def.model.clone(),
        message: "no such built-in model".into(),
    })?;
    Task::compile(&def, load_model(xml, &def.model)?)
}

/// Loads every built-in task.
pub fn all() -> Result<Vec<Arc<Task>>, Error> {
    names().map(|n| task(n).map(Arc::new)).collect()
}

/// Loads a user task: an MJCF file and a task TOML (whose `model` field is ignored).
pub fn custom(model_path: &std::path::Path, task_path: &std::path::Path) -> Result<Task, Error> {
    let read = |p: &std::path::Path| {
        std::fs::read_to_string(p).map_err(|e| Error::Io {
            path: p.display().to_string(),
            message: e.to_string(),
        })
    };
    let def = TaskDef::from_toml(&read(task_path)?, &task_path.display().to_string())?;
    let model = MjModel::from_xml(model_path).map_err(|e| Error::Model {
        origin: model_path.display().to_string(),
        message: e.to_string(),
    })?;
    Task::compile(&def, model)
}

//! Expert rollouts on the device, brought back to Rust as flat f32 arrays: MetaWorld tasks with their scripted
//! experts, Adroit tasks with a trained expert loaded from a file (`afro_envs.trained_expert.load_expert`).

use crate::python::import;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

/// One batch of episodes, each array laid out [episode, step, ...] (row-major).
#[derive(Clone, Debug, Default)]
pub struct RolloutBatch {
    pub episodes: usize,
    pub steps: usize,
    pub points: usize,
    pub point_cloud: Vec<f32>,
    pub agent_pos: Vec<f32>,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub success: Vec<f32>,
}

impl RolloutBatch {
    pub fn agent_pos_dim(&self) -> usize {
        self.agent_pos.len() / (self.episodes * self.steps).max(1)
    }

    pub fn action_dim(&self) -> usize {
        self.action.len() / (self.episodes * self.steps).max(1)
    }

    /// Row `step` of episode `ep` of an array with `width` values per step.
    pub fn row<'a>(&self, data: &'a [f32], width: usize, ep: usize, step: usize) -> &'a [f32] {
        let at = (ep * self.steps + step) * width;
        &data[at..at + width]
    }
}

/// A jitted expert rollout for one task and batch size (compiled on the first call).
pub struct ExpertCollector {
    inner: Py<PyAny>,
    pub batch: usize,
    pub steps: usize,
    pub points: usize,
    /// Seconds per environment step.
    pub dt: f64,
}

fn floats(d: &Bound<'_, PyDict>, key: &str) -> PyResult<Vec<f32>> {
    let Some(a) = d.get_item(key)? else { return Ok(vec![]) };
    let bytes = a.call_method0("tobytes")?;
    let bytes = bytes.cast::<PyBytes>()?.as_bytes();
    Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// `mesh` where a rollout with `points`-point clouds can split its environments over it, else None (with a
/// Python warning saying why: on the CPU every device shares Warp's one render context).
pub fn rollout_mesh<'py>(
    py: Python<'py>,
    mesh: Option<&Bound<'py, PyAny>>,
    points: usize,
) -> PyResult<Option<Bound<'py, PyAny>>> {
    match mesh {
        None => Ok(None),
        Some(m) => {
            let m = import(py, "afro_loops.sharding")?.call_method1("rollout_mesh", (m, points))?;
            Ok((!m.is_none()).then_some(m))
        }
    }
}

/// Points per cloud (0: no rendering), their frame, and the scene they are rendered in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Clouds {
    pub points: usize,
    pub frame: crate::PointFrame,
    pub scene: crate::Scene,
}

/// Which expert acts and which of its actions are recorded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExpertSource<'a> {
    /// The trained expert's file for an Adroit task (required there; MetaWorld tasks use their scripted expert
    /// and take none).
    pub file: Option<&'a std::path::Path>,
    /// Record the scripted expert's actions clipped to [-1, 1], as the env executes them (`true`), or as
    /// metaworld's `get_action` returns them (`false`, what the reference records; the env steps the same).
    /// MetaWorld only.
    pub clip_actions: bool,
}

impl ExpertCollector {
    /// A collector whose batch splits its environments over `mesh` (see [`rollout_mesh`]), with `clouds.points`
    /// points per cloud in `clouds.frame`, acting and recording as `expert` says.
    pub fn sharded(
        py: Python<'_>,
        task: &str,
        batch: usize,
        clouds: Clouds,
        steps: Option<usize>,
        mesh: Option<&Bound<'_, PyAny>>,
        expert: ExpertSource<'_>,
    ) -> PyResult<Self> {
        let points = clouds.points;
        let m = import(py, "afro_loops.rollout")?;
        let kw = PyDict::new(py);
        kw.set_item("points", points)?;
        kw.set_item("frame", clouds.frame.as_str())?;
        clouds.scene.set_kwargs(&kw)?;
        kw.set_item("steps", steps)?;
        kw.set_item("mesh", rollout_mesh(py, mesh, points)?)?;
        kw.set_item("expert", expert.file.map(|p| p.to_string_lossy().into_owned()))?;
        kw.set_item("clip_actions", expert.clip_actions)?;
        let inner = m.getattr("ExpertCollector")?.call((task, batch), Some(&kw))?;
        let steps: usize = inner.getattr("steps")?.extract()?;
        let dt: f64 = inner.getattr("dt")?.extract()?;
        Ok(ExpertCollector { inner: inner.unbind(), batch, steps, points, dt })
    }

    /// The camera and crop settings (for the dataset's metadata), as strings.
    pub fn camera_info(&self, py: Python<'_>) -> PyResult<Vec<(String, String)>> {
        let d = self.inner.bind(py).call_method0("camera_info")?.cast_into::<PyDict>()?;
        d.iter().map(|(k, v)| Ok((k.extract()?, v.str()?.extract()?))).collect()
    }

    /// Episodes `first .. first + batch` of `seed`.
    pub fn collect(&self, py: Python<'_>, seed: u64, first: usize) -> PyResult<RolloutBatch> {
        let d = self.inner.bind(py).call_method1("collect", (seed, first))?.cast_into::<PyDict>()?;
        Ok(RolloutBatch {
            episodes: self.batch,
            steps: self.steps,
            points: self.points,
            point_cloud: floats(&d, "point_cloud")?,
            agent_pos: floats(&d, "agent_pos")?,
            obs: floats(&d, "obs")?,
            action: floats(&d, "action")?,
            reward: floats(&d, "reward")?,
            success: floats(&d, "success")?,
        })
    }
}

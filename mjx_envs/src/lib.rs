//! afro-envs: the MetaWorld and Adroit tasks of the paper as vectorised MJX environments.
//!
//! - [`registry`]: the task list (names, difficulty split), the `afro-tasks` crate, read from `tasks.toml`;
//! - [`python`]: the JAX side (environments, experts, point clouds, rollouts) ships inside this crate as Python
//!   sources and is imported into the running interpreter on demand;
//! - [`rollout`]: batched expert rollouts with point clouds, returned to Rust as flat arrays;
//! - [`evaluate`]: batched closed-loop evaluation of a policy (success per episode).

pub mod evaluate;
pub mod python;
pub mod rollout;

pub use evaluate::{Episodes, EvalResult, PolicyEvaluator};

/// The frame point clouds are returned in: the world frame, or the camera-relative crop frame the reference
/// stores its clouds in (`afro_envs/pointcloud.py`). A policy is evaluated in the frame its demos were made in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointFrame {
    #[default]
    World,
    Crop,
}

impl PointFrame {
    /// The Python side's name.
    pub fn as_str(self) -> &'static str {
        match self {
            PointFrame::World => "world",
            PointFrame::Crop => "crop",
        }
    }
}

/// Which MetaWorld scene the demos and the evaluation are built in, and what their policies observe:
/// metaworld 3.1.1's scene and the reference's observation (the default), or with the reference's scene
/// differences switched on, or (beyond the reference) with the table left out of the clouds or the object's
/// position added to the state. The switches change MetaWorld tasks only; Adroit takes the default.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Scene {
    /// Keep the wall round the table top (metaworld 3.1.1's scene) or leave it out (the reference's bundled
    /// MetaWorld). It is in the clouds and in the physics.
    pub retaining_wall: bool,
    /// The clouds see MetaWorld's visible sites (its target marker among them), as the reference's OpenGL
    /// renderer draws them; the physics is unchanged.
    pub render_sites: bool,
    /// The clouds keep the table top (the reference's crop, whose floor lies at the table's lowest point) or
    /// start just above it, so only the robot and what stands on the table are sampled; physics is unchanged.
    pub table_in_cloud: bool,
    /// agent_pos ends with the first observed object's position (metaworld's obs[4:7]; 12 values instead of 9):
    /// privileged state the reference's policies never see, a diagnostic of whether a policy fails at finding the
    /// object in the cloud or at acting on where it is.
    pub object_in_state: bool,
}

impl Default for Scene {
    fn default() -> Self {
        Scene { retaining_wall: true, render_sites: false, table_in_cloud: true, object_in_state: false }
    }
}

impl Scene {
    /// The keywords the Python collector and evaluator take.
    pub(crate) fn set_kwargs(&self, kw: &pyo3::Bound<'_, pyo3::types::PyDict>) -> pyo3::PyResult<()> {
        use pyo3::types::PyDictMethods;
        kw.set_item("retaining_wall", self.retaining_wall)?;
        kw.set_item("render_sites", self.render_sites)?;
        kw.set_item("table_in_cloud", self.table_in_cloud)?;
        kw.set_item("object_in_state", self.object_in_state)
    }
}

/// The task registry (its own pyo3-free crate, so the report reads it without Python).
pub use afro_tasks as registry;
pub use registry::{AdroitTask, Difficulty, SimTask, Task, ADROIT_TASKS, TASKS};

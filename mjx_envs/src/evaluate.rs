//! Closed-loop policy evaluation on the device (`afro_loops.evaluate`): batches of episodes, each batch one
//! jitted call, success per episode brought back to Rust.

use crate::python::import;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Per-episode outcome of an evaluation, in episode order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EvalResult {
    /// Success by the task's rule (MetaWorld: after any step; Adroit: goal achieved after the final step).
    pub success: Vec<bool>,
    /// The first step after which the task's success signal held (0-based), -1 if never.
    pub first_success: Vec<i64>,
    /// Where the task has one (MetaWorld: the distance its success thresholds, metaworld's obj_to_target), how
    /// far each episode was from the goal.
    pub goal_distance: Option<GoalDistances>,
}

/// Per episode, the task's goal distance (metres) after the reset, its smallest value over the counted steps and
/// its value after the last one, and the hand's closest approach to the object it must move: a failure that
/// never moved the object has `closest` near `start`, and one that never reached it a large `hand_closest`.
/// With them the two ends of that approach (world x, y, z): where the gripper was at it and where the object
/// started, so a report can tell a policy that goes where the object is from one that goes to the same place
/// every episode (empty where the evaluator gave none).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct GoalDistances {
    pub start: Vec<f64>,
    pub closest: Vec<f64>,
    #[serde(rename = "final")]
    pub last: Vec<f64>,
    pub hand_closest: Vec<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub hand_at_closest: Vec<[f64; 3]>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub object_start: Vec<[f64; 3]>,
}

impl GoalDistances {
    const KEYS: [&'static str; 4] =
        ["goal_distance_start", "goal_distance_closest", "goal_distance_final", "hand_to_object_closest"];
    const POSITION_KEYS: [&'static str; 2] = ["hand_at_closest", "object_start"];

    fn columns(&mut self) -> [&mut Vec<f64>; 4] {
        [&mut self.start, &mut self.closest, &mut self.last, &mut self.hand_closest]
    }

    fn position_columns(&mut self) -> [&mut Vec<[f64; 3]>; 2] {
        [&mut self.hand_at_closest, &mut self.object_start]
    }
}

/// The median of `values` (None for none), the mean of the middle two for an even count.
fn median(mut values: Vec<f64>) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(values[n / 2]),
        _ => Some((values[n / 2 - 1] + values[n / 2]) / 2.0),
    }
}

impl EvalResult {
    pub fn episodes(&self) -> usize {
        self.success.len()
    }

    pub fn successes(&self) -> usize {
        self.success.iter().filter(|&&s| s).count()
    }

    /// Fraction of successful episodes (0 for no episodes).
    pub fn success_rate(&self) -> f64 {
        if self.success.is_empty() {
            return 0.0;
        }
        self.successes() as f64 / self.success.len() as f64
    }

    /// Over the failed episodes, the medians of the goal distance at the start, of its closest value and of the
    /// hand's closest approach to the object (None without goal distances or failures).
    pub fn failed_medians(&self) -> Option<FailedMedians> {
        let g = self.goal_distance.as_ref()?;
        let failed = |v: &[f64]| -> Option<f64> {
            median(v.iter().zip(&self.success).filter(|(_, &s)| !s).map(|(&d, _)| d).collect())
        };
        Some(FailedMedians { start: failed(&g.start)?, closest: failed(&g.closest)?, hand: failed(&g.hand_closest)? })
    }
}

/// [`EvalResult::failed_medians`]: metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FailedMedians {
    pub start: f64,
    pub closest: f64,
    pub hand: f64,
}

/// A jitted closed-loop evaluator for one task and batch size (compiled on the first call per policy function).
///
/// The policy is a Python callable `act_fn(params, {"point_cloud": [B, obs_steps, points, 3], "agent_pos":
/// [B, obs_steps, S]}, rng) -> {"action": [B, horizon, A]}` on normalised values, S and A the task's sizes
/// (MetaWorld 9 and 4; Adroit door 24 and 28, pen 24 and 24); see `afro_loops/evaluate.py`.
pub struct PolicyEvaluator {
    inner: Py<PyAny>,
    pub batch: usize,
    pub points: usize,
    pub obs_steps: usize,
    pub horizon: usize,
    pub action_steps: usize,
    /// Env steps per episode (the task's cap unless given).
    pub max_steps: usize,
    /// The task's agent_pos and action sizes.
    pub agent_pos_dim: usize,
    pub action_dim: usize,
}

/// Which steps' success signal counts toward an episode's success (MetaWorld's any-step rule; Adroit's
/// final-step rule is not changed by it).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SuccessSteps {
    /// Every executed step.
    #[default]
    Any,
    /// The last `obs_steps` steps of each executed action chunk, the ones the reference's multi-step wrapper
    /// reports.
    ChunkTail,
}

impl SuccessSteps {
    pub fn as_str(self) -> &'static str {
        match self {
            SuccessSteps::Any => "any",
            SuccessSteps::ChunkTail => "chunk_tail",
        }
    }
}

/// What an evaluator runs: the task, the batch and the policy's observation/action protocol.
#[derive(Clone, Debug)]
pub struct EvalShape<'a> {
    pub task: &'a str,
    pub batch: usize,
    pub points: usize,
    pub obs_steps: usize,
    pub horizon: usize,
    pub action_steps: usize,
    /// Env steps per episode (None: the task's cap).
    pub max_steps: Option<usize>,
    /// The policy's agent_pos and action sizes, checked against the task's when the evaluator is built (None:
    /// not checked).
    pub agent_pos_dim: Option<usize>,
    pub action_dim: Option<usize>,
    pub success_steps: SuccessSteps,
    pub point_frame: crate::PointFrame,
    /// The demos' scene.
    pub scene: crate::Scene,
}

impl PolicyEvaluator {
    /// An evaluator whose episodes run `max_steps` env steps (None: the task's cap).
    #[allow(clippy::too_many_arguments)]
    pub fn with_max_steps(
        py: Python<'_>,
        task: &str,
        batch: usize,
        points: usize,
        obs_steps: usize,
        horizon: usize,
        action_steps: usize,
        max_steps: Option<usize>,
    ) -> PyResult<Self> {
        let shape = EvalShape {
            task,
            batch,
            points,
            obs_steps,
            horizon,
            action_steps,
            max_steps,
            agent_pos_dim: None,
            action_dim: None,
            success_steps: SuccessSteps::Any,
            point_frame: crate::PointFrame::World,
            scene: crate::Scene::default(),
        };
        Self::new(py, &shape, None)
    }

    /// An evaluator whose batches split their environments over `mesh` (a `jax.sharding.Mesh` with a "data"
    /// axis). Where rendering cannot be sharded (the CPU's single Warp device) it warns and uses one device.
    pub fn new(py: Python<'_>, s: &EvalShape<'_>, mesh: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        let m = import(py, "afro_loops.evaluate")?;
        let kw = PyDict::new(py);
        kw.set_item("points", s.points)?;
        kw.set_item("obs_steps", s.obs_steps)?;
        kw.set_item("horizon", s.horizon)?;
        kw.set_item("action_steps", s.action_steps)?;
        kw.set_item("max_steps", s.max_steps)?;
        kw.set_item("agent_pos_dim", s.agent_pos_dim)?;
        kw.set_item("action_dim", s.action_dim)?;
        kw.set_item("success_steps", s.success_steps.as_str())?;
        kw.set_item("frame", s.point_frame.as_str())?;
        s.scene.set_kwargs(&kw)?;
        kw.set_item("mesh", crate::rollout::rollout_mesh(py, mesh, s.points)?)?;
        let inner = m.getattr("PolicyEvaluator")?.call((s.task, s.batch), Some(&kw))?;
        let max_steps: usize = inner.getattr("max_steps")?.extract()?;
        let agent_pos_dim: usize = inner.getattr("agent_pos_dim")?.extract()?;
        let action_dim: usize = inner.getattr("action_dim")?.extract()?;
        let (batch, points, obs_steps, horizon, action_steps) =
            (s.batch, s.points, s.obs_steps, s.horizon, s.action_steps);
        Ok(PolicyEvaluator {
            inner: inner.unbind(),
            batch,
            points,
            obs_steps,
            horizon,
            action_steps,
            max_steps,
            agent_pos_dim,
            action_dim,
        })
    }

    /// The Python evaluator (`afro_loops.evaluate.PolicyEvaluator`), for benchmarks that time its parts.
    pub fn python<'py>(&self, py: Python<'py>) -> &Bound<'py, PyAny> {
        self.inner.bind(py)
    }

    /// `episodes` of `seed` under the policy, `batch` at a time. `norm`: a dict {"point_cloud", "agent_pos",
    /// "action"} of (scale, offset) or None, normalised = x * scale + offset.
    pub fn evaluate(
        &self,
        py: Python<'_>,
        act_fn: &Bound<'_, PyAny>,
        params: &Bound<'_, PyAny>,
        norm: &Bound<'_, PyAny>,
        seed: u64,
        episodes: Episodes<'_>,
    ) -> PyResult<EvalResult> {
        let mut out = EvalResult::default();
        let inner = self.inner.bind(py);
        let batch = self.batch.max(1);
        // (the first episode, or the episode indices; how many of the batch's episodes to keep)
        let batches: Vec<(usize, Option<Vec<u64>>, usize)> = match episodes {
            Episodes::First(n) => (0..n).step_by(batch).map(|first| (first, None, batch.min(n - first))).collect(),
            Episodes::At(indices) => indices
                .chunks(batch)
                .map(|chunk| {
                    let mut full = chunk.to_vec();
                    full.resize(batch, *chunk.last().expect("chunks are not empty"));
                    (0, Some(full), chunk.len())
                })
                .collect(),
        };
        for (first, indices, keep) in batches {
            let d =
                inner.call_method1("evaluate", (act_fn, params, norm, seed, first, indices))?.cast_into::<PyDict>()?;
            out.success.extend(kept::<bool>(&d, "success", keep, batch)?);
            out.first_success.extend(kept::<i64>(&d, "first_success", keep, batch)?);
            if d.contains(GoalDistances::KEYS[0])? {
                let g = out.goal_distance.get_or_insert_with(GoalDistances::default);
                for (key, column) in GoalDistances::KEYS.into_iter().zip(g.columns()) {
                    column.extend(kept::<f64>(&d, key, keep, batch)?);
                }
                for (key, column) in GoalDistances::POSITION_KEYS.into_iter().zip(g.position_columns()) {
                    if d.contains(key)? {
                        column.extend(kept::<[f64; 3]>(&d, key, keep, batch)?);
                    }
                }
            }
        }
        Ok(out)
    }
}

/// Which episodes of a seed an evaluation runs.
#[derive(Clone, Copy, Debug)]
pub enum Episodes<'a> {
    /// Episodes `0 .. n` (a final partial batch runs a full batch and keeps its first episodes).
    First(usize),
    /// The episodes at these indices, in this order (a demo set's starts: the index of each kept episode); a
    /// final partial batch repeats its last index to fill the environments and keeps the ones asked for.
    /// Consecutive indices from 0 give exactly `First`'s episodes.
    At(&'a [u64]),
}

fn item<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key)?.ok_or_else(|| pyo3::exceptions::PyKeyError::new_err(format!("evaluate returned no `{key}`")))
}

/// The first `keep` per-episode values of `key` in one batch's result (`batch` episodes), refused when fewer came.
fn kept<'py, T: pyo3::conversion::FromPyObjectOwned<'py>>(
    d: &Bound<'py, PyDict>,
    key: &str,
    keep: usize,
    batch: usize,
) -> PyResult<Vec<T>> {
    let mut v: Vec<T> = item(d, key)?.call_method0("tolist")?.extract()?;
    if v.len() < keep {
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "evaluate returned {} values of `{key}`, expected {batch}",
            v.len()
        )));
    }
    v.truncate(keep);
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::{EvalResult, FailedMedians, GoalDistances};

    #[test]
    fn success_rate_counts_successful_episodes() {
        let r = EvalResult {
            success: vec![true, false, true, true],
            first_success: vec![3, -1, 0, 199],
            goal_distance: None,
        };
        assert_eq!((r.episodes(), r.successes()), (4, 3));
        assert!((r.success_rate() - 0.75).abs() < 1e-12);
        assert_eq!(EvalResult::default().success_rate(), 0.0);
        assert_eq!(r.failed_medians(), None);
    }

    #[test]
    fn failed_medians_take_only_the_failed_episodes() {
        let r = EvalResult {
            success: vec![false, true, false, false, true],
            first_success: vec![-1, 10, -1, -1, 20],
            goal_distance: Some(GoalDistances {
                start: vec![0.5, 9.0, 0.25, 0.75, 9.0],
                closest: vec![0.5, 0.0, 0.125, 0.25, 0.0],
                last: vec![0.5; 5],
                hand_closest: vec![0.0625, 0.0, 0.5, 0.25, 0.0],
                ..Default::default()
            }),
        };
        // failed: episodes 0, 2, 3 -> starts 0.5, 0.25, 0.75 (median 0.5), closest 0.5, 0.125, 0.25 (median 0.25),
        // hand 0.0625, 0.5, 0.25 (median 0.25)
        assert_eq!(r.failed_medians(), Some(FailedMedians { start: 0.5, closest: 0.25, hand: 0.25 }));
        let two = EvalResult { success: vec![false, true, false, true, true], ..r.clone() };
        // failed: episodes 0, 2 -> the mean of the middle two
        assert_eq!(two.failed_medians(), Some(FailedMedians { start: 0.375, closest: 0.3125, hand: 0.28125 }));
        let none_failed = EvalResult { success: vec![true; 5], ..r };
        assert_eq!(none_failed.failed_medians(), None);
    }

    /// End to end through the embedded interpreter: 3 episodes in batches of 2 (the second batch cut to one).
    /// Needs the project's venv with mujoco and metaworld, and compiles the MJX env (minutes on CPU): run with
    /// `--ignored` (`cargo test -p afro-envs --lib -- --ignored`; build.rs sets the libpython rpath).
    #[test]
    #[ignore]
    fn evaluates_a_partial_final_batch() {
        use super::{Episodes, PolicyEvaluator};
        use pyo3::prelude::*;
        afro_lowering::pyenv::start_python().expect("python");
        Python::attach(|py| -> PyResult<()> {
            let policy = pyo3::types::PyModule::from_code(
                py,
                c"import jax.numpy as jnp\ndef act(params, obs, rng):\n    b = obs['agent_pos'].shape[0]\n    return {'action': jnp.broadcast_to(params, (b, 16, 4))}\n",
                c"policy.py",
                c"policy",
            )?;
            let ev = PolicyEvaluator::with_max_steps(py, "dial-turn", 2, 64, 2, 16, 8, Some(10))?;
            assert_eq!((ev.max_steps, ev.agent_pos_dim, ev.action_dim), (10, 9, 4));
            let params = py.import("numpy")?.call_method1("zeros", (4,))?;
            let r = ev.evaluate(py, &policy.getattr("act")?, &params, &py.None().into_bound(py), 0, Episodes::First(3))?;
            assert_eq!(r.episodes(), 3);
            assert_eq!(r.first_success.len(), 3);
            for (s, f) in r.success.iter().zip(&r.first_success) {
                assert_eq!(*s, *f >= 0);
                assert!(*f < 10);
            }
            let g = r.goal_distance.as_ref().expect("MetaWorld tasks report goal distances");
            assert_eq!((g.start.len(), g.closest.len(), g.last.len(), g.hand_closest.len()), (3, 3, 3, 3));
            assert_eq!((g.hand_at_closest.len(), g.object_start.len()), (3, 3));
            for i in 0..3 {
                assert!(g.closest[i] <= g.last[i] && g.start[i] > 0.0, "episode {i}: {g:?}");
                // the dial stays where it started under zero actions, so the approach is between these two points
                let gap: f64 =
                    (0..3).map(|k| (g.hand_at_closest[i][k] - g.object_start[i][k]).powi(2)).sum::<f64>().sqrt();
                assert!((gap - g.hand_closest[i]).abs() < 1e-3, "episode {i}: {gap} against {}", g.hand_closest[i]);
            }
            // By index: episodes 2, 0 (one batch) and 1 (a batch filled by repeating it) are those episodes.
            let none = py.None().into_bound(py);
            let picked = ev.evaluate(py, &policy.getattr("act")?, &params, &none, 0, Episodes::At(&[2, 0, 1]))?;
            let p = picked.goal_distance.as_ref().expect("goal distances");
            assert_eq!(picked.episodes(), 3);
            for (at, episode) in [(0, 2), (1, 0), (2, 1)] {
                assert_eq!(p.object_start[at], g.object_start[episode], "index {episode}");
                assert_eq!(picked.success[at], r.success[episode]);
            }
            Ok(())
        })
        .unwrap_or_else(|e| Python::attach(|py| panic!("{}", afro_lowering::error::describe(py, &e))));
    }
}

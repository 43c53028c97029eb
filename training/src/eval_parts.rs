//! Where a closed-loop evaluation spends its time (`afro bench eval`): the same evaluator the policy stage builds,
//! a random-init policy of the run's shapes or a trained checkpoint, and the Python timer
//! `afro_loops.bench.evaluation_parts`.

use crate::config::RunConfig;
use crate::policy::{checkpoint_acting, ActSettings, Acting, EvalRequest};
use afro_envs::evaluate::{EvalShape, PolicyEvaluator};
use afro_models::policy::PolicyConfig;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::Path;

/// One part's time: the first call less the second (compile), and the second (a run).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Timed {
    pub compile_s: f64,
    pub run_s: f64,
}

/// One evaluation batch, part by part (see `afro_loops/bench.py`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalParts {
    pub batch: usize,
    /// Env steps per episode, policy calls per episode and cloud renders per episode.
    pub steps: usize,
    pub calls: usize,
    pub renders: usize,
    /// Env steps alone (random actions in [-1, 1], no clouds): the baseline.
    pub physics: Timed,
    /// Env steps and the clouds the policy would see (random actions).
    pub env_and_render: Timed,
    /// The evaluation as the policy stage runs it.
    pub evaluation: Timed,
    /// The policy's calls alone on fixed inputs.
    pub policy: Timed,
}

/// What the cloudless twin of an evaluator is built for: the same task, batch, protocol and scene.
struct Twin<'a> {
    task: &'a str,
    success_steps: afro_envs::evaluate::SuccessSteps,
    frame: afro_envs::PointFrame,
    scene: afro_envs::Scene,
}

impl Twin<'_> {
    fn shape(
        &self,
        batch: usize,
        obs_steps: usize,
        horizon: usize,
        action_steps: usize,
        max_steps: Option<usize>,
    ) -> EvalShape<'_> {
        EvalShape {
            task: self.task,
            batch,
            points: 0,
            obs_steps,
            horizon,
            action_steps,
            max_steps,
            agent_pos_dim: None,
            action_dim: None,
            success_steps: self.success_steps,
            point_frame: self.frame,
            scene: self.scene,
        }
    }
}

/// Times one batch of `batch` episodes of `task` (`max_steps` env steps each; None: the run's, else the task's
/// cap) under a random-init policy shaped as `cfg`'s policy stage would train it on the task (its demos' points,
/// the task's state and action sizes), acting as that stage's evaluations do.
pub fn evaluation_parts(
    py: Python<'_>,
    cfg: &RunConfig,
    task: &str,
    batch: usize,
    max_steps: Option<usize>,
    seed: u64,
) -> anyhow::Result<EvalParts> {
    afro_envs::registry::find_simulated(task)?;
    anyhow::ensure!(batch > 0, "the batch must be positive");
    anyhow::ensure!(max_steps != Some(0), "the episode must have at least one step");
    let describe = afro_lowering::error::py_error(py);
    let (p, m) = (&cfg.policy, &cfg.policy.model);
    let max_steps = max_steps.or(p.eval_max_steps);
    let twin = Twin { task, success_steps: p.success_steps, frame: cfg.demos.point_frame, scene: cfg.demos.scene() };
    // Built first: it names the task's state and action sizes, which the policy network takes.
    let physics = PolicyEvaluator::new(py, &twin.shape(batch, m.obs_steps, m.horizon, p.action_steps, max_steps), None)
        .map_err(&describe)?;
    let model = PolicyConfig {
        points: cfg.demos.points,
        state_dim: physics.agent_pos_dim,
        action_dim: physics.action_dim,
        encoder: cfg.encoder().clone(),
        ..m.clone()
    };
    let parallel = afro_lowering::Parallel::new(py, 1).map_err(|e| anyhow::anyhow!("{e}"))?;
    let settings = ActSettings {
        task,
        batch,
        action_steps: p.action_steps,
        max_steps,
        success_steps: p.success_steps,
        points: p.eval_points,
        frame: cfg.demos.point_frame,
        scene: cfg.demos.scene(),
        opts: cfg.compute.options(),
        parallel: &parallel,
    };
    let acting = Acting::get(py, &settings, &model)?;
    let params = acting.act.init(py, seed).map_err(&describe)?;
    time_parts(py, &acting, &physics, params.as_any(), &py.None().into_bound(py), seed)
}

/// The same for a trained policy, returned with the task it ran: `checkpoint`'s network, parameters, normaliser,
/// action protocol and scene, on its task unless `task` names another, its evaluation batch unless `batch` is
/// given, `seed`'s episodes (None: its evaluation seed). Where the physics' cost depends on how the hand moves,
/// this is what an evaluation of that policy costs.
pub fn checkpoint_evaluation_parts(
    py: Python<'_>,
    checkpoint: &Path,
    task: Option<String>,
    batch: Option<usize>,
    max_steps: Option<usize>,
    seed: Option<u64>,
) -> anyhow::Result<(String, EvalParts)> {
    anyhow::ensure!(batch != Some(0) && max_steps != Some(0), "the batch and the steps must be positive");
    let describe = afro_lowering::error::py_error(py);
    let request = EvalRequest { task, batch, seed, max_steps, ..Default::default() };
    let c = checkpoint_acting(py, checkpoint, &request)?;
    let ev = &c.acting.evaluator;
    let twin = Twin { task: &c.task, success_steps: c.stage.success_steps, frame: c.frame, scene: c.scene };
    let shape = twin.shape(ev.batch, ev.obs_steps, ev.horizon, ev.action_steps, Some(ev.max_steps));
    let physics = PolicyEvaluator::new(py, &shape, None).map_err(&describe)?;
    let parts = time_parts(py, &c.acting, &physics, c.params.bind(py), c.norms.bind(py), c.seed)?;
    Ok((c.task, parts))
}

/// `afro_loops.bench.evaluation_parts` on an acting policy and its evaluator's cloudless twin.
fn time_parts(
    py: Python<'_>,
    acting: &Acting,
    physics: &PolicyEvaluator,
    params: &Bound<'_, PyAny>,
    norms: &Bound<'_, PyAny>,
    seed: u64,
) -> anyhow::Result<EvalParts> {
    let describe = afro_lowering::error::py_error(py);
    let bench = afro_envs::python::import(py, "afro_loops.bench").map_err(&describe)?;
    let act = acting.act.apply_fn.bind(py);
    let out = bench
        .call_method1("evaluation_parts", (acting.evaluator.python(py), physics.python(py), act, params, norms, seed))
        .map_err(&describe)?
        .cast_into::<PyDict>()
        .map_err(PyErr::from)?;
    let count = |k: &str| -> anyhow::Result<usize> { Ok(item(&out, k)?.extract()?) };
    let timed = |k: &str| -> anyhow::Result<Timed> {
        let (compile_s, run_s): (f64, f64) = item(&out, k)?.extract()?;
        Ok(Timed { compile_s, run_s })
    };
    Ok(EvalParts {
        batch: count("batch")?,
        steps: count("steps")?,
        calls: count("calls")?,
        renders: count("renders")?,
        physics: timed("physics")?,
        env_and_render: timed("env_and_render")?,
        evaluation: timed("evaluation")?,
        policy: timed("policy")?,
    })
}

fn item<'py>(d: &Bound<'py, PyDict>, key: &str) -> anyhow::Result<Bound<'py, PyAny>> {
    d.get_item(key)?.ok_or_else(|| anyhow::anyhow!("evaluation_parts returned no `{key}`"))
}

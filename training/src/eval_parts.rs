//! Where a closed-loop evaluation spends its time (`afro bench eval`): the same evaluator the policy stage builds,
//! a random-init policy of the run's shapes, and the Python timer `afro_loops.bench.evaluation_parts`.

use crate::config::RunConfig;
use crate::policy::{ActSettings, Acting};
use afro_envs::evaluate::{EvalShape, PolicyEvaluator};
use afro_models::policy::PolicyConfig;
use pyo3::prelude::*;
use pyo3::types::PyDict;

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

/// Times one batch of `batch` episodes of `task` (`max_steps` env steps each; None: the task's cap) under a
/// random-init policy shaped as `cfg`'s policy stage would train it on the task (its demos' points, the task's
/// state and action sizes), acting as that stage's evaluations do.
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
    let p = &cfg.policy;
    let m = &cfg.policy.model;
    let shape = |points| EvalShape {
        task,
        batch,
        points,
        obs_steps: m.obs_steps,
        horizon: m.horizon,
        action_steps: p.action_steps,
        max_steps: max_steps.or(p.eval_max_steps),
        agent_pos_dim: None,
        action_dim: None,
        success_steps: p.success_steps,
        point_frame: cfg.demos.point_frame,
        scene: cfg.demos.scene(),
    };
    // Built first: it names the task's state and action sizes, which the policy network takes.
    let physics = PolicyEvaluator::new(py, &shape(0), None).map_err(&describe)?;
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
        max_steps: max_steps.or(p.eval_max_steps),
        success_steps: p.success_steps,
        points: p.eval_points,
        frame: cfg.demos.point_frame,
        scene: cfg.demos.scene(),
        opts: cfg.compute.options(),
        parallel: &parallel,
    };
    let acting = Acting::get(py, &settings, &model)?;
    let params = acting.act.init(py, seed).map_err(&describe)?;
    let bench = afro_envs::python::import(py, "afro_loops.bench").map_err(&describe)?;
    let out = bench
        .call_method1(
            "evaluation_parts",
            (acting.evaluator.python(py), physics.python(py), acting.act.apply_fn.bind(py), params, py.None(), seed),
        )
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

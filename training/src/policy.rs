//! Policy training on a frozen, fine-tuned or from-scratch encoder, with a batched closed-loop MJX evaluation
//! every `eval_every` epochs (fixed episode seeds, DDIM inside the jitted rollout). Checkpoints follow the
//! evaluations: `last.safetensors` (parameters, optimiser state, step) and `best.safetensors` (highest success).
//! With `policy.ema` the parameters' moving average is what is evaluated and saved (see [`policy_ema`]).

use crate::checkpoint::{self, Checkpoint};
use crate::config::{Compute, FeatureInit, MethodConfig, PolicyStageConfig, Pretraining, RunConfig};
use crate::dataset::Demos;
use crate::metrics::MetricsLog;
use crate::normalize::{Limits, Normalizer};
use crate::policy_ema;
use crate::stage::{self, Start};
use crate::windows::{PolicyBatch, PolicyBatchShapes, PolicySampler};
use afro_dsl::ParamGroup;
use afro_envs::evaluate::{Episodes, EvalResult, GoalDistances, PolicyEvaluator};
use afro_lowering::{Model, TrainStep};
use afro_models::policy::{policy_objective, policy_sampler, EncoderMode, PolicyConfig};
use anyhow::{bail, Context};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use serde::Serialize;
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

#[derive(Serialize)]
struct Identity<'a> {
    task: &'a str,
    seed: u64,
    compute: Compute,
    /// The demos' file name (not its path: a moved run directory still resumes).
    demos: String,
    demo_frames: usize,
    method: &'a MethodConfig,
    /// The pretraining checkpoint's own identity and step (not its path): a retrained encoder is a new policy.
    encoder_from: Option<String>,
    /// The demos' point frame, which evaluation renders in.
    point_frame: afro_envs::PointFrame,
    /// The scene's switches, each written only where it is not the default, so the policies of earlier runs keep
    /// their identity (and resume).
    #[serde(skip_serializing_if = "is_true")]
    retaining_wall: bool,
    #[serde(skip_serializing_if = "is_false")]
    render_sites: bool,
    #[serde(skip_serializing_if = "is_true")]
    table_in_cloud: bool,
    #[serde(skip_serializing_if = "is_false")]
    object_in_state: bool,
    /// Whether the demos' actions, which the policy learns to predict, are the clipped ones (the default, not
    /// written) or metaworld's unclipped ones: remade demos of the other kind have the same name and frames.
    #[serde(skip_serializing_if = "is_true")]
    clip_actions: bool,
    policy: &'a PolicyStageConfig,
    model: &'a PolicyConfig,
}

impl<'a> Identity<'a> {
    /// The identity of a policy trained under `cfg`: what comes from the config (compute, the demos' frame and
    /// switches, the stage) is taken from it, so `run` and its tests build it alike.
    #[allow(clippy::too_many_arguments)]
    fn new(
        cfg: &'a RunConfig,
        task: &'a str,
        seed: u64,
        method: &'a MethodConfig,
        demos: String,
        demo_frames: usize,
        encoder_from: Option<String>,
        model: &'a PolicyConfig,
    ) -> Self {
        Identity {
            task,
            seed,
            compute: cfg.compute,
            demos,
            demo_frames,
            method,
            encoder_from,
            point_frame: cfg.demos.point_frame,
            retaining_wall: cfg.demos.retaining_wall,
            render_sites: cfg.demos.render_sites,
            table_in_cloud: cfg.demos.table_in_cloud,
            object_in_state: cfg.demos.object_in_state,
            clip_actions: cfg.demos.clip_actions,
            policy: &cfg.policy,
            model,
        }
    }
}

fn is_true(b: &bool) -> bool {
    *b
}

fn is_false(b: &bool) -> bool {
    !*b
}

#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    pub epoch: u64,
    pub success_rate: f64,
    pub successes: usize,
    pub episodes: usize,
    pub seconds: f64,
    /// Per episode, the task's goal distance at the start, closest and final (metres, to 0.1 mm), where the task
    /// has one: how near the failed episodes came.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal_distance: Option<GoalDistances>,
    /// Per episode, whether it succeeded (empty when read back: the readers need only the counts).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub episode_success: Vec<bool>,
}

/// `g` to 0.1 mm, so the evaluation log stays readable.
fn rounded(g: &GoalDistances) -> GoalDistances {
    let round = |x: f64| (x * 1e4).round() / 1e4;
    let r = |v: &[f64]| v.iter().map(|&x| round(x)).collect();
    let points = |v: &[[f64; 3]]| v.iter().map(|p| p.map(round)).collect();
    GoalDistances {
        start: r(&g.start),
        closest: r(&g.closest),
        last: r(&g.last),
        hand_closest: r(&g.hand_closest),
        hand_at_closest: points(&g.hand_at_closest),
        object_start: points(&g.object_start),
    }
}

/// ", failed episodes (medians): ..." where the evaluation has goal distances and failures.
pub fn failed_summary(result: &EvalResult) -> String {
    match result.failed_medians() {
        Some(m) => format!(
            ", failed episodes (medians): the hand came within {:.3} m of the object, the object within {:.3} m of \
             the goal (from {:.3} m)",
            m.hand, m.closest, m.start
        ),
        None => String::new(),
    }
}

pub struct Outcome {
    pub evaluations: Vec<Evaluation>,
    pub seconds: f64,
    pub checkpoint: PathBuf,
}

/// The policy network as the pipeline runs it: the dataset's shapes, the pretraining encoder, the method's mode.
pub fn model_config(cfg: &RunConfig, demos: &Demos, mode: EncoderMode) -> PolicyConfig {
    PolicyConfig {
        points: demos.shape.points,
        state_dim: demos.shape.agent_pos_dim,
        action_dim: demos.shape.action_dim,
        encoder: cfg.encoder().clone(),
        encoder_mode: mode,
        ..cfg.policy.model.clone()
    }
}

/// The normaliser as the evaluator takes it: {field: (scale, offset) as float32 arrays, or None}.
pub fn norm_dict<'py>(py: Python<'py>, n: &Normalizer) -> PyResult<Bound<'py, PyDict>> {
    let np = py.import("numpy")?;
    let pair = |l: &Limits| -> PyResult<Bound<'py, PyTuple>> {
        let a = |v: &[f32]| np.call_method1("asarray", (v.to_vec(), "float32"));
        PyTuple::new(py, [a(&l.scale)?, a(&l.offset)?])
    };
    let d = PyDict::new(py);
    match &n.point_cloud {
        Some(l) => d.set_item("point_cloud", pair(l)?)?,
        None => d.set_item("point_cloud", py.None())?,
    }
    d.set_item("agent_pos", pair(&n.agent_pos)?)?;
    d.set_item("action", pair(&n.action)?)?;
    Ok(d)
}

/// Copies every `encoder.*` parameter of a pretraining checkpoint into `params` (names and shapes must match).
fn load_encoder<'py>(params: &Bound<'py, PyDict>, from: &Path) -> anyhow::Result<()> {
    let py = params.py();
    let ck = Checkpoint::load(from)?;
    let mut copied = 0;
    for (k, v) in params.iter() {
        let name: String = k.extract()?;
        if !name.starts_with("encoder.") {
            continue;
        }
        let Some(t) = ck.params.get(&name) else {
            bail!("the pretrained checkpoint {} has no `{name}`: its encoder config differs", from.display());
        };
        let shape: Vec<usize> = v.getattr("shape")?.extract()?;
        if shape != t.shape {
            bail!("`{name}` is {:?} in {} but {shape:?} in the policy", t.shape, from.display());
        }
        params.set_item(&name, checkpoint::tensor_to_py(py, t)?)?;
        copied += 1;
    }
    if copied == 0 {
        bail!("the policy has no `encoder.*` parameters to load from {}", from.display());
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
pub fn run(
    py: Python<'_>,
    cfg: &RunConfig,
    task: &str,
    method: &MethodConfig,
    demos: &Demos,
    demos_path: &Path,
    encoder_from: Option<&Path>,
    seed: u64,
    dir: &Path,
    quiet: bool,
) -> anyhow::Result<Outcome> {
    let p = &cfg.policy;
    let describe = afro_lowering::error::py_error(py);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let pc = model_config(cfg, demos, method.encoder);
    match (method.encoder, encoder_from) {
        (EncoderMode::Scratch, Some(_)) => bail!("encoder mode scratch does not start from a pretrained encoder"),
        (EncoderMode::Finetune, None) => bail!("encoder mode finetune needs a pretrained encoder"),
        (EncoderMode::Frozen, None) if method.pretrain != Pretraining::None => {
            bail!("encoder mode frozen with pretrain = {:?} needs its pretrained encoder", method.pretrain)
        }
        _ => {}
    }
    let encoder_identity = match encoder_from {
        Some(path) => {
            let meta = Checkpoint::read_meta(path)?;
            Some(format!("{}\nstep = {}\n", meta.config, meta.step))
        }
        None => None,
    };
    let demos_name = crate::pretrain::file_name(demos_path);
    let identity =
        toml::to_string(&Identity::new(cfg, task, seed, method, demos_name, demos.frames(), encoder_identity, &pc))?;
    let started = Instant::now();
    let eval_path = dir.join("eval.jsonl");
    let start = stage::start(dir, "policy", &identity)?;
    if let Start::Done(_) = &start {
        return Ok(Outcome {
            evaluations: read_evaluations(&eval_path)?,
            seconds: seconds_of(&start),
            checkpoint: dir.join("last.safetensors"),
        });
    }

    let norm = Normalizer::fit(demos, cfg.pretrain.normalize_points)?;
    let sampler =
        Arc::new(PolicySampler::new(demos, &norm, pc.horizon, pc.obs_steps, pc.obs_steps - 1, p.action_steps - 1)?);
    let steps_per_epoch = crate::prefetch::batches_per_epoch(sampler.len(), p.batch)? as u64;
    let total = steps_per_epoch * p.epochs;
    let groups = match (method.encoder, p.encoder_lr) {
        (EncoderMode::Finetune, Some(lr)) => vec![ParamGroup { prefix: "encoder.".into(), lr }],
        _ => vec![],
    };
    let opts = cfg.compute.options();
    let graph = policy_objective(&pc)?;
    let parallel = stage::parallel(py, cfg)?;
    stage::check_split(&parallel, "policy.batch", p.batch)?;
    // No batch wider than the episodes it runs (as `afro eval` does); that batch must split over the devices.
    let eval_batch = p.eval_batch.min(p.eval_episodes);
    stage::check_split(&parallel, "policy.eval_batch", eval_batch)?;
    let mut train = TrainStep::new(py, graph.clone(), "loss", &stage::optimizer(&p.optim, total, groups), opts)?;
    train.distribute(py, &parallel)?;
    let init = Model::lower(py, graph, Some(&["loss"]), opts)?;
    let settings = ActSettings {
        task,
        batch: eval_batch,
        action_steps: p.action_steps,
        max_steps: p.eval_max_steps,
        success_steps: p.success_steps,
        points: p.eval_points,
        frame: cfg.demos.point_frame,
        scene: cfg.demos.scene(),
        opts,
        parallel: &parallel,
    };
    let acting =
        Acting::get(py, &settings, &pc).with_context(|| format!("building the evaluation environments of `{task}`"))?;
    let norms = norm_dict(py, &norm)?;

    // With the moving average, a resumed `last.safetensors` holds it under the policy's names and the optimised
    // parameters under `online.`.
    let (params, opt_state, average, step, first_epoch, seconds_before) = match &start {
        Start::Resume(ck) => {
            let (params, state, average) = if p.ema.enabled {
                let (policy, online) = policy_ema::split_online(ck.params.clone());
                if online.is_empty() {
                    bail!("{}: policy.ema is on but the checkpoint holds no `online.*` parameters", dir.display());
                }
                let (params, state) = stage::restore_parts(py, &train, &online, &ck.opt_state).map_err(describe)?;
                (params, state, Some(checkpoint::params_to_py(py, &policy).map_err(describe)?.into_any()))
            } else {
                let (params, state) = stage::restore(py, &train, ck).map_err(describe)?;
                (params, state, None)
            };
            (params, state, average, ck.meta.step, ck.meta.epoch, seconds_of(&start))
        }
        _ => {
            let params = init.init(py, seed).map_err(describe)?;
            if let Some(from) = encoder_from {
                load_encoder(&params, from)?;
            }
            if p.feature_init == FeatureInit::Standardize {
                let spread = crate::features::standardize_output(py, &params, &pc.encoder, demos, &norm)
                    .context("policy.feature_init = \"standardize\"")?;
                if !quiet {
                    eprintln!(
                        "{task}: the encoder's output standardised over the demos (per-dimension spread {:.4} -> {:.4})",
                        spread.before, spread.after
                    );
                }
            }
            let params = params.into_any();
            let state = train.init_state(py, &params).map_err(describe)?;
            (params, state, None, 0, 0, 0.0)
        }
    };
    // Placed once: every step then returns them replicated (TrainStep::distribute).
    let params = parallel.replicate(params).map_err(describe)?;
    let opt_state = parallel.replicate(opt_state).map_err(describe)?;
    // The average from the checkpoint, or a fresh one at the parameters.
    let average = match average {
        Some(a) => Some(parallel.replicate(a).map_err(describe)?),
        None if p.ema.enabled => Some(policy_ema::copy_tree(&params).map_err(describe)?),
        None => None,
    };
    let average = average.map(|a| policy_ema::Average::new(&p.ema, a, step)).transpose().map_err(describe)?;
    let resumed = matches!(start, Start::Resume(_));
    let mut log = MetricsLog::open(&dir.join("metrics.jsonl"), "step", resumed.then_some(step))?;
    let eval_log = MetricsLog::open(&eval_path, "epoch", resumed.then_some(first_epoch))?;
    let evaluations = if resumed { read_evaluations(&eval_path)? } else { vec![] };
    let best = match &start {
        Start::Resume(ck) => ck.meta.number("best_success"),
        _ => None,
    }
    .unwrap_or_else(|| evaluations.iter().map(|e| e.success_rate).fold(f64::NEG_INFINITY, f64::max));
    let mut hooks = PolicyHooks {
        py,
        parallel: &parallel,
        shapes: sampler.shapes(p.batch),
        task,
        stage: p,
        acting: &acting,
        norms,
        eval_log,
        evaluations,
        best,
        average,
        checkpoints: stage::StageCheckpoints::new(
            "policy",
            dir,
            &identity,
            serde_json::to_string(&norm)?,
            (started, seconds_before),
        ),
    };
    let spec = stage::LoopSpec {
        seed,
        batch: p.batch,
        epochs: p.epochs,
        steps_per_epoch,
        log_every: p.log_every,
        rate_unit: "samples",
        items_per_step: p.batch,
        quiet,
    };
    let start = stage::LoopStart { params, opt_state, step, first_epoch };
    stage::train_loop(py, &spec, &sampler, &train, start, &mut log, &mut hooks)?;
    let seconds = hooks.checkpoints.seconds();
    Ok(Outcome { seconds, evaluations: hooks.evaluations, checkpoint: dir.join("last.safetensors") })
}

/// What policy training does around the shared loop: point clouds, agent_pos and actions into the step, and
/// after every `eval_every` epochs (and the last) an MJX evaluation, `best.safetensors` at a higher success
/// rate and `last.safetensors`.
struct PolicyHooks<'a, 'py> {
    py: Python<'py>,
    parallel: &'a afro_lowering::Parallel,
    shapes: PolicyBatchShapes,
    task: &'a str,
    stage: &'a PolicyStageConfig,
    acting: &'a Acting,
    norms: Bound<'py, PyDict>,
    eval_log: MetricsLog,
    evaluations: Vec<Evaluation>,
    best: f64,
    /// The parameters' moving average (`policy.ema`): evaluated and saved in place of the optimised ones.
    average: Option<policy_ema::Average<'py>>,
    checkpoints: stage::StageCheckpoints<'a>,
}

impl<'py> stage::StageHooks<'py> for PolicyHooks<'_, 'py> {
    type Batch = PolicyBatch;

    fn checkpoints(&self) -> &stage::StageCheckpoints<'_> {
        &self.checkpoints
    }

    fn inputs(&mut self, batch: &PolicyBatch) -> PyResult<Bound<'py, PyDict>> {
        let (py, parallel, shapes) = (self.py, self.parallel, &self.shapes);
        let inputs = PyDict::new(py);
        let put = |data: &[f32], shape: &[usize]| stage::batch_array(py, parallel, data, shape);
        inputs.set_item("point_cloud", put(batch.point_cloud(), &shapes.point_cloud)?)?;
        inputs.set_item("agent_pos", put(batch.agent_pos(), &shapes.agent_pos)?)?;
        inputs.set_item("action", put(batch.action(), &shapes.action)?)?;
        Ok(inputs)
    }

    fn after_step(&mut self, params: Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        if let Some(a) = &mut self.average {
            a.step(&params)?;
        }
        Ok(params)
    }

    fn end_epoch(&mut self, end: stage::EpochEnd<'_, 'py>) -> anyhow::Result<()> {
        let (p, done) = (self.stage, end.done);
        if done % p.eval_every != 0 && done != p.epochs {
            return Ok(());
        }
        let py = self.py;
        let policy = self.average.as_ref().map_or(end.params, |a| &a.params);
        end.bar.set_message(format!("evaluating {} episodes", p.eval_episodes));
        let eval_seed = if p.eval_fresh { p.eval_seed + done } else { p.eval_seed };
        let t0 = Instant::now();
        let act = self.acting.act.apply_fn.bind(py);
        let result = self
            .acting
            .evaluator
            .evaluate(py, act.as_any(), policy, self.norms.as_any(), eval_seed, Episodes::First(p.eval_episodes))
            .map_err(afro_lowering::error::py_error(py))
            .context("policy evaluation")?;
        let e = Evaluation {
            epoch: done,
            success_rate: result.success_rate(),
            successes: result.successes(),
            episodes: result.episodes(),
            seconds: t0.elapsed().as_secs_f64(),
            goal_distance: result.goal_distance.as_ref().map(rounded),
            episode_success: result.success.clone(),
        };
        let rec = serde_json::to_value(&e)?.as_object().cloned().unwrap_or_default();
        self.eval_log.write(&rec)?;
        end.bar.println(format!(
            "policy {}: epoch {done} success {:.0}% ({}/{}), evaluation {:.0} s{}",
            self.task,
            100.0 * e.success_rate,
            e.successes,
            e.episodes,
            e.seconds,
            failed_summary(&result)
        ));
        if e.success_rate > self.best {
            self.best = e.success_rate;
            let extra = vec![("success_rate", self.best.to_string())];
            self.checkpoints.save("best.safetensors", (end.step, done), extra, policy, None)?;
        }
        self.evaluations.push(e);
        let extra = vec![
            ("seconds", self.checkpoints.seconds().to_string()),
            ("best_success", self.best.to_string()),
            ("done", (done == p.epochs).to_string()),
        ];
        let params = match &self.average {
            Some(a) => policy_ema::with_online(&a.params, end.params)?.into_any(),
            None => end.params.clone(),
        };
        self.checkpoints.save("last.safetensors", (end.step, done), extra, &params, Some(end.opt_state))?;
        Ok(())
    }
}

/// The acting graph and the evaluation environments of one task, kept for the process: methods whose policy
/// networks have the same shape (AFRO's frozen encoder and DP3's trained one do) share one compiled rollout.
pub(crate) struct Acting {
    pub(crate) act: Model,
    pub(crate) evaluator: PolicyEvaluator,
}

thread_local! {
    static ACTING: std::cell::RefCell<std::collections::HashMap<String, std::rc::Rc<Acting>>> =
        Default::default();
}

/// What an evaluator is built for, besides the policy network.
pub(crate) struct ActSettings<'a> {
    pub(crate) task: &'a str,
    pub(crate) batch: usize,
    pub(crate) action_steps: usize,
    pub(crate) max_steps: Option<usize>,
    pub(crate) success_steps: afro_envs::evaluate::SuccessSteps,
    /// Points the evaluation renders per cloud (None: the training clouds'); the encoder takes any count.
    pub(crate) points: Option<usize>,
    pub(crate) frame: afro_envs::PointFrame,
    pub(crate) scene: afro_envs::Scene,
    pub(crate) opts: afro_lowering::LowerOptions,
    /// Episodes of a batch are split over its rollout mesh.
    pub(crate) parallel: &'a afro_lowering::Parallel,
}

impl Acting {
    pub(crate) fn get(
        py: Python<'_>,
        s: &ActSettings<'_>,
        model: &PolicyConfig,
    ) -> anyhow::Result<std::rc::Rc<Acting>> {
        let model = &PolicyConfig { points: s.points.unwrap_or(model.points), ..model.clone() };
        // The acting graph never freezes anything, so the encoder mode is not part of its identity.
        let shape = PolicyConfig { encoder_mode: EncoderMode::Frozen, ..model.clone() };
        let key = format!(
            "{}|{:?}|{:?}|{}|{}|{:?}|{:?}|{:?}|{}|{}",
            s.task,
            s.frame,
            s.scene,
            s.batch,
            s.action_steps,
            s.max_steps,
            s.success_steps,
            s.opts.compute,
            s.parallel.devices(),
            toml::to_string(&shape)?
        );
        if let Some(a) = ACTING.with(|c| c.borrow().get(&key).cloned()) {
            return Ok(a);
        }
        let describe = afro_lowering::error::py_error(py);
        let act = Model::lower(py, policy_sampler(model)?, None, s.opts)?;
        let mesh = s.parallel.rollout_mesh(py);
        let evaluator = PolicyEvaluator::new(
            py,
            &afro_envs::evaluate::EvalShape {
                task: s.task,
                batch: s.batch,
                points: model.points,
                obs_steps: model.obs_steps,
                horizon: model.horizon,
                action_steps: s.action_steps,
                max_steps: s.max_steps,
                agent_pos_dim: Some(model.state_dim),
                action_dim: Some(model.action_dim),
                success_steps: s.success_steps,
                point_frame: s.frame,
                scene: s.scene,
            },
            mesh.as_ref(),
        )
        .map_err(describe)?;
        let a = std::rc::Rc::new(Acting { act, evaluator });
        ACTING.with(|c| c.borrow_mut().insert(key, a.clone()));
        Ok(a)
    }
}

fn seconds_of(start: &Start) -> f64 {
    match start {
        Start::Resume(ck) => ck.meta.number("seconds").unwrap_or(0.0),
        Start::Done(meta) => meta.number("seconds").unwrap_or(0.0),
        Start::Fresh => 0.0,
    }
}

pub fn read_evaluations(path: &Path) -> anyhow::Result<Vec<Evaluation>> {
    if !path.exists() {
        return Ok(vec![]);
    }
    let num = |r: &Map<String, Value>, k: &str| r.get(k).and_then(Value::as_f64).unwrap_or(f64::NAN);
    Ok(crate::metrics::read(path)?
        .iter()
        .map(|r| Evaluation {
            epoch: num(r, "epoch") as u64,
            success_rate: num(r, "success_rate"),
            successes: num(r, "successes") as usize,
            episodes: num(r, "episodes") as usize,
            seconds: num(r, "seconds"),
            goal_distance: None, // not needed by the readers (the summary and the report)
            episode_success: Vec::new(),
        })
        .collect())
}

/// What to evaluate; every `None` takes the value the policy was trained and evaluated with.
#[derive(Clone, Debug, Default)]
pub struct EvalRequest {
    pub task: Option<String>,
    pub episodes: Option<usize>,
    pub batch: Option<usize>,
    pub seed: Option<u64>,
    /// Devices to split each batch's episodes over (None: one; 0: all visible).
    pub devices: Option<usize>,
    /// The DDIM update to act with in place of the one trained with (acting only: the parameters do not
    /// depend on it), so one checkpoint compares samplers on the same episodes.
    pub ddim_update: Option<afro_models::diffusion::DdimUpdate>,
    /// Act with the optimised parameters a `policy.ema` run keeps in `last.safetensors` instead of their
    /// average.
    pub online: bool,
    /// Run the episodes a demo set started from (its seed and kept episodes) instead of `episodes` of `seed`:
    /// whether the policy reproduces its own demos.
    pub starts: Option<crate::demos::DemoStarts>,
    /// Env steps per episode in place of the run's (`afro bench eval --steps`; None: the run's).
    pub max_steps: Option<usize>,
}

/// Evaluates a policy checkpoint (`last` or `best`); the network, the normaliser, the action protocol and, unless
/// asked otherwise, the task, episodes and DDIM update come from the checkpoint itself. Returns the task, the DDIM
/// update it acted with and the result.
pub fn evaluate_checkpoint(py: Python<'_>, path: &Path, request: &EvalRequest) -> anyhow::Result<CheckpointEval> {
    let describe = afro_lowering::error::py_error(py);
    let c = checkpoint_acting(py, path, request)?;
    let (act, params, norms) = (c.acting.act.apply_fn.bind(py), c.params.bind(py), c.norms.bind(py));
    let which = request.starts.as_ref().map_or(Episodes::First(c.episodes), |s| Episodes::At(&s.indices));
    let result = c.acting.evaluator.evaluate(py, act.as_any(), params, norms, c.seed, which).map_err(describe)?;
    Ok(CheckpointEval { task: c.task, ddim_update: c.ddim_update, parameters: c.parameters, seed: c.seed, result })
}

/// A policy checkpoint ready to act: the evaluator and acting graph its stored config builds, its parameters and
/// normaliser as the evaluator takes them, and what [`evaluate_checkpoint`] resolved from the request.
pub(crate) struct CheckpointActing {
    pub(crate) acting: std::rc::Rc<Acting>,
    pub(crate) params: Py<PyAny>,
    pub(crate) norms: Py<PyAny>,
    pub(crate) task: String,
    pub(crate) ddim_update: afro_models::diffusion::DdimUpdate,
    pub(crate) parameters: &'static str,
    pub(crate) seed: u64,
    pub(crate) episodes: usize,
    /// The stored policy stage settings, the clouds' frame and the scene the demos were made in.
    pub(crate) stage: PolicyStageConfig,
    pub(crate) frame: afro_envs::PointFrame,
    pub(crate) scene: afro_envs::Scene,
}

/// Loads a policy checkpoint for acting as [`evaluate_checkpoint`] describes.
pub(crate) fn checkpoint_acting(
    py: Python<'_>,
    path: &Path,
    request: &EvalRequest,
) -> anyhow::Result<CheckpointActing> {
    let describe = afro_lowering::error::py_error(py);
    let ck = Checkpoint::load(path)?;
    if ck.meta.kind != "policy" {
        bail!("{} is a `{}` checkpoint, not a policy", path.display(), ck.meta.kind);
    }
    let identity: toml::Table = toml::from_str(&ck.meta.config)
        .with_context(|| format!("{}: the stored config is not TOML", path.display()))?;
    let stored = |key: &str| -> anyhow::Result<toml::Value> {
        identity.get(key).cloned().with_context(|| format!("{}: the stored config has no [{key}]", path.display()))
    };
    let mut model: PolicyConfig =
        stored("model")?.try_into().with_context(|| format!("{}: the stored policy model config", path.display()))?;
    if let Some(update) = request.ddim_update {
        model.sampler.ddim_update = update;
    }
    let stage: PolicyStageConfig =
        stored("policy")?.try_into().with_context(|| format!("{}: the stored policy settings", path.display()))?;
    // Keys a checkpoint from before they existed lacks: their default then.
    fn stored_or_default<T: serde::de::DeserializeOwned + Default>(
        identity: &toml::Table,
        key: &str,
        path: &Path,
    ) -> anyhow::Result<T> {
        match identity.get(key) {
            Some(v) => v.clone().try_into().with_context(|| format!("{}: the stored `{key}`", path.display())),
            None => Ok(T::default()),
        }
    }
    let point_frame: afro_envs::PointFrame = stored_or_default(&identity, "point_frame", path)?;
    // Stored only when they differ from the earlier scene (see `Identity`).
    let stored_bool = |key: &str, absent: bool| -> anyhow::Result<bool> {
        match identity.get(key) {
            None => Ok(absent),
            Some(v) => v.as_bool().with_context(|| format!("{}: the stored `{key}` is not a bool", path.display())),
        }
    };
    let before = afro_envs::Scene::default();
    let scene = afro_envs::Scene {
        retaining_wall: stored_bool("retaining_wall", before.retaining_wall)?,
        render_sites: stored_bool("render_sites", before.render_sites)?,
        table_in_cloud: stored_bool("table_in_cloud", before.table_in_cloud)?,
        object_in_state: stored_bool("object_in_state", before.object_in_state)?,
    };
    let compute: Compute = stored_or_default(&identity, "compute", path)?;
    let trained_on = identity.get("task").and_then(|v| v.as_str()).map(str::to_string);
    let asked = match (&request.task, &request.starts) {
        (Some(t), Some(s)) if *t != s.task => bail!("--task {t}: the demo set whose starts to run is of `{}`", s.task),
        (Some(t), _) => Some(t.clone()),
        (None, s) => s.as_ref().map(|s| s.task.clone()),
    };
    let task = match (&asked, &trained_on) {
        (Some(t), Some(trained)) if t != trained => {
            eprintln!("warning: {} was trained on `{trained}`, evaluating it on `{t}`", path.display());
            t.clone()
        }
        (Some(t), _) => t.clone(),
        (None, Some(trained)) => trained.clone(),
        (None, None) => bail!("{} does not record its task: pass --task", path.display()),
    };
    let task = task.as_str();
    if request.starts.is_some() && (request.episodes.is_some() || request.seed.is_some()) {
        bail!("a demo set's starts give the episodes and their seed: leave out --episodes and --seed");
    }
    let episodes = request.starts.as_ref().map_or(request.episodes.unwrap_or(stage.eval_episodes), |s| s.indices.len());
    let batch = request.batch.unwrap_or(stage.eval_batch).min(episodes);
    let seed = request.starts.as_ref().map_or(request.seed.unwrap_or(stage.eval_seed), |s| s.seed);
    let norm: Normalizer = serde_json::from_str(&ck.meta.normalizer)
        .with_context(|| format!("{}: the stored normaliser", path.display()))?;
    let opts = compute.options();
    // A run with the moving average keeps its optimised parameters beside it; the policy is the average.
    let (policy, online) = policy_ema::split_online(ck.params);
    let (params, parameters) = match (request.online, online.is_empty()) {
        (false, _) => (policy, if stage.ema.enabled { "averaged" } else { "trained" }),
        (true, false) => (online, "online"),
        (true, true) => bail!(
            "{}: --online needs the `last.safetensors` of a run with policy.ema on (it keeps the optimised \
             parameters beside their average); this checkpoint holds one set",
            path.display()
        ),
    };
    let params = checkpoint::params_to_py(py, &params).map_err(describe)?;
    let parallel = afro_lowering::Parallel::new(py, request.devices.unwrap_or(1))
        .map_err(|e| anyhow::anyhow!("--devices: {e}"))?;
    let settings = ActSettings {
        task,
        batch,
        action_steps: stage.action_steps,
        max_steps: request.max_steps.or(stage.eval_max_steps),
        success_steps: stage.success_steps,
        points: stage.eval_points,
        frame: point_frame,
        scene,
        opts,
        parallel: &parallel,
    };
    let acting = Acting::get(py, &settings, &model)?;
    let norms = norm_dict(py, &norm)?;
    Ok(CheckpointActing {
        acting,
        params: params.into_any().unbind(),
        norms: norms.into_any().unbind(),
        task: task.to_string(),
        ddim_update: model.sampler.ddim_update,
        parameters,
        seed,
        episodes,
        stage,
        frame: point_frame,
        scene,
    })
}

/// What [`evaluate_checkpoint`] ran and what came of it, with the defaults it resolved from the checkpoint.
pub struct CheckpointEval {
    pub task: String,
    pub ddim_update: afro_models::diffusion::DdimUpdate,
    /// Which parameters acted: `trained` (a run without `policy.ema`), `averaged` (with it, the default) or
    /// `online` (its optimised ones, `--online`).
    pub parameters: &'static str,
    /// The seed of the evaluation episodes (the request's, else the run's `policy.eval_seed`).
    pub seed: u64,
    pub result: EvalResult,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The policy identity for `cfg`'s demos switches, with everything else fixed.
    fn identity_text(cfg: &RunConfig) -> String {
        let method = cfg.method_config("dp3").unwrap();
        let identity =
            Identity::new(cfg, "dial-turn", 0, &method, "dial-turn.mcap".into(), 5000, None, &cfg.policy.model);
        toml::to_string(&identity).unwrap()
    }

    #[test]
    fn the_identity_names_the_demos_switches_only_where_they_are_not_the_default() {
        let plain = identity_text(&RunConfig::default());
        // Policies trained before the switches existed keep their identity, so they resume.
        for key in ["retaining_wall", "render_sites", "clip_actions", "table_in_cloud", "object_in_state"] {
            assert!(!plain.contains(key), "{key} in the default identity:\n{plain}");
        }
        // Each switch away from its default is written, and trains another policy: remade demos of the other kind
        // (unclipped actions, clouds without the table, a state with the object) have the same name and frames.
        type Switch = fn(&mut crate::config::DemosConfig);
        let switched: [(Switch, &str); 3] = [
            (|d| d.clip_actions = false, "clip_actions = false"),
            (|d| d.table_in_cloud = false, "table_in_cloud = false"),
            (|d| d.object_in_state = true, "object_in_state = true"),
        ];
        for (switch, written) in switched {
            let mut cfg = RunConfig::default();
            switch(&mut cfg.demos);
            let text = identity_text(&cfg);
            assert!(text.contains(written), "{text}");
            assert_ne!(text, plain, "{written} trains another policy");
        }
    }
}

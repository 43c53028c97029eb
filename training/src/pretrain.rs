//! Encoder pretraining (AFRO, or the DynaMo-3D, Point-MAE and PointDif baselines): one jitted train step (parameters and optimiser state stay on the device, buffers
//! donated), the EMA teacher update after every step with the per-epoch momentum schedule, metrics to JSONL,
//! `last.safetensors` every `checkpoint_every` epochs (atomic), `best.safetensors` at the lowest epoch loss.
//! Everything random is a function of (seed, epoch, step), so a killed run resumed from its checkpoint ends
//! where an uninterrupted one does.

use crate::config::{Compute, PretrainConfig, Pretraining, RunConfig};
use crate::dataset::Demos;
use crate::metrics::MetricsLog;
use crate::normalize::Normalizer;
use crate::stage::{self, Start};
use crate::windows::{PairBatch, PairSampler};
use afro_dsl::Graph;
use afro_lowering::{Model, TrainStep};
use afro_models::afro::{
    afro_objective, afro_window_objective, AfroConfig, EmaSchedule, EmaTiming, TeacherInit, ENCODER, TARGET_ENCODER,
};
use afro_models::dynamo::{dynamo_objective, DynamoConfig, DynamoTarget};
use anyhow::Context;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use serde::Serialize;
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// The settings a checkpoint must agree with to be resumed.
#[derive(Serialize)]
struct Identity<'a> {
    objective: &'static str,
    seed: u64,
    compute: Compute,
    /// The demos' file name (not its path: a moved run directory still resumes).
    demos: String,
    demo_frames: usize,
    pretrain: &'a PretrainConfig,
}

pub struct Outcome {
    /// `last.safetensors` of the finished stage (its `encoder.*` parameters are the pretrained encoder).
    pub checkpoint: PathBuf,
    pub seconds: f64,
    pub steps: u64,
    pub final_loss: f64,
    /// All `pretrain.epochs` done (false: stopped at a time limit, `last.safetensors` resumes it).
    pub finished: bool,
}

/// The objective as the pipeline runs it: the dataset's point count, everything else from the config.
pub fn objective_config(cfg: &RunConfig, points: usize) -> AfroConfig {
    AfroConfig { points, ..cfg.pretrain.model.clone() }
}

/// The DynaMo-3D objective as the pipeline runs it: the dataset's point count and the one encoder of the config.
pub fn dynamo_config(cfg: &RunConfig, points: usize) -> DynamoConfig {
    DynamoConfig { points, encoder: cfg.encoder().clone(), ..cfg.pretrain.dynamo3d.clone() }
}

/// What the objectives differ in besides how windows are cut ([`Objective::window`]): the graph and its inputs,
/// and the teacher.
struct Objective {
    /// Whole windows under this input name (`[batch, frames, points, xyz]`), or pair lists (`obs_t`, `obs_tk`).
    frames_input: Option<&'static str>,
    graph: Graph,
    /// The EMA teacher (`target_encoder.*`), if there is one: whether it starts as a copy, its schedule.
    teacher: Option<(bool, EmaSchedule)>,
}

impl Objective {
    /// `kind`'s frames per window and the step between the frames it sees; the graph follows once the sampler
    /// knows the pairs per window.
    fn window(cfg: &RunConfig, kind: Pretraining) -> (usize, usize) {
        match kind {
            Pretraining::Dynamo3d => (cfg.pretrain.dynamo3d.frames, 1),
            Pretraining::PointMae => (cfg.pretrain.point_mae.frames, 1),
            Pretraining::Pointdif => (cfg.pretrain.pointdif.frames, 1),
            _ => (cfg.pretrain.window, cfg.pretrain.model.interval),
        }
    }

    fn new(cfg: &RunConfig, kind: Pretraining, points: usize, pairs_per_window: usize) -> anyhow::Result<Objective> {
        let p = &cfg.pretrain;
        Ok(match kind {
            Pretraining::Dynamo3d => {
                let m = dynamo_config(cfg, points);
                let teacher = (m.target == DynamoTarget::Ema).then(|| (true, m.ema.clone()));
                Objective { frames_input: Some("obs"), graph: dynamo_objective(&m)?, teacher }
            }
            Pretraining::PointMae | Pretraining::Pointdif => {
                let graph = cfg.static_objective(kind, points).expect("a static kind")?;
                Objective { frames_input: Some("obs"), graph, teacher: None }
            }
            _ => {
                let m = objective_config(cfg, points);
                let (frames_input, graph) = if p.share_frames {
                    (Some("frames"), afro_window_objective(&m, pairs_per_window)?)
                } else {
                    (None, afro_objective(&m)?)
                };
                let teacher = Some((m.teacher_init == TeacherInit::Copy, m.ema.clone()));
                Objective { frames_input, graph, teacher }
            }
        })
    }
}

pub fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

#[allow(clippy::too_many_arguments)]
pub fn run(
    py: Python<'_>,
    cfg: &RunConfig,
    kind: Pretraining,
    demos: &Demos,
    demos_path: &Path,
    seed: u64,
    dir: &Path,
    quiet: bool,
    limit: Option<std::time::Duration>,
) -> anyhow::Result<Outcome> {
    let p = &cfg.pretrain;
    let describe = afro_lowering::error::py_error(py);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    anyhow::ensure!(kind != Pretraining::None, "pretraining `none` has nothing to run");
    let identity = toml::to_string(&Identity {
        objective: kind.name(),
        seed,
        compute: cfg.compute,
        demos: file_name(demos_path),
        demo_frames: demos.frames(),
        pretrain: p,
    })?;
    let started = Instant::now();
    let start = stage::start(dir, "pretrain", &identity)?;
    if let Start::Done(meta) = &start {
        let seconds = meta.number("seconds").unwrap_or(0.0);
        let final_loss = meta.number("final_loss").unwrap_or(f64::NAN);
        let checkpoint = dir.join("last.safetensors");
        return Ok(Outcome { checkpoint, seconds, steps: meta.step, final_loss, finished: true });
    }

    let held_out = demos.without_last(p.holdout_episodes)?;
    let demos = &held_out;
    let norm = Normalizer::fit(demos, p.normalize_points)?;
    let (window, interval) = Objective::window(cfg, kind);
    let sampler = PairSampler::new(demos, &norm, window, interval, p.pad_before, p.pad_after)?;
    let objective = Objective::new(cfg, kind, demos.shape.points, sampler.pairs_per_window())?;
    let windows_input = objective.frames_input;
    let sampler = Arc::new(sampler.sharing_frames(windows_input.is_some()));
    let steps_per_epoch = crate::prefetch::batches_per_epoch(sampler.len(), p.batch)? as u64;
    let total = steps_per_epoch * p.epochs;
    let pairs = sampler.pairs_per_window() * p.batch;
    let points = demos.shape.points;
    let graph = objective.graph;
    let opts = cfg.compute.options();
    let optimizer = stage::optimizer(&p.optim, total, vec![]);
    let parallel = stage::parallel(py, cfg)?;
    let what = format!("pretrain.batch ({} windows x {} frame pairs)", p.batch, sampler.pairs_per_window());
    stage::check_split(&parallel, &what, if windows_input.is_some() { p.batch } else { pairs })?;
    let mut train = TrainStep::new(py, graph.clone(), "loss", &optimizer, opts)?;
    train.distribute(py, &parallel)?;
    let model = Model::lower(py, graph, Some(&["loss"]), opts)?;
    let ema = afro_lowering::teacher::teacher_ema(py, ENCODER, TARGET_ENCODER).map_err(describe)?;

    let (params, opt_state, step, first_epoch, best, seconds_before) = match &start {
        Start::Resume(ck) => {
            let (params, state) = stage::restore(py, &train, ck).map_err(describe)?;
            let best = ck.meta.number("best_loss").unwrap_or(f64::INFINITY);
            let secs = ck.meta.number("seconds").unwrap_or(0.0);
            (params, state, ck.meta.step, ck.meta.epoch, best, secs)
        }
        _ => {
            let mut params = model.init(py, seed).map_err(describe)?;
            if matches!(objective.teacher, Some((true, _))) {
                params =
                    afro_lowering::teacher::copy_into_teacher(&params, ENCODER, TARGET_ENCODER).map_err(describe)?;
            }
            let params = params.into_any();
            let state = train.init_state(py, &params).map_err(describe)?;
            (params, state, 0, 0, f64::INFINITY, 0.0)
        }
    };
    // Placed once: every step then returns them replicated (TrainStep::distribute).
    let params = parallel.replicate(params).map_err(describe)?;
    let opt_state = parallel.replicate(opt_state).map_err(describe)?;
    let resumed = matches!(start, Start::Resume(_));
    let mut log = MetricsLog::open(&dir.join("metrics.jsonl"), "step", resumed.then_some(step))?;
    let schedule = objective.teacher.map(|(_, s)| s);
    let mut hooks = PretrainHooks {
        py,
        parallel: &parallel,
        frames_input: windows_input,
        pair_shape: [pairs, points, 3],
        teacher: schedule.map(|s| Teacher { ema: ema.into_bound(py), schedule: s, momentum: None }),
        epochs: p.epochs,
        checkpoint_every: p.checkpoint_every,
        checkpoints: stage::StageCheckpoints::new(
            "pretrain",
            dir,
            &identity,
            serde_json::to_string(&norm)?,
            (started, seconds_before),
        ),
        best,
        // A limit past what the clock can hold is no limit.
        deadline: limit.and_then(|l| started.checked_add(l)),
        stopped: false,
    };
    let spec = stage::LoopSpec {
        seed,
        batch: p.batch,
        epochs: p.epochs,
        steps_per_epoch,
        log_every: p.log_every,
        rate_unit: "pairs",
        items_per_step: pairs,
        quiet,
    };
    let start = stage::LoopStart { params, opt_state, step, first_epoch };
    let end = stage::train_loop(py, &spec, &sampler, &train, start, &mut log, &mut hooks)?;
    Ok(Outcome {
        checkpoint: dir.join("last.safetensors"),
        seconds: hooks.checkpoints.seconds(),
        steps: end.step,
        final_loss: end.last_loss,
        finished: !hooks.stopped,
    })
}

/// The EMA teacher: its jitted update, the momentum schedule, and this epoch's momentum.
struct Teacher<'py> {
    ema: Bound<'py, PyAny>,
    schedule: EmaSchedule,
    momentum: Option<(f64, Bound<'py, PyAny>)>,
}

/// What pretraining does around the shared loop: frames or frame pairs into the step, the teacher's update
/// before or after each step, and after each epoch `best.safetensors` at a lower epoch loss and
/// `last.safetensors` every `checkpoint_every` epochs and at the end.
struct PretrainHooks<'a, 'py> {
    py: Python<'py>,
    parallel: &'a afro_lowering::Parallel,
    /// The windows' input name when the graph takes whole windows, else pairs of `pair_shape` go in.
    frames_input: Option<&'static str>,
    pair_shape: [usize; 3],
    teacher: Option<Teacher<'py>>,
    epochs: u64,
    checkpoint_every: u64,
    checkpoints: stage::StageCheckpoints<'a>,
    best: f64,
    /// Past it, the loop stops at the next epoch end (saving `last.safetensors` there), unless that is the last.
    deadline: Option<Instant>,
    stopped: bool,
}

impl<'py> PretrainHooks<'_, 'py> {
    fn ema_at(&self, timing: EmaTiming, params: Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        match &self.teacher {
            Some(Teacher { ema, schedule, momentum: Some((_, m)) }) if schedule.timing == timing => {
                ema.call1((params, m))
            }
            _ => Ok(params),
        }
    }
}

impl<'py> stage::StageHooks<'py> for PretrainHooks<'_, 'py> {
    type Batch = PairBatch;

    fn checkpoints(&self) -> &stage::StageCheckpoints<'_> {
        &self.checkpoints
    }

    fn inputs(&mut self, batch: &PairBatch) -> PyResult<Bound<'py, PyDict>> {
        let (py, parallel) = (self.py, self.parallel);
        let inputs = PyDict::new(py);
        if let Some(name) = self.frames_input {
            inputs.set_item(name, stage::batch_array(py, parallel, batch.frames(), &batch.frames_shape())?)?;
        } else {
            inputs.set_item("obs_t", stage::batch_array(py, parallel, batch.obs_t(), &self.pair_shape)?)?;
            inputs.set_item("obs_tk", stage::batch_array(py, parallel, batch.obs_tk(), &self.pair_shape)?)?;
        }
        Ok(inputs)
    }

    fn begin_epoch(&mut self, epoch: u64) -> PyResult<()> {
        let py = self.py;
        if let Some(t) = &mut self.teacher {
            let m = t.schedule.momentum(epoch as usize);
            t.momentum = Some((m, py.import("jax.numpy")?.call_method1("float32", (m,))?));
        }
        Ok(())
    }

    fn before_step(&mut self, params: Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        self.ema_at(EmaTiming::BeforeStep, params)
    }

    fn after_step(&mut self, params: Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        self.ema_at(EmaTiming::AfterStep, params)
    }

    fn log_fields(&self, record: &mut Map<String, Value>) {
        if let Some(Teacher { momentum: Some((m, _)), .. }) = &self.teacher {
            record.insert("ema_momentum".into(), (*m).into());
        }
    }

    fn end_epoch(&mut self, end: stage::EpochEnd<'_, 'py>) -> anyhow::Result<()> {
        if end.mean_loss < self.best {
            self.best = end.mean_loss;
            let extra = vec![("epoch_loss", end.mean_loss.to_string())];
            self.checkpoints.save("best.safetensors", (end.step, end.done), extra, end.params, None)?;
        }
        self.stopped = end.done < self.epochs && self.deadline.is_some_and(|d| Instant::now() >= d);
        if end.done.is_multiple_of(self.checkpoint_every) || end.done == self.epochs || self.stopped {
            let extra = vec![
                ("best_loss", self.best.to_string()),
                ("seconds", self.checkpoints.seconds().to_string()),
                ("final_loss", end.last_loss.to_string()),
                ("done", (end.done == self.epochs).to_string()),
            ];
            let at = (end.step, end.done);
            self.checkpoints.save("last.safetensors", at, extra, end.params, Some(end.opt_state))?;
        }
        Ok(())
    }

    fn stop(&self) -> bool {
        self.stopped
    }
}

//! What the pretraining and policy stages share: the optimiser from the config, the device mesh and host
//! batches onto it, the progress bar, the step rng, the checkpoint-or-resume decision, and the training loop
//! itself ([`train_loop`]: epochs of prefetched batches, steps, logging, the NaN stop), which each stage drives
//! through its [`StageHooks`] (its inputs, what it does around a step and at the end of an epoch).

use crate::checkpoint::{self, Checkpoint, CheckpointMeta};
use crate::config::{OptimConfig, RunConfig};
use crate::metrics::MetricsLog;
use crate::prefetch::{Prefetcher, Sampler};
use afro_dsl::{OptimizerSpec, ParamGroup, Schedule};
use afro_lowering::Parallel;
use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use serde_json::{Map, Value};
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// AdamW with warm-up then cosine decay to 0 over the stage's `total_steps`.
pub fn optimizer(o: &OptimConfig, total_steps: u64, groups: Vec<ParamGroup>) -> OptimizerSpec {
    OptimizerSpec {
        name: "adamw".into(),
        lr: o.lr,
        b1: o.b1,
        b2: o.b2,
        eps: o.eps,
        weight_decay: o.weight_decay,
        schedule: Schedule::WarmupCosine {
            warmup_steps: o.warmup_steps.min(total_steps.saturating_sub(1)),
            decay_steps: total_steps.max(1),
            end_value: 0.0,
        },
        clip_grad_norm: None,
        groups,
    }
}

/// A row-major f32 host buffer as a device array of `shape` (one copy to the host bytes, one to the device).
pub fn device_array<'py>(py: Python<'py>, data: &[f32], shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    batch_array(py, &Parallel::single(), data, shape)
}

/// A row-major f32 host batch as a device array of `shape`, split on its leading axis over the mesh.
pub fn batch_array<'py>(
    py: Python<'py>,
    parallel: &Parallel,
    data: &[f32],
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    debug_assert_eq!(data.len(), shape.iter().product::<usize>());
    let np = py.import("numpy")?;
    let host = np.call_method1("frombuffer", (PyBytes::new(py, bytemuck::cast_slice(data)), "float32"))?;
    parallel.shard_batch(&host.call_method1("reshape", (shape.to_vec(),))?)
}

/// The mesh that `parallel.devices` asks for.
pub fn parallel(py: Python<'_>, cfg: &RunConfig) -> anyhow::Result<Parallel> {
    let n = cfg.parallel.devices;
    Parallel::new(py, n).map_err(|e| anyhow::anyhow!("parallel.devices = {n}: {e}"))
}

/// Refuses a batch of `rows` that does not split evenly over the mesh; `what` names the setting.
pub fn check_split(parallel: &Parallel, what: &str, rows: usize) -> anyhow::Result<()> {
    if !parallel.divides(rows) {
        bail!("{what}: {rows} rows do not split evenly over the {} devices of parallel.devices", parallel.devices());
    }
    Ok(())
}

/// The rngs of a stage's optimisation steps: step `s` draws `fold_in(key(seed), s)`, so a resumed run draws
/// what it would have. The base key is made once, not per step.
pub struct StepRng<'py> {
    fold_in: Bound<'py, PyAny>,
    base: Bound<'py, PyAny>,
}

impl<'py> StepRng<'py> {
    pub fn new(py: Python<'py>, seed: u64) -> PyResult<Self> {
        let random = py.import("jax.random")?;
        Ok(StepRng { base: random.call_method1("key", (seed,))?, fold_in: random.getattr("fold_in")? })
    }

    pub fn at(&self, step: u64) -> PyResult<Bound<'py, PyAny>> {
        self.fold_in.call1((&self.base, step))
    }
}

pub fn progress(total: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{what} [{{bar:30}}] {{pos}}/{{len}} steps {{msg}} {{elapsed}} ({{eta}} left)"
        ))
        .unwrap()
        .progress_chars("=> "),
    );
    bar
}

/// Scalars of a metrics dict as f64.
pub fn scalars(metrics: &Bound<'_, PyDict>) -> PyResult<Vec<(String, f64)>> {
    metrics.iter().map(|(k, v)| Ok((k.extract::<String>()?, v.extract::<f64>()?))).collect()
}

/// Where a stage starts: fresh, from `last.safetensors`, or already finished (only its metadata is read).
pub enum Start {
    Fresh,
    Resume(Box<Checkpoint>),
    Done(Box<CheckpointMeta>),
}

/// Settings that never change what a stage trains (how often it logs and checkpoints, when and how it evaluates):
/// a resume may change them. Keys of the stages' identity tables.
pub const FREE_ON_RESUME: [&str; 11] = [
    "pretrain.log_every",
    "pretrain.checkpoint_every",
    "policy.log_every",
    "policy.eval_every",
    "policy.eval_episodes",
    "policy.eval_batch",
    "policy.eval_seed",
    "policy.eval_fresh",
    "policy.success_steps",
    "policy.eval_max_steps",
    "policy.eval_points",
];

/// A stage identity (TOML) without the [`FREE_ON_RESUME`] settings; text that is not TOML stays as it is.
fn results_identity(config: &str) -> Result<toml::Table, String> {
    let mut table: toml::Table = toml::from_str(config).map_err(|_| config.to_string())?;
    for key in FREE_ON_RESUME {
        let (section, leaf) = key.split_once('.').expect("section.key");
        if let Some(toml::Value::Table(t)) = table.get_mut(section) {
            t.remove(leaf);
        }
    }
    Ok(table)
}

/// Decides how a stage in `dir` starts. A checkpoint from another config is refused rather than mixed in.
pub fn start(dir: &Path, kind: &str, config: &str) -> anyhow::Result<Start> {
    // Temporary files of a write that a kill interrupted (the reference policy's are gigabytes).
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().ends_with(".partial") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    let last = dir.join("last.safetensors");
    if !last.exists() {
        return Ok(Start::Fresh);
    }
    let meta = Checkpoint::read_meta(&last)?;
    if meta.kind != kind {
        bail!("{} is a `{}` checkpoint, expected `{kind}`", last.display(), meta.kind);
    }
    if results_identity(&meta.config) != results_identity(config) {
        bail!(
            "{} was written with a different config; resume with the same config, or choose a new `out` (or delete \
             the directory) to start over",
            last.display()
        );
    }
    Ok(if meta.extra.get("done").map(String::as_str) == Some("true") {
        Start::Done(Box::new(meta))
    } else {
        Start::Resume(Box::new(Checkpoint::load(&last)?))
    })
}

/// The logged loss, or NaN when it or the step's gradient norm is not finite (an infinite gradient leaves the
/// loss of that step finite but the updated parameters not).
pub fn finite_loss(values: &[(String, f64)]) -> f64 {
    let get = |name: &str| values.iter().find(|(k, _)| k == name).map(|(_, v)| *v);
    match (get("loss"), get("grad_norm")) {
        (Some(l), Some(g)) if !g.is_finite() => {
            if l.is_finite() {
                g
            } else {
                l
            }
        }
        (Some(l), _) => l,
        (None, _) => f64::NAN,
    }
}

/// The error for a loss that stopped being finite: where, and which checkpoint is the last good one.
pub fn non_finite(dir: &Path, what: &str, loss: f64, step: u64, epoch: u64) -> anyhow::Error {
    let last = dir.join("last.safetensors");
    let good = match Checkpoint::load(&last) {
        Ok(ck) => {
            format!("the last good checkpoint is {} (step {}, epoch {})", last.display(), ck.meta.step, ck.meta.epoch)
        }
        Err(_) => "no checkpoint was written before it".to_string(),
    };
    anyhow::anyhow!(
        "{what}: the loss (or its gradient) became {loss} by step {step} (epoch {epoch}; checked every log_every \
         steps); stopped, {good}"
    )
}

/// Parameters and optimiser state of a checkpoint on the device (the state's pytree shape from a fresh init).
pub fn restore<'py>(
    py: Python<'py>,
    train: &afro_lowering::TrainStep,
    ck: &Checkpoint,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    restore_parts(py, train, &ck.params, &ck.opt_state)
}

/// [`restore`] from parameters and optimiser leaves taken out of a checkpoint.
pub fn restore_parts<'py>(
    py: Python<'py>,
    train: &afro_lowering::TrainStep,
    params: &std::collections::BTreeMap<String, checkpoint::HostTensor>,
    opt_state: &[checkpoint::HostTensor],
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let params = checkpoint::params_to_py(py, params)?.into_any();
    let like = train.init_state(py, &params)?;
    let state = checkpoint::leaves_to_py(&like, opt_state)?;
    Ok((params, state))
}

/// Training throughput between two logs. What is not a training step stays out of it: a stage's first step (its
/// trace and compile) restarts the clock instead of counting, unless it is logged at once, and so does whatever
/// the loop does between steps that the caller marks with [`Throughput::restart`] (an evaluation).
pub struct Throughput {
    since: Instant,
    steps: u64,
    first: bool,
}

impl Default for Throughput {
    fn default() -> Self {
        Throughput { since: Instant::now(), steps: 0, first: true }
    }
}

impl Throughput {
    /// After each step; `logs_now`: this step is logged (then even a first step counts, so the rate exists).
    pub fn step(&mut self, logs_now: bool) {
        if std::mem::take(&mut self.first) && !logs_now {
            self.restart();
        } else {
            self.steps += 1;
        }
    }

    pub fn restart(&mut self) {
        (self.since, self.steps) = (Instant::now(), 0);
    }

    /// Items (samples, pairs) per second since the clock last started; restarts it.
    pub fn take(&mut self, items_per_step: usize) -> f64 {
        let rate = (self.steps * items_per_step as u64) as f64 / self.since.elapsed().as_secs_f64();
        self.restart();
        rate
    }
}

/// Where a stage's checkpoints go and what each one records: the stage's kind, its resume identity, the
/// normaliser, and the wall time so far (the time before a resume included).
pub struct StageCheckpoints<'a> {
    kind: &'static str,
    dir: &'a Path,
    identity: &'a str,
    normalizer: String,
    started: Instant,
    seconds_before: f64,
}

impl<'a> StageCheckpoints<'a> {
    /// `started`: when this run of the stage began; `seconds_before`: the wall time of the runs it resumes.
    pub fn new(
        kind: &'static str,
        dir: &'a Path,
        identity: &'a str,
        normalizer: String,
        (started, seconds_before): (Instant, f64),
    ) -> Self {
        StageCheckpoints { kind, dir, identity, normalizer, started, seconds_before }
    }

    /// The stage's wall time so far.
    pub fn seconds(&self) -> f64 {
        self.seconds_before + self.started.elapsed().as_secs_f64()
    }

    /// Writes `dir/name` at (step, epoch) with `extra` metadata; `opt_state` for a checkpoint to resume from.
    pub fn save(
        &self,
        name: &str,
        (step, epoch): (u64, u64),
        extra: Vec<(&str, String)>,
        params: &Bound<'_, PyAny>,
        opt_state: Option<&Bound<'_, PyAny>>,
    ) -> anyhow::Result<()> {
        let meta = CheckpointMeta {
            kind: self.kind.into(),
            step,
            epoch,
            config: self.identity.to_string(),
            normalizer: self.normalizer.clone(),
            extra: extra.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
        };
        let ck = Checkpoint {
            meta,
            params: checkpoint::params_from_py(params)?,
            opt_state: match opt_state {
                Some(s) => checkpoint::leaves_from_py(s)?,
                None => vec![],
            },
        };
        let path = self.dir.join(name);
        ck.save(&path).with_context(|| format!("writing {}", path.display()))
    }
}

/// What a stage does that the loop does not: its inputs from a host batch, anything around a step (the EMA
/// teacher), extra logged fields, and what follows an epoch (evaluations, checkpoints).
pub trait StageHooks<'py> {
    type Batch;
    /// Where the stage checkpoints: its kind labels the progress bar and the NaN stop, which names the last
    /// good checkpoint in its directory.
    fn checkpoints(&self) -> &StageCheckpoints<'_>;
    /// The train step's inputs from one host batch (copied out: the batch's buffers are reused after).
    fn inputs(&mut self, batch: &Self::Batch) -> PyResult<Bound<'py, PyDict>>;
    /// Before an epoch's first step.
    fn begin_epoch(&mut self, _epoch: u64) -> PyResult<()> {
        Ok(())
    }
    /// The parameters the step starts from.
    fn before_step(&mut self, params: Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        Ok(params)
    }
    /// The parameters the next step starts from, given what this one returned.
    fn after_step(&mut self, params: Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        Ok(params)
    }
    /// Fields of this stage in each logged record, after the step's metrics.
    fn log_fields(&self, _record: &mut Map<String, Value>) {}
    /// After each epoch, with the state the loop holds; the clock of the logged rate restarts after it.
    fn end_epoch(&mut self, end: EpochEnd<'_, 'py>) -> anyhow::Result<()>;
    /// Whether the loop ends after this epoch, before `epochs` (a time limit; the stage saved its state).
    fn stop(&self) -> bool {
        false
    }
}

/// The state at the end of an epoch.
pub struct EpochEnd<'a, 'py> {
    /// Epochs done (this one included).
    pub done: u64,
    pub step: u64,
    pub params: &'a Bound<'py, PyAny>,
    pub opt_state: &'a Bound<'py, PyAny>,
    /// The mean of the epoch's logged losses.
    pub mean_loss: f64,
    /// The last logged loss.
    pub last_loss: f64,
    pub bar: &'a ProgressBar,
}

/// What a stage's loop runs over and how it logs.
pub struct LoopSpec {
    pub seed: u64,
    pub batch: usize,
    pub epochs: u64,
    pub steps_per_epoch: u64,
    pub log_every: u64,
    /// The logged throughput: what is counted ("pairs", "samples") and how many of them a step trains on.
    pub rate_unit: &'static str,
    pub items_per_step: usize,
    pub quiet: bool,
}

/// Where the loop starts from: a fresh init or a restored checkpoint, already on the device.
pub struct LoopStart<'py> {
    pub params: Bound<'py, PyAny>,
    pub opt_state: Bound<'py, PyAny>,
    pub step: u64,
    pub first_epoch: u64,
}

/// Where it ended.
pub struct LoopEnd {
    pub step: u64,
    pub last_loss: f64,
}

/// The training loop both stages share: epochs `first_epoch..epochs` of batches prefetched in the order of
/// (seed, epoch), one jitted step each with the rng of its step, every `log_every` steps and at each epoch's end
/// a record in `log` (the step's scalars, the stage's fields, the throughput) and the NaN stop, then the stage's
/// end of epoch. Everything a step sees is a function of (seed, epoch, step), which is what lets a resumed run
/// end where an uninterrupted one does.
pub fn train_loop<'py, S, H>(
    py: Python<'py>,
    spec: &LoopSpec,
    sampler: &Arc<S>,
    train: &afro_lowering::TrainStep,
    start: LoopStart<'py>,
    log: &mut MetricsLog,
    hooks: &mut H,
) -> anyhow::Result<LoopEnd>
where
    S: Sampler,
    H: StageHooks<'py, Batch = S::Batch>,
{
    let describe = afro_lowering::error::py_error(py);
    let LoopStart { mut params, mut opt_state, mut step, first_epoch } = start;
    let (stage, dir) = (hooks.checkpoints().kind, hooks.checkpoints().dir.to_path_buf());
    let bar = progress(spec.steps_per_epoch * spec.epochs, stage, spec.quiet);
    bar.set_position(step);
    let rngs = StepRng::new(py, spec.seed)?;
    let mut throughput = Throughput::default();
    let mut last_loss = f64::NAN;
    let rate_key = format!("{}_per_s", spec.rate_unit);
    for epoch in first_epoch..spec.epochs {
        hooks.begin_epoch(epoch)?;
        let (mut epoch_loss, mut epoch_logged) = (0.0, 0u32);
        let mut batches = Prefetcher::new(sampler.clone(), spec.batch, spec.seed, epoch)?;
        while let Some(batch) = batches.next_batch()? {
            let inputs = hooks.inputs(&batch)?;
            batches.recycle(batch);
            let rng = rngs.at(step)?;
            params = hooks.before_step(params).map_err(describe)?;
            let (new_params, new_state, metrics) =
                train.step(py, params, opt_state, inputs.as_any(), &rng).map_err(describe)?;
            params = hooks.after_step(new_params).map_err(describe)?;
            opt_state = new_state;
            step += 1;
            bar.inc(1);
            let logs_now = step % spec.log_every == 0 || step % spec.steps_per_epoch == 0;
            throughput.step(logs_now);
            if !logs_now {
                continue;
            }
            let values = scalars(&metrics).map_err(describe)?;
            let loss = finite_loss(&values);
            if !loss.is_finite() {
                bar.abandon();
                return Err(non_finite(&dir, stage, loss, step, epoch));
            }
            let rate = throughput.take(spec.items_per_step);
            let mut record = Map::new();
            record.insert("step".into(), step.into());
            record.insert("epoch".into(), epoch.into());
            for (k, v) in &values {
                record.insert(k.clone(), Value::from(*v));
            }
            hooks.log_fields(&mut record);
            record.insert(rate_key.clone(), rate.into());
            log.write(&record)?;
            bar.set_message(format!("loss {loss:.4} {rate:.0} {}/s", spec.rate_unit));
            epoch_loss += loss;
            epoch_logged += 1;
            last_loss = loss;
        }
        let mean_loss = epoch_loss / epoch_logged.max(1) as f64;
        let end =
            EpochEnd { done: epoch + 1, step, params: &params, opt_state: &opt_state, mean_loss, last_loss, bar: &bar };
        hooks.end_epoch(end)?;
        if hooks.stop() {
            bar.abandon();
            return Ok(LoopEnd { step, last_loss });
        }
        throughput.restart(); // checkpoints and evaluations are not training
    }
    bar.finish();
    Ok(LoopEnd { step, last_loss })
}

#[cfg(test)]
mod tests {
    use super::{start, Start, Throughput};
    use crate::checkpoint::{Checkpoint, CheckpointMeta};
    use std::time::Duration;

    #[test]
    fn a_resume_may_change_logging_and_evaluation_but_not_training() {
        let dir = std::env::temp_dir().join(format!("afro-stage-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let stored = "seed = 1\n[policy]\nepochs = 4\nlog_every = 10\neval_every = 2\neval_episodes = 50\n\
                      [policy.optim]\nlr = 0.0001\n";
        let meta = CheckpointMeta {
            kind: "policy".into(),
            step: 8,
            epoch: 2,
            config: stored.into(),
            normalizer: String::new(),
            extra: Default::default(),
        };
        Checkpoint { meta, params: Default::default(), opt_state: vec![] }.save(&dir.join("last.safetensors")).unwrap();
        let resumes = |config: &str| matches!(start(&dir, "policy", config), Ok(Start::Resume(_)));
        assert!(resumes(stored));
        assert!(resumes(&stored.replace("log_every = 10", "log_every = 1")));
        assert!(resumes(&stored.replace("eval_episodes = 50", "eval_episodes = 20").replace("eval_every = 2", "")));
        for changed in [
            stored.replace("lr = 0.0001", "lr = 0.001"),
            stored.replace("epochs = 4", "epochs = 5"),
            stored.replace("seed = 1", "seed = 2"),
        ] {
            let e = start(&dir, "policy", &changed).err().expect("a changed training setting resumes").to_string();
            assert!(e.contains("different config"), "{e}");
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn the_first_step_and_restarts_stay_out_of_the_rate() {
        let mut t = Throughput::default();
        std::thread::sleep(Duration::from_millis(200)); // the "compile" of the first step
        t.step(false);
        for _ in 0..4 {
            std::thread::sleep(Duration::from_millis(10));
            t.step(false);
        }
        // 4 steps of 8 items in ~40 ms: ~800/s; counting the first step and its 200 ms would give ~167/s.
        let rate = t.take(8);
        assert!(rate > 400.0, "{rate}");
        std::thread::sleep(Duration::from_millis(200)); // an evaluation
        t.restart();
        std::thread::sleep(Duration::from_millis(10));
        t.step(true);
        assert!(t.take(8) > 200.0);
        // A first step that is logged at once counts (one step in the window).
        let mut t = Throughput::default();
        t.step(true);
        assert!(t.take(1) > 0.0);
    }
}

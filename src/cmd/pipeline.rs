//! The pipeline commands over one run config: `afro run` (the whole sweep, then the report), and its stages
//! one at a time: `afro pretrain`, `afro train-policy`, `afro eval`; `afro probe` scores encoders against
//! random inits of the same architecture.

use crate::cmd::with_python;
use afro_training::config::RunConfig;
use afro_training::run::TaskDemos;
use anyhow::Context;
use pyo3::types::PyAnyMethods;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct ConfigArgs {
    /// The run config (TOML); `configs/quickstart.toml` is a small one.
    #[arg(default_value = "configs/quickstart.toml")]
    pub config: PathBuf,
    /// Override a config value, e.g. `-s pretrain.epochs=10 -s tasks='["push"]'`.
    #[arg(short = 's', long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Hide the progress bars.
    #[arg(long)]
    pub quiet: bool,
}

impl ConfigArgs {
    fn load(&self) -> anyhow::Result<RunConfig> {
        RunConfig::load(&self.config, &self.set)
    }
}

#[derive(clap::Args, Debug)]
pub struct StageArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// The task (default: the config's first).
    #[arg(long)]
    pub task: Option<String>,
    /// The method (default: the config's first).
    #[arg(long)]
    pub method: Option<String>,
    /// The seed (default: the config's first).
    #[arg(long)]
    pub seed: Option<u64>,
}

struct Selected {
    cfg: RunConfig,
    task: String,
    method: String,
    seed: u64,
}

impl StageArgs {
    fn select(&self) -> anyhow::Result<Selected> {
        let cfg = self.config.load()?;
        let task = self.task.clone().unwrap_or_else(|| cfg.tasks[0].clone());
        afro_envs::registry::find_simulated(&task)?;
        let method = self.method.clone().unwrap_or_else(|| cfg.methods[0].clone());
        cfg.method_config(&method)?;
        let seed = self.seed.unwrap_or(cfg.seeds[0]);
        Ok(Selected { cfg, task, method, seed })
    }
}

/// Runs `f` with Python, after saying so when JAX found no accelerator (everything still works, slowly).
fn with_backend<T>(f: impl FnOnce(pyo3::Python<'_>) -> anyhow::Result<T>) -> anyhow::Result<T> {
    with_python(|py| {
        let backend: String = py.import("jax")?.call_method0("default_backend")?.extract()?;
        if backend == "cpu" {
            eprintln!(
                "warning: JAX found no accelerator and runs on the CPU: fine for configs/quickstart.toml, slow for \
                 the paper protocol (`afro doctor` shows what was found)"
            );
        }
        f(py)
    })
}

/// Loads the task's demos, which `afro run` or `afro demos` must have written.
fn demos_of(cfg: &RunConfig, task: &str) -> anyhow::Result<TaskDemos> {
    let path = cfg.demos_path(task);
    anyhow::ensure!(
        path.exists(),
        "no demos at {}: run `afro demos --task {task} --out {}` or `afro run` first",
        path.display(),
        path.parent().map(|p| p.display().to_string()).unwrap_or_default()
    );
    TaskDemos::load(task, path, 0.0)
}

pub fn run(a: ConfigArgs) -> anyhow::Result<()> {
    let cfg = a.load()?;
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    afro_data::write_atomic(&cfg.out.join("run.toml"), toml::to_string(&cfg)?.as_bytes())?;
    let dirs = with_backend(|py| afro_training::run::run_all(py, &cfg, a.quiet))?;
    let report_dir = cfg.out.join("report");
    afro_report::cli::run(report_args(&dirs, &report_dir))?;
    println!("report: {}", report_dir.join("report.md").display());
    Ok(())
}

/// The report's own defaults for everything but the inputs and the output directory.
fn report_args(dirs: &[PathBuf], out: &std::path::Path) -> afro_report::cli::Args {
    #[derive(clap::Parser)]
    struct Report {
        #[command(flatten)]
        args: afro_report::cli::Args,
    }
    let mut argv = vec!["report".into()];
    argv.extend(dirs.iter().map(|d| d.clone().into_os_string()));
    argv.extend(["--out".into(), out.as_os_str().to_owned()]);
    <Report as clap::Parser>::parse_from(argv).args
}

#[derive(clap::Args, Debug)]
pub struct PretrainArgs {
    #[command(flatten)]
    pub stage: StageArgs,
    /// Stop at the first epoch end after this many seconds, `last.safetensors` saved there; the process then
    /// exits with code 75 (EX_TEMPFAIL) and the same command resumes it (on another machine too, with the
    /// stage's folder and the demos carried over).
    #[arg(long, value_parser = non_negative_seconds)]
    pub max_seconds: Option<f64>,
}

fn non_negative_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        // (A duration's range: `1e20` would overflow it.)
        Ok(v) if v >= 0.0 && std::time::Duration::try_from_secs_f64(v).is_ok() => Ok(v),
        _ => Err(format!("`{s}` is not a number of seconds (0 or more)")),
    }
}

/// A stage that stopped at its time limit with its state saved: not a failure, but not done (exit code 75).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct StoppedAtLimit(pub String);

pub fn pretrain(a: PretrainArgs) -> anyhow::Result<()> {
    let s = a.stage.select()?;
    let m = s.cfg.method_config(&s.method)?;
    anyhow::ensure!(
        m.pretrain != afro_training::config::Pretraining::None,
        "method `{}` has no pretraining stage",
        s.method
    );
    let data = demos_of(&s.cfg, &s.task)?;
    let limit = a.max_seconds.map(std::time::Duration::from_secs_f64);
    let quiet = a.stage.config.quiet;
    let out =
        with_backend(|py| afro_training::run::ensure_pretrain(py, &s.cfg, &data, m.pretrain, s.seed, quiet, limit))?
            .expect("pretraining method");
    if !out.finished {
        let epochs = s.cfg.pretrain.epochs;
        return Err(StoppedAtLimit(format!(
            "pretraining stopped at its time limit after step {} ({:.0} s in all, of {epochs} epochs): {} resumes \
             with the same command",
            out.steps,
            out.seconds,
            out.checkpoint.display()
        ))
        .into());
    }
    println!("pretrained encoder: {} ({:.0} s)", out.checkpoint.display(), out.seconds);
    Ok(())
}

pub fn train_policy(a: StageArgs) -> anyhow::Result<()> {
    let s = a.select()?;
    let data = demos_of(&s.cfg, &s.task)?;
    with_backend(|py| {
        let dir = afro_training::run::run_one(py, &s.cfg, &data, &s.method, s.seed, a.config.quiet)?;
        println!("policy: {}", dir.display());
        Ok(())
    })
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// A policy checkpoint (RUN_DIR/policy/best.safetensors or last.safetensors).
    pub checkpoint: PathBuf,
    /// The task (default: the one the policy was trained on; another task is allowed, with a warning).
    #[arg(long)]
    pub task: Option<String>,
    /// Episodes (default: the training run's `policy.eval_episodes`).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Environments per batch (default: the run's `policy.eval_batch`).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Seed of the evaluation episodes (default: the run's `policy.eval_seed`, so the same episodes).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Devices to split each batch's environments over (0: all visible; the batch must split evenly).
    #[arg(long)]
    pub devices: Option<usize>,
    /// Act with this DDIM update instead of the checkpoint's (`textbook` or `diffusers_0_11`): sampling only,
    /// so the same parameters compare the two samplers on the same episodes.
    #[arg(long, value_parser = parse_ddim_update)]
    pub ddim_update: Option<afro_models::diffusion::DdimUpdate>,
    /// Act with the optimised parameters that a run with `policy.ema` keeps beside their average in
    /// `last.safetensors` (the average is what it evaluates): the two on the same episodes.
    #[arg(long)]
    pub online: bool,
    /// Also write the result to FILE as one JSON object (checkpoint, task, DDIM update, parameters, seed, episodes,
    /// successes, success_rate, seconds, and per episode its success, the first step it held and, for MetaWorld,
    /// `goal_distance`: the task's distance to its goal at the start, closest and final, in metres), for scripts.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Run the episodes this demo set (an `afro demos` MCAP, such as the run's `demos/TASK.mcap`) started from,
    /// instead of `--episodes` of `--seed`: whether the policy reproduces the demos it was trained on.
    #[arg(long, value_name = "DEMOS", conflicts_with_all = ["episodes", "seed"])]
    pub starts_of: Option<PathBuf>,
}

fn parse_ddim_update(s: &str) -> Result<afro_models::diffusion::DdimUpdate, String> {
    use afro_models::diffusion::DdimUpdate;
    DdimUpdate::ALL.into_iter().find(|u| u.name() == s).ok_or_else(|| {
        let names: Vec<_> = DdimUpdate::ALL.iter().map(|u| u.name()).collect();
        format!("unknown DDIM update `{s}` ({})", names.join(", "))
    })
}

pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    if let Some(t) = &a.task {
        afro_envs::registry::find_simulated(t)?;
    }
    anyhow::ensure!(a.episodes != Some(0) && a.batch != Some(0), "--episodes and --batch must be at least 1");
    anyhow::ensure!(a.checkpoint.exists(), "no checkpoint at {}", a.checkpoint.display());
    // Read before Python starts, so a wrong file fails at once.
    let starts =
        a.starts_of.as_deref().map(afro_training::demos::DemoStarts::read).transpose().context("--starts-of")?;
    with_backend(|py| {
        let t0 = std::time::Instant::now();
        let request = afro_training::policy::EvalRequest {
            task: a.task.clone(),
            episodes: a.episodes,
            batch: a.batch,
            seed: a.seed,
            devices: a.devices,
            ddim_update: a.ddim_update,
            online: a.online,
            starts,
            max_steps: None,
        };
        let e = afro_training::policy::evaluate_checkpoint(py, &a.checkpoint, &request)?;
        let r = &e.result;
        let seconds = t0.elapsed().as_secs_f64();
        println!(
            "{}: {} success {:.1}% ({}/{}) in {seconds:.0} s, acting with DDIM update {} and the {} parameters{}",
            a.checkpoint.display(),
            e.task,
            100.0 * r.success_rate(),
            r.successes(),
            r.episodes(),
            e.ddim_update.name(),
            e.parameters,
            afro_training::policy::failed_summary(r)
        );
        if let Some(path) = &a.json {
            let record = serde_json::json!({
                "checkpoint": a.checkpoint,
                "task": e.task,
                "ddim_update": e.ddim_update.name(),
                "parameters": e.parameters,
                "seed": e.seed,
                "starts_of": a.starts_of,
                "episodes": r.episodes(),
                "successes": r.successes(),
                "success_rate": r.success_rate(),
                "seconds": seconds,
                "success": r.success,
                "first_success": r.first_success,
                "goal_distance": r.goal_distance,
            });
            afro_data::write_atomic(path, format!("{record:#}\n").as_bytes())
                .with_context(|| format!("--json {}", path.display()))?;
        }
        Ok(())
    })
}

#[derive(clap::Args, Debug)]
pub struct ProbeArgs {
    #[command(flatten)]
    pub stage: StageArgs,
    /// Encoders to probe, as LABEL=CHECKPOINT (pretraining or policy checkpoints). Default: the config's AFRO
    /// pretraining checkpoint of the task and seed, and the `dp3` policy's if it exists.
    #[arg(long = "checkpoint", value_name = "LABEL=PATH")]
    pub checkpoints: Vec<String>,
    /// Random inits of the same encoder to compare with (seeds 1000, 1001, ...).
    #[arg(long, default_value_t = 5)]
    pub random_inits: u64,
    /// Frame interval of the state-change probe (default: the config's `pretrain.model.interval`).
    #[arg(long)]
    pub interval: Option<usize>,
    /// Write the scores as JSON here (the table is printed either way).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn probe(a: ProbeArgs) -> anyhow::Result<()> {
    use afro_training::config::Pretraining;
    let s = a.stage.select()?;
    let mut checkpoints: Vec<(String, PathBuf)> = Vec::new();
    for c in &a.checkpoints {
        let (label, path) = c.split_once('=').with_context(|| format!("--checkpoint `{c}`: expected LABEL=PATH"))?;
        checkpoints.push((label.to_string(), PathBuf::from(path)));
    }
    if checkpoints.is_empty() {
        // The selected method's pretraining (AFRO's when the method has none).
        let kind = match s.cfg.method_config(&s.method)?.pretrain {
            Pretraining::None => Pretraining::Afro,
            kind => kind,
        };
        let pretrained = s.cfg.pretrain_dir(&s.task, kind, s.seed).join("last.safetensors");
        checkpoints.push((format!("{} pretrained", kind.name()), pretrained));
        let dp3 = s.cfg.run_dir(&s.task, "dp3", s.seed).join("policy/last.safetensors");
        if dp3.exists() {
            checkpoints.push(("dp3 trained".into(), dp3));
        }
    }
    for (label, path) in &checkpoints {
        anyhow::ensure!(path.exists(), "{label}: no checkpoint at {}", path.display());
    }
    let data = demos_of(&s.cfg, &s.task)?;
    let mut spec = afro_training::probes::spec_of(&s.cfg);
    spec.interval = a.interval.unwrap_or(spec.interval);
    let seeds = afro_training::probes::random_seeds(a.random_inits);
    with_backend(|py| {
        let refs: Vec<(String, &std::path::Path)> = checkpoints.iter().map(|(l, p)| (l.clone(), p.as_path())).collect();
        let report = afro_training::probes::probe(py, s.cfg.encoder(), &data.demos, &refs, &seeds, &spec)?;
        println!("{}", report.markdown());
        if let Some(out) = &a.out {
            report.save(out)?;
            println!("scores: {}", out.display());
        }
        Ok(())
    })
}

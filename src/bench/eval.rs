//! `afro bench eval`: where one batch of a closed-loop evaluation spends its time. The baseline is the same
//! batch's env steps alone (random actions, no clouds), timed in the same process; the clouds the policy sees and
//! the policy's calls are what the evaluation adds to it.

use crate::cmd::{device_kind, with_python};
use afro_training::config::RunConfig;
use afro_training::eval_parts::{checkpoint_evaluation_parts, evaluation_parts, Timed};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The run config whose policy stage is timed (its policy network, action protocol and scene).
    #[arg(default_value = "configs/adroit.toml")]
    pub config: PathBuf,
    /// Override a config value, e.g. `-s policy.action_steps=4`.
    #[arg(short = 's', long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// The task (default: the config's first).
    #[arg(long)]
    pub task: Option<String>,
    /// Episodes run together (default: the config's `policy.eval_batch`).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Env steps per episode (default: the config's `policy.eval_max_steps`, else the task's cap; on a CPU try
    /// 16-40).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seed of the episodes (and of a random init) [default: 0; with --checkpoint its run's evaluation seed].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Act with this trained policy (RUN_DIR/policy/last.safetensors) instead of a random init: its network,
    /// normaliser, action protocol and scene, on its task unless --task names another (the config is not read).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
}

/// The policy a benchmark acts with.
enum Acting<'a> {
    /// A random init of the config's policy network.
    RandomInit(Box<RunConfig>),
    /// A trained policy checkpoint.
    Trained(&'a std::path::Path),
}

fn row(what: &str, t: Timed, base: f64, whole: f64) -> String {
    format!(
        "| {what} | {:.1} | {:.2} | {:.2} | {:.0} % |",
        t.compile_s,
        t.run_s,
        t.run_s / base,
        100.0 * t.run_s / whole
    )
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.batch != Some(0) && a.steps != Some(0), "--batch and --steps must be positive");
    if let Some(t) = &a.task {
        afro_envs::registry::find_simulated(t)?;
    }
    // What acts, read and checked before Python starts.
    let acting = match &a.checkpoint {
        Some(ck) => {
            anyhow::ensure!(ck.exists(), "no checkpoint at {}", ck.display());
            anyhow::ensure!(a.set.is_empty(), "-s changes a config, and with --checkpoint none is read");
            Acting::Trained(ck)
        }
        None => Acting::RandomInit(Box::new(RunConfig::load(&a.config, &a.set)?)),
    };
    with_python(|py| {
        let kind = device_kind(py)?;
        let (task, parts, source) = match &acting {
            Acting::RandomInit(cfg) => {
                let task = a.task.clone().unwrap_or_else(|| cfg.tasks[0].clone());
                let batch = a.batch.unwrap_or(cfg.policy.eval_batch.min(cfg.policy.eval_episodes));
                let parts = evaluation_parts(py, cfg, &task, batch, a.steps, a.seed.unwrap_or(0))?;
                (task, parts, format!("a random-init policy of {}", a.config.display()))
            }
            Acting::Trained(ck) => {
                let (task, parts) = checkpoint_evaluation_parts(py, ck, a.task.clone(), a.batch, a.steps, a.seed)?;
                (task, parts, format!("the policy of {}", ck.display()))
            }
        };
        println!(
            "afro bench eval: {task} on {kind}, {} episodes of {} steps together, {} policy calls and {} cloud \
             renders an episode ({source})",
            parts.batch, parts.steps, parts.calls, parts.renders
        );
        let (base, whole) = (parts.physics.run_s, parts.evaluation.run_s);
        println!("\n| part | compile s | run s | vs physics | of the evaluation |");
        println!("|---|---|---|---|---|");
        println!("{}", row("physics alone (random actions, no clouds)", parts.physics, base, whole));
        println!("{}", row("physics + clouds (random actions)", parts.env_and_render, base, whole));
        println!("{}", row("the evaluation (policy acting)", parts.evaluation, base, whole));
        println!("{}", row("the policy's calls alone", parts.policy, base, whole));
        let per = |s: f64, n: usize| 1e3 * s / n.max(1) as f64;
        println!(
            "\nper episode step {:.2} ms of physics; per render {:.2} ms (clouds less physics); per policy call \
             {:.2} ms (calls alone)",
            per(parts.physics.run_s, parts.steps),
            per((parts.env_and_render.run_s - parts.physics.run_s).max(0.0), parts.renders),
            per(parts.policy.run_s, parts.calls)
        );
        Ok(())
    })
}

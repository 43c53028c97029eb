//! The `afro` command line. One `run(argv)` serves both front ends: the Rust binary (which embeds CPython)
//! and the abi3 wheel (`afro ...` / `python -m afro ...` inside an existing Python).

pub mod bench;
pub mod cmd;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "afro",
    version,
    about = "AFRO toolkit: model specs lowered to JAX, MJX environments, pretraining and policies"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Report the Python environment, packages, JAX backend and devices, MuJoCo and caches (creates the
    /// environment on first use).
    Doctor,
    /// Print the directory of the project's venv (without creating it); for scripts.
    #[command(hide = true)]
    EnvPath,
    /// Check a model file and emit its summary, jaxpr, StableHLO or a serialized jax.export artifact.
    Compile(cmd::compile::Args),
    /// Train a model file's loss on synthetic teacher-student data (the small default job).
    Fit(cmd::fit::Args),
    /// Benchmarks that print ratios against a baseline measured in the same process.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Scripted-expert demonstrations with point clouds from batched MJX rollouts, as an MCAP dataset.
    Demos(cmd::demos::Args),
    /// RL experts for the tasks without a scripted one (Adroit): Brax PPO training and evaluation.
    #[command(subcommand)]
    Expert(cmd::expert::ExpertCommand),
    /// Scripted-expert success per task on the MJX environments next to metaworld's own CPU env (report).
    Fidelity(cmd::fidelity::Args),
    /// Episode dataset files (MCAP): inspect them.
    #[command(subcommand)]
    Data(cmd::data::DataCommand),
    /// Real-world recordings into episode datasets: depth images with camera calibration -> point clouds.
    #[command(subcommand)]
    Ingest(cmd::ingest::IngestCommand),
    /// Datasets from the DP3/AFRO PyTorch stack (zarr) into episode datasets.
    #[command(subcommand)]
    Import(cmd::interop::ImportCommand),
    /// Episode datasets and pretrained encoders out to the DP3/AFRO PyTorch stack.
    #[command(subcommand)]
    Export(cmd::interop::ExportCommand),
    /// The whole chain for every task x method x seed of a config: demos, pretraining, policy with its
    /// evaluations, then the report. Resumes after a kill.
    Run(cmd::pipeline::ConfigArgs),
    /// AFRO pretraining of one task and seed of a config (resumes from its checkpoint).
    Pretrain(cmd::pipeline::PretrainArgs),
    /// Policy training with periodic MJX evaluation for one task, method and seed of a config.
    TrainPolicy(cmd::pipeline::StageArgs),
    /// Evaluate a policy checkpoint on batched MJX episodes.
    Eval(cmd::pipeline::EvalArgs),
    /// Linear probes of encoders (agent_pos, the next action chunk, the state change over k frames) against
    /// random inits of the same architecture, on held-out demo episodes.
    Probe(cmd::pipeline::ProbeArgs),
    /// Tables (markdown, CSV), plots, t-SNE and linear probes from run directories.
    Report(afro_report::cli::Args),
}

/// Parses `argv` (program name first) and runs the command; returns the process exit code.
pub fn run(argv: Vec<String>) -> i32 {
    let cli = match Cli::try_parse_from(&argv) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { 2 } else { 0 };
        }
    };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_env("AFRO_LOG").unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .try_init();
    let result = match cli.command {
        Command::Doctor => cmd::doctor::run(),
        Command::EnvPath => {
            println!("{}", afro_lowering::pyenv::venv_dir().display());
            Ok(())
        }
        Command::Compile(a) => cmd::compile::run(a),
        Command::Fit(a) => cmd::fit::run(a),
        Command::Bench(b) => bench::run(b),
        Command::Demos(a) => cmd::demos::run(a),
        Command::Expert(c) => cmd::expert::run(c),
        Command::Fidelity(a) => cmd::fidelity::run(a),
        Command::Data(d) => cmd::data::run(d),
        Command::Ingest(c) => cmd::ingest::run(c),
        Command::Import(c) => cmd::interop::import(c),
        Command::Export(c) => cmd::interop::export(c),
        Command::Run(a) => cmd::pipeline::run(a),
        Command::Pretrain(a) => cmd::pipeline::pretrain(a),
        Command::TrainPolicy(a) => cmd::pipeline::train_policy(a),
        Command::Eval(a) => cmd::pipeline::eval(a),
        Command::Probe(a) => cmd::pipeline::probe(a),
        Command::Report(a) => afro_report::cli::run(a),
    };
    match result {
        Ok(()) => 0,
        Err(e) if e.is::<cmd::pipeline::StoppedAtLimit>() => {
            eprintln!("{e}");
            75
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            1
        }
    }
}

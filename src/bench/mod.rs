//! `afro bench ...`: each benchmark prints ratios against a baseline timed in the same process.

pub mod envs;
pub mod eval;
pub mod lowering;
pub mod models;
pub mod parallel;

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Lowered specs (3-layer MLP, DiT block) against the same functions written directly in JAX.
    Lowering(lowering::Args),
    /// Batched MJX expert rollouts with point clouds against batch size (baseline: metaworld's CPU env).
    Envs(envs::Args),
    /// Where one batch of a closed-loop evaluation spends its time: physics, the clouds, the policy's calls.
    Eval(eval::Args),
    /// AFRO pretraining step and DP3 policy train step throughput (paper sizes by default).
    Models(models::Args),
    /// Data-parallel train-step samples/s on 1, 2, 4, 8 devices and the scaling efficiency against one.
    Parallel(parallel::Args),
}

pub fn run(b: BenchCommand) -> anyhow::Result<()> {
    match b {
        BenchCommand::Envs(a) => envs::run(a),
        BenchCommand::Eval(a) => eval::run(a),
        BenchCommand::Lowering(a) => lowering::run(a),
        BenchCommand::Models(a) => models::run(a),
        BenchCommand::Parallel(a) => parallel::run(a),
    }
}

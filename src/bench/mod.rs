//! `afro bench ...`: each benchmark prints ratios against a baseline timed in the same process.

pub mod lowering;
pub mod models;

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Lowered specs (3-layer MLP, DiT block) against the same functions written directly in JAX.
    Lowering(lowering::Args),
    /// AFRO pretraining step and DP3 policy train step throughput (paper sizes by default).
    Models(models::Args),
}

pub fn run(b: BenchCommand) -> anyhow::Result<()> {
    match b {
        BenchCommand::Lowering(a) => lowering::run(a),
        BenchCommand::Models(a) => models::run(a),
    }
}

//! `afro bench ...`: each benchmark prints ratios against a baseline timed in the same process.

pub mod lowering;

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Lowered specs (3-layer MLP, DiT block) against the same functions written directly in JAX.
    Lowering(lowering::Args),
}

pub fn run(b: BenchCommand) -> anyhow::Result<()> {
    match b {
        BenchCommand::Lowering(a) => lowering::run(a),
    }
}

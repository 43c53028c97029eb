//! `afro report RUN_DIR... [--out DIR]`.

use crate::report::{load_runs, load_runs_with_unfinished, write, Options};
use crate::tsne::TsneOptions;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run directories, or folders below which every summary.json is a run.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Also the runs cut short before their summary.json: every TASK/METHOD/seedN folder with
    /// policy/eval.jsonl, named from its path and marked unfinished.
    #[arg(long)]
    pub unfinished: bool,
    /// Where report.md, report.csv and plots/ go (default: <first RUN_DIR>/report).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Tables only: no PNG/SVG plots and no t-SNE.
    #[arg(long)]
    pub no_plots: bool,
    /// Ridge penalty of the linear probe (features are standardised).
    #[arg(long, default_value_t = 1.0)]
    pub ridge_lambda: f64,
    /// Every n-th feature sample is held out to test the probe.
    #[arg(long, default_value_t = 5)]
    pub test_every: usize,
    #[arg(long, default_value_t = 30.0)]
    pub perplexity: f32,
    #[arg(long, default_value_t = 1000)]
    pub tsne_epochs: usize,
    /// Feature samples beyond this are thinned evenly before t-SNE (exact t-SNE is quadratic).
    #[arg(long, default_value_t = 2000)]
    pub tsne_max_points: usize,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.ridge_lambda >= 0.0, "--ridge-lambda must be non-negative");
    anyhow::ensure!(args.test_every >= 2, "--test-every must be at least 2 (else nothing is left to train on)");
    let out = args.out.clone().unwrap_or_else(|| {
        let first = &args.runs[0];
        // A summary.json given as the argument stands for its run directory.
        let dir = if first.is_file() { first.parent().unwrap_or(first.as_path()) } else { first.as_path() };
        dir.join("report")
    });
    let runs = if args.unfinished { load_runs_with_unfinished(&args.runs)? } else { load_runs(&args.runs)? };
    let opts = Options {
        ridge_lambda: args.ridge_lambda,
        test_every: args.test_every,
        tsne: TsneOptions {
            perplexity: args.perplexity,
            epochs: args.tsne_epochs,
            max_points: args.tsne_max_points,
            ..TsneOptions::default()
        },
        plots: !args.no_plots,
    };
    let report = write(&runs, &out, &opts)?;
    println!("{}", report.success_markdown);
    println!("{} runs; wrote to {}:", report.table.runs.len(), out.display());
    for f in &report.files {
        println!("  {}", f.strip_prefix(&out).unwrap_or(f).display());
    }
    Ok(())
}

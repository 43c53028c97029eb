//! The clap arguments as `afro report` will parse them, and `run` end to end.

mod common;

use afro_report::cli::{run, Args};
use clap::Parser;
use common::{write_run, RunSpec};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: Args,
}

#[test]
fn parses_and_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    write_run(&runs, &RunSpec { evals: &[0.5, 0.7], ..Default::default() });
    let out = tmp.path().join("report-out");
    let cli = Cli::parse_from(["report", runs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--no-plots"]);
    assert!(cli.args.no_plots && cli.args.ridge_lambda == 1.0 && cli.args.test_every == 5);
    run(cli.args).unwrap();
    let csv = std::fs::read_to_string(out.join("report.csv")).unwrap();
    assert!(csv.contains("dial-turn,Easy,afro,0,0.700000,0.600000,0.600000,2"), "{csv}");

    // Without --out the report goes into the first argument.
    run(Cli::parse_from(["report", runs.to_str().unwrap(), "--no-plots"]).args).unwrap();
    assert!(runs.join("report/report.md").is_file());
    assert!(!runs.join("report/plots").exists(), "--no-plots makes no plots folder");
    assert!(Cli::try_parse_from(["report"]).is_err(), "a run dir is required");
}

//! A whole report: load the runs, compute the tables and probes, write report.md, report.csv and the plots.

use crate::discover::find_runs;
use crate::error::ReportError;
use crate::features::Features;
use crate::markdown::{table as md_table, MISSING};
use crate::plots::{self, curves, file_name, scatter::Scatter};
use crate::probe::{linear_probe, Probe};
use crate::run::Run;
use crate::summary::Difficulty;
use crate::table::Table;
use crate::tsne::{self, TsneOptions};
use anyhow::Context;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq)]
pub struct Options {
    /// Ridge penalty on standardised features.
    pub ridge_lambda: f64,
    /// Every n-th sample is a test sample of the probe.
    pub test_every: usize,
    pub tsne: TsneOptions,
    /// Without plots there is no t-SNE either (it only serves the map and its 1-NN score).
    pub plots: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options { ridge_lambda: 1.0, test_every: 5, tsne: TsneOptions::default(), plots: true }
    }
}

/// What one run's features.safetensors gave.
#[derive(Clone, Debug)]
pub struct FeatureResult {
    pub run: String,
    pub samples: usize,
    pub dim: usize,
    pub state_dim: usize,
    pub tasks: usize,
    /// `Err` says why there is no probe (no state, too few samples, ...).
    pub probe: Result<Probe, String>,
    /// Leave-one-out 1-NN task accuracy in the t-SNE map (two or more tasks only).
    pub tsne_nn_accuracy: Option<f64>,
    pub tsne_points: usize,
    /// The map's PNG, relative to the output folder.
    pub tsne_plot: Option<String>,
}

pub struct Report {
    pub table: Table,
    /// The success tables alone (what the CLI prints).
    pub success_markdown: String,
    pub markdown: String,
    pub csv: String,
    pub features: Vec<FeatureResult>,
    /// Everything written, report.md and report.csv first.
    pub files: Vec<PathBuf>,
}

/// Every run below `paths`, loaded.
pub fn load_runs<P: AsRef<Path>>(paths: &[P]) -> Result<Vec<Run>, ReportError> {
    find_runs(paths, false)?.iter().map(|d| Run::load(d)).collect()
}

/// `load_runs`, and the runs cut short before their `summary.json` (`afro report --unfinished`).
pub fn load_runs_with_unfinished<P: AsRef<Path>>(paths: &[P]) -> Result<Vec<Run>, ReportError> {
    find_runs(paths, true)?.iter().map(|d| Run::load(d)).collect()
}

pub fn write(runs: &[Run], out: &Path, opts: &Options) -> anyhow::Result<Report> {
    let table = Table::from_runs(runs)?;
    // Runs in table order, so every section lists them alike.
    let ordered: Vec<&Run> = table.runs.iter().filter_map(|row| runs.iter().find(|r| r.dir == row.dir)).collect();
    let plot_dir = out.join("plots");
    let made = if opts.plots { &plot_dir } else { out };
    std::fs::create_dir_all(made).with_context(|| format!("creating {}", made.display()))?;
    let mut files = vec![out.join("report.md"), out.join("report.csv")];

    let mut plot_md = String::new();
    if opts.plots {
        let colors = curves::method_colors(&table.methods);
        for task in &table.tasks {
            let mine: Vec<&Run> = ordered.iter().copied().filter(|r| r.summary.task == task.name).collect();
            // Tasks of users' own datasets have no simulator, hence no evaluations to plot.
            if task.difficulty != Difficulty::Dataset {
                let stem = plot_dir.join(format!("success_{}", file_name(&task.name)));
                files.extend(plots::save(&curves::success(&task.name, &mine, &colors), &stem)?);
                plot_md += &format!("![{0} success](plots/success_{1}.png)\n", task.name, file_name(&task.name));
            }
            if let Some(fig) = curves::losses(&task.name, &mine, &colors) {
                let stem = plot_dir.join(format!("loss_{}", file_name(&task.name)));
                files.extend(plots::save(&fig, &stem)?);
                plot_md += &format!("![{0} losses](plots/loss_{1}.png)\n", task.name, file_name(&task.name));
            }
        }
    }

    let mut features = Vec::new();
    for r in &ordered {
        let Some(path) = &r.features else { continue };
        let f = Features::load(path)?;
        let (result, plot) = analyse(r, &f, opts, &plot_dir)?;
        files.extend(plot);
        features.push(result);
    }

    let success_markdown = if table.tasks.iter().any(|t| t.difficulty != Difficulty::Dataset) {
        crate::success::section(&table)
    } else {
        "## Success rate (%)\n\nNo policy was evaluated: these runs pretrain on datasets without a simulator \
         (`stop_after = \"pretrain\"`).\n\n"
            .to_string()
    };
    let mut markdown = format!(
        "# AFRO report\n\n{} runs: {} tasks, {} methods. Files: `report.csv` (one row per run), `plots/`.\n\n",
        table.runs.len(),
        table.tasks.len(),
        table.methods.len()
    );
    markdown += &success_markdown;
    markdown += &crate::success::paper_section();
    markdown += &crate::success::runs_section(&table);
    markdown += &crate::walltime::section(&ordered);
    let outcomes: Vec<(String, Vec<&crate::failures::Outcomes>)> =
        ordered.iter().map(|r| (r.label(), r.evals.iter().filter_map(|e| e.outcomes.as_ref()).collect())).collect();
    markdown += &crate::failures::section(&outcomes);
    if !features.is_empty() {
        markdown += &features_section(&features, opts);
    }
    let probed: Vec<(String, &crate::probes::ProbeReport)> =
        ordered.iter().filter_map(|r| r.probes.as_ref().map(|p| (r.label(), p))).collect();
    if !probed.is_empty() {
        markdown += &crate::probes::section(&probed);
    }
    if !plot_md.is_empty() {
        markdown += &format!("## Plots\n\n{plot_md}");
    }
    let csv = crate::csv::render(&table);
    afro_data::write_atomic(&files[0], markdown.as_bytes())
        .with_context(|| format!("writing {}", files[0].display()))?;
    afro_data::write_atomic(&files[1], csv.as_bytes()).with_context(|| format!("writing {}", files[1].display()))?;
    Ok(Report { table, success_markdown, markdown, csv, features, files })
}

/// Probe and t-SNE of one run's features; the t-SNE files, if any, come back with it.
fn analyse(r: &Run, f: &Features, opts: &Options, plot_dir: &Path) -> anyhow::Result<(FeatureResult, Vec<PathBuf>)> {
    let probe = if f.state_dim == 0 {
        Err("no `state` tensor".to_string())
    } else {
        linear_probe(&f.features, f.dim, &f.state, f.state_dim, opts.ridge_lambda, opts.test_every)
            .map_err(|e| e.to_string())
    };
    let mut ids: Vec<usize> = f.task_id.clone();
    ids.sort();
    ids.dedup();
    let mut result = FeatureResult {
        run: r.label(),
        samples: f.n,
        dim: f.dim,
        state_dim: f.state_dim,
        tasks: ids.len(),
        probe,
        tsne_nn_accuracy: None,
        tsne_points: 0,
        tsne_plot: None,
    };
    let mut files = Vec::new();
    if opts.plots {
        let keep = tsne::subsample(f.n, opts.tsne.max_points);
        let x: Vec<f32> = keep.iter().flat_map(|&i| f.features[i * f.dim..(i + 1) * f.dim].iter().copied()).collect();
        if let Some(y) = tsne::embed(&x, f.dim, &opts.tsne) {
            let class = |i: usize| ids.iter().position(|&t| t == f.task_id[i]).unwrap_or(0);
            let labels: Vec<usize> = keep.iter().map(|&i| class(i)).collect();
            result.tsne_points = y.len();
            result.tsne_nn_accuracy = (ids.len() > 1).then(|| tsne::nn_accuracy(&y, &labels));
            let fig = Scatter {
                title: format!("t-SNE of features: {}", r.label()),
                points: y.iter().zip(&labels).map(|(p, &c)| (p[0] as f64, p[1] as f64, c)).collect(),
                classes: ids.iter().map(|&t| f.task_name(t)).collect(),
            };
            // PNG only: the map's SVG is one element per point, about 90 KB a run, and every filed byte travels
            // with each later GPU call.
            files = vec![plots::save_png(&fig, &plot_dir.join(tsne_stem(r)))?];
            result.tsne_plot = Some(format!("plots/{}.png", tsne_stem(r)));
        }
    }
    Ok((result, files))
}

fn tsne_stem(r: &Run) -> String {
    let s = &r.summary;
    format!("tsne_{}_{}_seed{}", file_name(&s.task), file_name(&s.method), s.seed)
}

fn features_section(results: &[FeatureResult], opts: &Options) -> String {
    let header: Vec<String> = [
        "Run",
        "Samples (train/test)",
        "Feature dim",
        "State dims",
        "Test R² (mean over dims)",
        "t-SNE points",
        "t-SNE 1-NN task accuracy",
        "t-SNE map",
    ]
    .map(String::from)
    .to_vec();
    let rows: Vec<Vec<String>> = results
        .iter()
        .map(|f| {
            let (split, r2) = match &f.probe {
                Ok(p) => {
                    (format!("{}/{}", p.train, p.test), p.mean_r2().map_or(MISSING.to_string(), |m| format!("{m:.3}")))
                }
                Err(why) => (f.samples.to_string(), format!("— ({why})")),
            };
            let nn = f.tsne_nn_accuracy.map_or(MISSING.to_string(), |a| format!("{:.1}%", 100.0 * a));
            let points = if f.tsne_points > 0 { f.tsne_points.to_string() } else { MISSING.to_string() };
            let map = f.tsne_plot.as_ref().map_or(MISSING.to_string(), |p| format!("[png]({p})"));
            vec![f.run.clone(), split, f.dim.to_string(), f.state_dim.to_string(), r2, points, nn, map]
        })
        .collect();
    format!(
        "## Features: linear probe of the state, t-SNE\n\nRidge regression (λ = {}) on standardised features, every \
         {}th sample held out; R² averaged over the state dimensions that vary on the test split. 1-NN accuracy: \
         leave-one-out nearest neighbour's task in the 2-D map (files with two or more tasks).\n\n{}\n",
        opts.ridge_lambda,
        opts.test_every,
        md_table(&header, &rows)
    )
}

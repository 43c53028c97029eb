//! One run directory loaded: its summary, evaluations and logged metrics (layout in README.md).

use crate::error::{ReportError, Result};
use crate::jsonl;
use crate::summary::{self, Summary};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq)]
pub struct Eval {
    pub epoch: f64,
    /// In [0, 1].
    pub success_rate: f64,
    pub episodes: Option<u64>,
    pub seconds: Option<f64>,
    /// Per episode, how it ended (MetaWorld evaluations since 2026-12-23; `crate::failures`).
    pub outcomes: Option<crate::failures::Outcomes>,
}

/// One logged training step: its step and every numeric value on that line.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricRow {
    pub step: f64,
    pub values: BTreeMap<String, f64>,
}

#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub summary: Summary,
    pub evals: Vec<Eval>,
    /// `None` when the file is absent (methods without pretraining).
    pub pretrain: Option<Vec<MetricRow>>,
    pub policy: Option<Vec<MetricRow>>,
    pub features: Option<PathBuf>,
    /// `probes.json`: the run's encoder against random inits (absent in runs made before it existed).
    pub probes: Option<crate::probes::ProbeReport>,
}

impl Run {
    pub fn load(dir: &Path) -> Result<Run> {
        let summary = if crate::discover::is_unfinished_run(dir) {
            summary::unfinished(dir)?
        } else {
            summary::read(&dir.join(crate::discover::SUMMARY))?
        };
        let eval_path = dir.join("policy").join("eval.jsonl");
        let evals = if eval_path.is_file() { read_evals(&eval_path)? } else { Vec::new() };
        let features = Some(dir.join("features.safetensors")).filter(|p| p.is_file());
        let probe_path = dir.join(crate::probes::FILE);
        let probes = if probe_path.is_file() {
            Some(crate::probes::ProbeReport::load(&probe_path).map_err(|msg| ReportError::bad_file(&probe_path, msg))?)
        } else {
            None
        };
        Ok(Run {
            dir: dir.to_path_buf(),
            summary,
            evals,
            pretrain: read_metrics_if_present(&dir.join("pretrain").join("metrics.jsonl"))?,
            policy: read_metrics_if_present(&dir.join("policy").join("metrics.jsonl"))?,
            features,
            probes,
        })
    }

    /// "task/method/seedN", the name used in tables and plot file names.
    pub fn label(&self) -> String {
        format!("{}/{}/seed{}", self.summary.task, self.summary.method, self.summary.seed)
    }

    pub fn success_rates(&self) -> Vec<f64> {
        self.evals.iter().map(|e| e.success_rate).collect()
    }
}

pub fn read_evals(path: &Path) -> Result<Vec<Eval>> {
    let mut evals = Vec::new();
    for line in jsonl::read(path)? {
        let bad = |msg: &str| ReportError::BadLine { path: path.to_path_buf(), line: line.number, msg: msg.into() };
        let epoch = line.number_field(path, "epoch")?.ok_or_else(|| bad("missing `epoch`"))?;
        let episodes = line.number_field(path, "episodes")?;
        let rate = match (line.number_field(path, "success_rate")?, line.number_field(path, "successes")?, episodes) {
            (Some(r), _, _) => r,
            (None, Some(s), Some(n)) if n > 0.0 => s / n,
            _ => return Err(bad("needs `success_rate` (or `successes` and `episodes`)")),
        };
        if !(0.0..=1.0).contains(&rate) {
            return Err(bad(&format!("`success_rate` {rate} is outside [0, 1]")));
        }
        let seconds = line.number_field(path, "seconds")?;
        let outcomes = crate::failures::parse(path, &line)?;
        evals.push(Eval { epoch, success_rate: rate, episodes: episodes.map(|n| n as u64), seconds, outcomes });
    }
    evals.sort_by(|a, b| a.epoch.total_cmp(&b.epoch));
    Ok(evals)
}

/// The log at `path`, or its filed gzip copy (`metrics.jsonl.gz`); `None` when neither exists.
fn read_metrics_if_present(path: &Path) -> Result<Option<Vec<MetricRow>>> {
    let Some(path) = jsonl::find(path) else {
        return Ok(None);
    };
    let rows = jsonl::read(&path)?
        .iter()
        .enumerate()
        .map(|(i, line)| {
            let values: BTreeMap<String, f64> = line.numeric_fields().map(|(k, v)| (k.to_string(), v)).collect();
            // Without a `step`, the line's position is the best x there is.
            let step = values.get("step").copied().unwrap_or(i as f64);
            MetricRow { step, values }
        })
        .collect();
    Ok(Some(rows))
}

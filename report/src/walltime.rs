//! Stage wall times from each summary.json, one row per run.

use crate::markdown::{duration, table, MISSING};
use crate::run::Run;
use crate::summary::stage_order;

pub fn section(runs: &[&Run]) -> String {
    let mut stages: Vec<&str> = runs.iter().flat_map(|r| r.summary.stages.iter().map(|(n, _)| n.as_str())).collect();
    stages.sort_by_key(|s| stage_order(s));
    stages.dedup();
    let mut header: Vec<String> = ["Task", "Method", "Seed"].map(String::from).to_vec();
    header.extend(stages.iter().map(|s| s.to_string()));
    header.push("Total".into());
    let mut sums = vec![0.0; stages.len()];
    let mut rows = Vec::new();
    for r in runs {
        let s = &r.summary;
        let mut row = vec![s.task.clone(), s.method.clone(), s.seed.to_string()];
        for (i, stage) in stages.iter().enumerate() {
            match s.stages.iter().find(|(n, _)| n == stage) {
                Some((_, secs)) => {
                    sums[i] += secs;
                    row.push(duration(*secs));
                }
                None => row.push(MISSING.into()),
            }
        }
        let total = s.stages.iter().fold(0.0, |acc, (_, t)| acc + t);
        row.push(if s.stages.is_empty() { MISSING.into() } else { duration(total) });
        rows.push(row);
    }
    let mut total = vec!["**all runs**".to_string(), String::new(), String::new()];
    total.extend(sums.iter().map(|s| duration(*s)));
    total.push(duration(sums.iter().fold(0.0, |a, b| a + b)));
    rows.push(total);
    format!("## Stage wall time\n\n{}\n", table(&header, &rows))
}

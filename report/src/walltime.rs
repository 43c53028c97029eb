//! Stage wall times from each summary.json, one row per run, and a last row with what the runs took together.

use crate::markdown::{duration, table, MISSING};
use crate::run::Run;
use crate::summary::{stage_order, Summary};
use std::collections::HashSet;

/// What a stage's work is shared by: a task's demos serve all its runs, and a pretraining every method of the
/// same seed with that kind of pretraining; every other stage is the run's own. The total counts each shared
/// piece once.
fn shared_key(stage: &str, s: &Summary) -> (String, String, Option<u64>, Option<String>) {
    match stage {
        "demos" => (stage.into(), s.task.clone(), None, None),
        "pretrain" => (stage.into(), s.task.clone(), Some(s.seed), s.pretraining.clone()),
        _ => (stage.into(), s.task.clone(), Some(s.seed), Some(s.method.clone())),
    }
}

pub fn section(runs: &[&Run]) -> String {
    let mut stages: Vec<&str> = runs.iter().flat_map(|r| r.summary.stages.iter().map(|(n, _)| n.as_str())).collect();
    stages.sort_by_key(|s| stage_order(s));
    stages.dedup();
    let mut header: Vec<String> = ["Task", "Method", "Seed"].map(String::from).to_vec();
    header.extend(stages.iter().map(|s| s.to_string()));
    header.push("Total".into());
    let mut sums = vec![0.0; stages.len()];
    let mut counted = HashSet::new();
    let mut rows = Vec::new();
    for r in runs {
        let s = &r.summary;
        let mut row = vec![s.task.clone(), s.method.clone(), s.seed.to_string()];
        for (i, stage) in stages.iter().enumerate() {
            match s.stages.iter().find(|(n, _)| n == stage) {
                Some((_, secs)) => {
                    if counted.insert(shared_key(stage, s)) {
                        sums[i] += secs;
                    }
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
    format!(
        "## Stage wall time\n\nA run's row includes the demos and pretraining it shares with the task's other runs; the last \
         row counts each of those once.\n\n{}\n",
        table(&header, &rows)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::summary::Difficulty;

    fn run(task: &str, method: &str, seed: u64, stages: &[(&str, f64)]) -> Run {
        let pretraining = stages.iter().any(|(n, _)| *n == "pretrain").then(|| method.replace("-finetune", ""));
        Run {
            dir: format!("{task}/{method}/seed{seed}").into(),
            summary: Summary {
                task: task.into(),
                difficulty: Difficulty::Easy,
                method: method.into(),
                seed,
                pretraining,
                stages: stages.iter().map(|(n, t)| (n.to_string(), *t)).collect(),
                finished: true,
            },
            evals: vec![],
            pretrain: None,
            policy: None,
            features: None,
            probes: None,
        }
    }

    #[test]
    fn the_total_counts_shared_demos_and_pretraining_once() {
        let runs = [
            run("a", "afro", 0, &[("demos", 90.0), ("pretrain", 40.0), ("policy", 200.0)]),
            run("a", "afro-finetune", 0, &[("demos", 90.0), ("pretrain", 40.0), ("policy", 100.0)]),
            run("a", "dp3", 0, &[("demos", 90.0), ("policy", 250.0)]),
            run("a", "afro", 1, &[("demos", 90.0), ("pretrain", 30.0), ("policy", 210.0)]),
            run("b", "dp3", 0, &[("demos", 60.0), ("policy", 300.0)]),
            run("b", "dynamo3d", 0, &[("demos", 60.0), ("pretrain", 50.0), ("policy", 100.0)]),
            run("b", "afro", 0, &[("demos", 60.0), ("pretrain", 20.0), ("policy", 100.0)]),
        ];
        let text = section(&runs.iter().collect::<Vec<_>>());
        let last = text.lines().rev().find(|l| l.starts_with("| **all runs**")).unwrap();
        // demos 90 + 60 = 2m 30s; pretrain 40 + 30 (afro on a) + 50 (dynamo3d on b) + 20 (afro on b) = 140 s;
        // policy 200 + 100 + 250 + 210 + 300 + 100 + 100 = 1260 s; sum 1550 s.
        assert_eq!(last, "| **all runs** |  |  | 2m 30s | 2m 20s | 21m 00s | 25m 50s |", "{text}");
        // Each run's own row still shows what it waited for.
        assert!(text.contains("| a | dp3 | 0 | 1m 30s | — | 4m 10s | 5m 40s |"), "{text}");
    }
}

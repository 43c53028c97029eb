//! End to end: hand-written run dirs → tables (numbers computed by hand below), CSV, wall times, plots.

mod common;

use afro_report::{load_runs, load_runs_with_unfinished, write, Metric, Options};
use common::{assert_plot, scratch, write_run, RunSpec};
use std::path::Path;

/// dial-turn (Easy): afro seeds 0 and 1, dp3 seed 0; push (Hard): afro seed 0 (2 evaluations); door (Adroit): dp3.
fn fixture(root: &Path) {
    let losses: Vec<f64> = (0..40).map(|i| 2.0 / (1.0 + i as f64)).collect();
    write_run(
        root,
        &RunSpec {
            evals: &[0.2, 0.6, 0.9, 0.8, 0.5, 0.7],
            stages: r#"{"demos": 12.5, "pretrain": 301.2, "policy": 88.0}"#,
            pretrain_losses: Some(&losses),
            policy_losses: Some(&losses),
            ..Default::default()
        },
    );
    write_run(root, &RunSpec { seed: 1, evals: &[0.4, 1.0, 0.6], policy_losses: Some(&losses), ..Default::default() });
    write_run(root, &RunSpec { method: "dp3", evals: &[0.5, 0.3, 0.7, 0.6, 0.2], ..Default::default() });
    write_run(root, &RunSpec { task: "push", difficulty: "Hard", evals: &[0.1, 0.3], ..Default::default() });
    write_run(
        root,
        &RunSpec { task: "door", difficulty: "adroit", method: "dp3", evals: &[0.8], ..Default::default() },
    );
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

#[test]
fn numbers_per_run_and_per_cell() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let runs = load_runs(&[tmp.path()]).unwrap();
    assert_eq!(runs.len(), 5);
    let opts = Options { plots: false, ..Default::default() };
    let report = write(&runs, &tmp.path().join("out"), &opts).unwrap();
    let t = &report.table;
    assert_eq!(t.tasks.iter().map(|t| t.name.as_str()).collect::<Vec<_>>(), ["dial-turn", "push", "door"]);
    assert_eq!(t.methods, ["afro", "dp3"]);

    // afro seed 0: sorted 0.9 0.8 0.7 0.6 0.5 0.2 → best 0.9, top3 0.8, top5 0.7.
    let s0 = t.runs.iter().find(|r| r.method == "afro" && r.task == "dial-turn" && r.seed == 0).unwrap();
    let s0 = s0.scores.unwrap();
    assert!(close(s0.best, 0.9) && close(s0.top3, 0.8) && close(s0.top5, 0.7) && s0.evaluations == 6);
    // afro seed 1: 1.0 0.6 0.4 → best 1.0, top3 = top5 = 2/3 (top5 short).
    let c = t.cell("afro", "dial-turn", Metric::Best).unwrap();
    assert!(close(c.mean, 0.95) && close(c.std.unwrap(), 0.05 * 2f64.sqrt()) && c.seeds == 2 && !c.short);
    let c = t.cell("afro", "dial-turn", Metric::Top3).unwrap();
    assert!(close(c.mean, (0.8 + 2.0 / 3.0) / 2.0) && !c.short);
    let c = t.cell("afro", "dial-turn", Metric::Top5).unwrap();
    assert!(close(c.mean, (0.7 + 2.0 / 3.0) / 2.0) && c.short);
    // dp3 dial-turn: 0.7 0.6 0.5 0.3 0.2 → top3 0.6, top5 0.46.
    let c = t.cell("dp3", "dial-turn", Metric::Top5).unwrap();
    assert!(close(c.mean, 0.46) && c.std.is_none() && !c.short);
    assert!(t.cell("afro", "door", Metric::Best).is_none());

    let md = &report.markdown;
    let expect = [
        "| Method | dial-turn | push | door | Easy (1) | Hard (1) | Adroit (1) | MetaWorld (2) | All (3) |",
        "| *difficulty* | *Easy* | *Hard* | *Adroit* | *mean* | *mean* | *mean* | *mean* | *mean* |",
        // best
        "| afro | 95.0 ± 7.1 | 30.0 | — | 95.0 | 30.0 | — | 62.5 | 62.5† |",
        "| dp3 | 70.0 | — | 80.0 | 70.0 | — | 80.0 | 70.0† | 75.0† |",
        // top 3: (0.8 + 2/3)/2 = 73.3, std |0.8 − 2/3|/√2 = 9.4; push (0.1 + 0.3)/2 = 20.0 from 2 evaluations
        "| afro | 73.3 ± 9.4 | 20.0* | — | 73.3 | 20.0 | — | 46.7 | 46.7† |",
        "| dp3 | 60.0 | — | 80.0* | 60.0 | — | 80.0 | 60.0† | 70.0† |",
        // top 5: (0.7 + 2/3)/2 = 68.3, std 2.4, seed 1 short; dp3 0.46
        "| afro | 68.3 ± 2.4* | 20.0* | — | 68.3 | 20.0 | — | 44.2 | 44.2† |",
        "| dp3 | 46.0 | — | 80.0* | 46.0 | — | 80.0 | 46.0† | 63.0† |",
        // runs list and stage wall time: 12.5 + 301.2 + 88.0 = 401.7 s
        "| dial-turn | afro | 0 | 6 | 90.0 | 80.0 | 70.0 |",
        "| dial-turn | afro | 0 | 12.5s | 5m 01s | 1m 28s | 6m 42s |",
        "| dial-turn | afro | 1 | — | — | — | — |",
    ];
    for line in expect {
        assert!(md.contains(line), "missing `{line}` in\n{md}");
    }
    let sections: Vec<&str> = md.lines().filter(|l| l.starts_with("### ")).collect();
    assert_eq!(
        sections,
        ["### Best evaluation", "### Mean of the best 3 evaluations", "### Mean of the best 5 evaluations"]
    );

    let csv: Vec<&str> = report.csv.lines().collect();
    assert_eq!(
        csv,
        [
            "task,difficulty,method,seed,best,top3,top5,evaluations",
            "dial-turn,Easy,afro,0,0.900000,0.800000,0.700000,6",
            "dial-turn,Easy,afro,1,1.000000,0.666667,0.666667,3",
            "dial-turn,Easy,dp3,0,0.700000,0.600000,0.460000,5",
            "push,Hard,afro,0,0.300000,0.200000,0.200000,2",
            "door,Adroit,dp3,0,0.800000,0.800000,0.800000,1",
        ]
    );
    let on_disk = std::fs::read_to_string(tmp.path().join("out/report.csv")).unwrap();
    assert_eq!(on_disk, report.csv);
    assert_eq!(std::fs::read_to_string(tmp.path().join("out/report.md")).unwrap(), report.markdown);
}

#[test]
fn plots_are_written() {
    let (_guard, root) = scratch("plots");
    fixture(&root);
    let runs = load_runs(&[root.join("dial-turn"), root.join("push")]).unwrap();
    let out = root.join("out");
    let report = write(&runs, &out, &Options::default()).unwrap();
    for name in ["success_dial-turn", "success_push", "loss_dial-turn"] {
        for ext in ["png", "svg"] {
            let p = out.join("plots").join(format!("{name}.{ext}"));
            assert_plot(&p);
            assert!(report.files.contains(&p), "{} not listed", p.display());
        }
    }
    // push has no metrics files, so no loss plot.
    assert!(!out.join("plots/loss_push.png").exists());
    assert!(report.markdown.contains("![dial-turn success](plots/success_dial-turn.png)"));
}

#[test]
fn a_run_without_evaluations_shows_dashes() {
    let tmp = tempfile::tempdir().unwrap();
    write_run(tmp.path(), &RunSpec { method: "pointmae", ..Default::default() });
    let runs = load_runs(&[tmp.path()]).unwrap();
    let report = write(&runs, &tmp.path().join("out"), &Options { plots: false, ..Default::default() }).unwrap();
    assert!(report.markdown.contains("| pointmae | — | — | — |"), "{}", report.markdown);
    assert!(report.csv.ends_with("dial-turn,Easy,pointmae,0,,,,0\n"));
}

/// A run cut short before it wrote `summary.json` (a GPU machine taken back) is reported from its path and the
/// evaluations it finished, marked as unfinished; a finished run beside it is reported as before.
#[test]
fn a_run_cut_short_is_reported_from_its_evaluations_and_marked() {
    let tmp = tempfile::tempdir().unwrap();
    write_run(
        tmp.path(),
        &RunSpec { task: "sweep", difficulty: "Medium", method: "dp3", evals: &[0.1, 0.12], ..Default::default() },
    );
    let cut = write_run(
        tmp.path(),
        &RunSpec {
            task: "sweep",
            difficulty: "Medium",
            method: "random-frozen",
            seed: 1,
            evals: &[0.18, 0.1, 0.42, 0.7],
            ..Default::default()
        },
    );
    std::fs::remove_file(cut.join("summary.json")).unwrap();
    // A folder of demos beside them is no run (no seedN folder with evaluations).
    std::fs::create_dir_all(tmp.path().join("demos")).unwrap();
    // Left out unless asked for: a results folder may keep a cut attempt beside its rerun.
    assert_eq!(load_runs(&[tmp.path()]).unwrap().len(), 1);
    let runs = load_runs_with_unfinished(&[tmp.path()]).unwrap();
    assert_eq!(runs.len(), 2);
    let s = &runs.iter().find(|r| r.summary.method == "random-frozen").unwrap().summary;
    assert_eq!((s.task.as_str(), s.seed, s.finished), ("sweep", 1, false));
    let report = write(&runs, &tmp.path().join("out"), &Options { plots: false, ..Default::default() }).unwrap();
    let md = &report.markdown;
    // Best 70; top-3 (70 + 42 + 18) / 3 = 43.3; top-5 over the four there are, (70 + 42 + 18 + 10) / 4 = 35.0.
    assert!(md.contains("| sweep | random-frozen | 1 | 4 (unfinished) | 70.0 | 43.3 | 35.0 |"), "{md}");
    assert!(md.contains("| sweep | dp3 | 0 | 2 | 12.0 | 11.0 | 11.0 |"), "{md}");
    assert!(md.contains("| random-frozen | 70.0‡ |"), "{md}");
    assert!(md.contains("| dp3 | 12.0 |"), "{md}");
    assert!(report.csv.contains("sweep,Medium,random-frozen,1,0.700000,0.433333,0.350000,4\n"), "{}", report.csv);
}

/// Filed results keep their training logs gzipped (`metrics.jsonl.gz`, scripts/gpu-results.sh): a run loads the
/// same curves from them as from the plain logs a run writes.
#[test]
fn gzipped_training_logs_load_as_the_plain_ones() {
    use std::io::Write;
    let tmp = tempfile::tempdir().unwrap();
    let losses: Vec<f64> = (0..30).map(|i| 1.0 / (1.0 + i as f64)).collect();
    let dir = write_run(
        tmp.path(),
        &RunSpec { pretrain_losses: Some(&losses), policy_losses: Some(&losses[..7]), ..Default::default() },
    );
    let plain = load_runs(&[tmp.path()]).unwrap().remove(0);
    for log in ["pretrain/metrics.jsonl", "policy/metrics.jsonl"] {
        let path = dir.join(log);
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        gz.write_all(&std::fs::read(&path).unwrap()).unwrap();
        std::fs::write(path.with_extension("jsonl.gz"), gz.finish().unwrap()).unwrap();
        std::fs::remove_file(&path).unwrap();
    }
    let filed = load_runs(&[tmp.path()]).unwrap().remove(0);
    let pretrain = filed.pretrain.as_ref().expect("the gzipped pretraining log is read");
    assert_eq!(pretrain.len(), 30);
    assert_eq!(pretrain[29].values["loss"], 1.0 / 30.0);
    assert_eq!(filed.pretrain, plain.pretrain);
    assert_eq!(filed.policy.as_ref().map(Vec::len), Some(7));
    assert_eq!(filed.policy, plain.policy);
}

/// eval.jsonl lines with per-episode outcomes give report.md the section on how the failed episodes ended, with
/// the split and medians of those episodes; a report of runs without them has no such section.
#[test]
fn failed_episodes_are_told_apart_in_the_report() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = write_run(tmp.path(), &RunSpec { evals: &[0.5], ..Default::default() });
    // Four episodes: a success, a failure that never reached the object (hand 0.3 m away), one that reached it
    // and did not move it (0.40 -> 0.395), one that moved it 0.25 m and missed.
    let line = r#"{"epoch": 10, "success_rate": 0.25, "episodes": 4, "episode_success": [true, false, false, false], "goal_distance": {"start": [0.5, 0.45, 0.4, 0.6], "closest": [0.01, 0.45, 0.395, 0.35], "final": [0.01, 0.45, 0.4, 0.36], "hand_closest": [0.0, 0.3, 0.02, 0.01], "hand_at_closest": [[0.0, 0.65, 0.05], [0.1, 0.65, 0.05], [0.2, 0.65, 0.05], [0.3, 0.65, 0.05]], "object_start": [[0.0, 0.6, 0.02], [0.1, 0.7, 0.02], [0.2, 0.6, 0.02], [0.3, 0.7, 0.02]]}}"#;
    std::fs::write(dir.join("policy/eval.jsonl"), format!("{line}\n")).unwrap();
    let runs = load_runs(&[tmp.path()]).unwrap();
    let md = write(&runs, &tmp.path().join("out"), &Options { plots: false, ..Default::default() }).unwrap().markdown;
    assert!(md.contains("## How the failed episodes ended"), "{md}");
    // 3 failures, a third of each kind; medians over the failed: hand 0.02, closest 0.395, start 0.45. The
    // gripper's x follows the object's start (slope 1), its y stays at 0.65 whatever the start (slope 0).
    let row = md.lines().find(|l| l.contains("3 of 4")).unwrap_or_else(|| panic!("{md}"));
    let cells: Vec<&str> = row.split('|').map(str::trim).filter(|c| !c.is_empty()).collect();
    assert_eq!(cells[2..], ["33.3", "33.3", "33.3", "0.020", "0.395", "0.450", "1.00 / 0.00"], "{row}");

    let plain = tempfile::tempdir().unwrap();
    write_run(plain.path(), &RunSpec { evals: &[0.5], ..Default::default() });
    let runs = load_runs(&[plain.path()]).unwrap();
    let md = write(&runs, &plain.path().join("out"), &Options { plots: false, ..Default::default() }).unwrap().markdown;
    assert!(!md.contains("How the failed episodes ended"), "{md}");
}

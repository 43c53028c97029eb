//! features.safetensors in a run: the probe's R² and the t-SNE map reach report.md and plots/.

mod common;

use afro_report::{load_runs, tsne::TsneOptions, write, Features, Options};
use common::{assert_plot, scratch, write_run, Normal, RunSpec};

/// Two tasks as two feature clusters; the 2-d state is an exact linear function of the features.
fn features(n_per_task: usize) -> Features {
    let (dim, state_dim) = (6, 2);
    let mut g = Normal::new(11);
    let (mut feats, mut state, mut task_id) = (Vec::new(), Vec::new(), Vec::new());
    for task in 0..2 {
        for _ in 0..n_per_task {
            let f: Vec<f32> = (0..dim).map(|_| (g.sample() + 6.0 * task as f64) as f32).collect();
            state.extend([f[0] + 2.0 * f[1], f[2] - f[3] + 0.5]);
            feats.extend(f);
            task_id.push(task);
        }
    }
    Features {
        n: 2 * n_per_task,
        dim,
        features: feats,
        state_dim,
        state,
        task_id,
        tasks: vec!["dial-turn".into(), "push".into()],
    }
}

#[test]
fn probe_and_tsne_of_a_runs_features() {
    let (_guard, root) = scratch("features");
    let dir = write_run(&root, &RunSpec { evals: &[0.5], ..Default::default() });
    let f = features(40);
    f.save(&dir.join("features.safetensors")).unwrap();
    assert_eq!(Features::load(&dir.join("features.safetensors")).unwrap(), f);

    let runs = load_runs(&[&root]).unwrap();
    let out = root.join("out");
    let opts = Options {
        ridge_lambda: 1e-6,
        tsne: TsneOptions { perplexity: 10.0, epochs: 250, ..Default::default() },
        ..Default::default()
    };
    let report = write(&runs, &out, &opts).unwrap();
    let r = &report.features[0];
    assert_eq!((r.samples, r.dim, r.state_dim, r.tasks, r.tsne_points), (80, 6, 2, 2, 80));
    let probe = r.probe.as_ref().unwrap();
    assert_eq!((probe.train, probe.test), (64, 16));
    assert!(probe.mean_r2().unwrap() > 0.999);
    assert!(r.tsne_nn_accuracy.unwrap() > 0.95);
    assert!(
        report.markdown.contains("| dial-turn/afro/seed0 | 64/16 | 6 | 2 | 1.000 | 80 | 100.0% | [png](plots/tsne_dial-turn_afro_seed0.png) |"),
        "{}",
        report.markdown
    );
    assert_plot(&out.join("plots/tsne_dial-turn_afro_seed0.png"));
    // The map as PNG only: its SVG would be one element per point.
    assert!(!out.join("plots/tsne_dial-turn_afro_seed0.svg").exists());
    assert!(report.files.iter().all(|f| !f.to_string_lossy().ends_with("tsne_dial-turn_afro_seed0.svg")));
}

#[test]
fn features_without_state_have_no_probe() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = write_run(tmp.path(), &RunSpec::default());
    let f = Features { state_dim: 0, state: Vec::new(), ..features(8) };
    f.save(&dir.join("features.safetensors")).unwrap();
    let runs = load_runs(&[tmp.path()]).unwrap();
    let report = write(&runs, &tmp.path().join("out"), &Options { plots: false, ..Default::default() }).unwrap();
    assert!(
        report.markdown.contains("| dial-turn/afro/seed0 | 16 | 6 | 0 | — (no `state` tensor) | — | — | — |"),
        "{}",
        report.markdown
    );
}

#[test]
fn a_bad_features_file_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = write_run(tmp.path(), &RunSpec::default());
    std::fs::write(dir.join("features.safetensors"), b"not safetensors").unwrap();
    let runs = load_runs(&[tmp.path()]).unwrap();
    let e = write(&runs, &tmp.path().join("out"), &Options::default()).err().unwrap().to_string();
    assert!(e.contains("features.safetensors: not a safetensors file"), "{e}");
}

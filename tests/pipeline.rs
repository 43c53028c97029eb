//! The pipeline commands end to end on CPU with synthetic demos: `afro pretrain` killed with SIGKILL and
//! resumed ends where an uninterrupted run ends, a diverging loss stops with the step and the last good
//! checkpoint, and bad configs or inputs give one clear error.

mod common;

use afro_training::checkpoint::Checkpoint;
use common::{afro, text};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

const POINTS: usize = 32;

fn scratch(name: &str) -> PathBuf {
    common::scratch("pipeline", name)
}

/// Demos of boxes sliding along x: point j of frame t of episode e sits at a fixed offset plus (0.02 t, 0.01 e, 0).
fn write_demos(path: &Path, episodes: usize, frames: usize) {
    write_task_demos(path, "dial-turn", 9, 4, episodes, frames)
}

/// The same motion for any task's agent_pos and action sizes.
fn write_task_demos(path: &Path, task: &str, pos_dim: usize, action_dim: usize, episodes: usize, frames: usize) {
    common::write_sliding_boxes(path, task, (pos_dim, action_dim), episodes, frames, POINTS)
}

/// A config with small networks; `extra` is appended (TOML).
fn write_config(dir: &Path, epochs: u64, extra: &str) -> PathBuf {
    write_task_config(dir, "dial-turn", 9, 4, epochs, extra)
}

/// The same config and demos for another task, with that task's agent_pos and action sizes.
fn write_task_config(dir: &Path, task: &str, pos_dim: usize, action_dim: usize, epochs: u64, extra: &str) -> PathBuf {
    let cfg = format!(
        "out = \"{}\"\ntasks = [\"{task}\"]\nmethods = [\"afro\"]\nseeds = [3]\n\
         [demos]\nepisodes = 3\npoints = {POINTS}\n[pretrain]\nepochs = {epochs}\nbatch = 4\nwindow = 5\nlog_every = 1\ncheckpoint_every = 1\n\
         [pretrain.model]\ninterval = 2\n[pretrain.model.fdm]\nhidden = 32\ndepth = 1\nheads = 2\n{extra}",
        dir.join("out").display()
    );
    let path = dir.join("run.toml");
    std::fs::write(&path, cfg).unwrap();
    write_task_demos(&dir.join(format!("out/demos/{task}.mcap")), task, pos_dim, action_dim, 3, 20);
    path
}

fn last_checkpoint(dir: &Path) -> PathBuf {
    pretrain_checkpoint(dir, "afro")
}

fn pretrain_checkpoint(dir: &Path, kind: &str) -> PathBuf {
    dir.join(format!("out/dial-turn/pretrain-{kind}/seed3/last.safetensors"))
}

fn losses(dir: &Path, kind: &str) -> Vec<(u64, f64)> {
    let path = dir.join(format!("out/dial-turn/pretrain-{kind}/seed3/metrics.jsonl"));
    afro_training::metrics::read(&path)
        .unwrap()
        .iter()
        .map(|r| (r["step"].as_u64().unwrap(), r["loss"].as_f64().unwrap()))
        .collect()
}

/// Small static baselines for the 32-point test clouds (8 patches of 8 points).
const STATIC_BASELINES: &str = "[pretrain.point_mae]\ngroups = 8\npatch_size = 8\npos_hidden = 8\n\
     [pretrain.point_mae.decoder]\nhidden = 16\ndepth = 1\nheads = 2\n\
     [pretrain.pointdif]\ngroups = 8\npatch_size = 8\ncondition_hidden = [8]\ncondition = 8\nwidths = [8]\n\
     timesteps = 100\n";

/// Starts `afro ARGS`, kills it with SIGKILL once `checkpoint` holds an epoch in 1..epochs (a little after, so
/// the next epoch has begun), and returns that epoch.
fn kill_after_checkpoint(args: &[&str], checkpoint: &Path, epochs: u64) -> u64 {
    let mut child = afro().args(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    let (mut killed_at, mut ended_early) = (None, None);
    while t0.elapsed() < Duration::from_secs(900) {
        if let Some(status) = child.try_wait().unwrap() {
            ended_early = Some(status);
            break;
        }
        if let Ok(ck) = Checkpoint::load(checkpoint) {
            if (1..epochs).contains(&ck.meta.epoch) {
                // Killed at once: on an idle CPU a tiny run's remaining epochs can end inside any fixed delay.
                killed_at = Some(ck.meta.epoch);
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill(); // SIGKILL
    child.wait().unwrap();
    assert!(ended_early.is_none(), "the run ended ({ended_early:?}) before it could be killed: make the epochs longer");
    killed_at.expect("no checkpoint within 15 minutes")
}

/// A resumed run runs the same executables on the same arrays as an uninterrupted one, so everything it
/// checkpoints (parameters and optimiser state) agrees bit for bit.
fn assert_same_state(a: &Checkpoint, b: &Checkpoint) {
    assert_eq!(a.params.keys().collect::<Vec<_>>(), b.params.keys().collect::<Vec<_>>());
    for (name, t) in &a.params {
        let (x, y) = (t.to_f32().unwrap(), b.params[name].to_f32().unwrap());
        let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(t == &b.params[name], "`{name}` differs by up to {worst} after resume");
    }
    assert_eq!(a.opt_state.len(), b.opt_state.len());
    for (i, (x, y)) in a.opt_state.iter().zip(&b.opt_state).enumerate() {
        assert!(x == y, "optimiser leaf {i} differs after resume ({:?} vs {:?})", x.shape, y.shape);
    }
}

#[test]
fn pretrain_killed_then_resumed_equals_an_uninterrupted_run() {
    killed_then_resumed("afro", "afro", 4);
}

#[test]
fn a_static_baseline_killed_then_resumed_equals_an_uninterrupted_run() {
    // PointDif draws masks, steps and noise: all of them must repeat after a resume. Its epochs on the test
    // demos are short, so more of them leave time to kill the run before it ends, and the many steps after the
    // resume would turn any difference in the restored state into different bits (a step count restored as
    // shape [1] instead of 0-d once did, through a differently compiled update).
    killed_then_resumed("pointdif", "pointdif", 30);
}

fn killed_then_resumed(method: &str, kind: &str, epochs: u64) {
    let whole = scratch(&format!("whole-{kind}"));
    let cfg = write_config(&whole, epochs, STATIC_BASELINES);
    let pretrain = |cfg: &Path, extra: &[&str]| {
        let mut args = vec!["pretrain", cfg.to_str().unwrap(), "--quiet", "--method", method];
        args.extend(extra);
        args.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let o = afro().args(pretrain(&cfg, &[])).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let reference = Checkpoint::load(&pretrain_checkpoint(&whole, kind)).unwrap();
    assert_eq!(reference.meta.epoch, epochs);
    assert_eq!(reference.meta.extra["done"], "true");

    // The same run, killed with SIGKILL once it has checkpointed an epoch but before it finished.
    let killed = scratch(&format!("killed-{kind}"));
    let cfg = write_config(&killed, epochs, STATIC_BASELINES);
    let args = pretrain(&cfg, &[]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let killed_at = kill_after_checkpoint(&args, &pretrain_checkpoint(&killed, kind), epochs);
    let partial = Checkpoint::load(&pretrain_checkpoint(&killed, kind)).unwrap();
    assert!(partial.meta.epoch >= killed_at && partial.meta.epoch < epochs, "killed after the end?");
    let o = afro().args(pretrain(&cfg, &[])).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let resumed = Checkpoint::load(&pretrain_checkpoint(&killed, kind)).unwrap();
    assert_eq!((resumed.meta.step, resumed.meta.epoch), (reference.meta.step, reference.meta.epoch));
    assert_same_state(&reference, &resumed);
    // The metrics file holds every step once, with the same losses.
    let (a, b) = (losses(&whole, kind), losses(&killed, kind));
    assert_eq!(a, b);
    // Run again: the finished stage is not repeated.
    let o = afro().args(pretrain(&cfg, &[])).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(Checkpoint::load(&pretrain_checkpoint(&killed, kind)).unwrap().meta.step, reference.meta.step);
    // A changed config does not silently continue the old run.
    let o = afro().args(pretrain(&cfg, &["-s", "pretrain.optim.lr=0.001"])).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("different config"), "{}", text(&o));
    for d in [whole, killed] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn a_diverging_loss_stops_with_its_step_and_the_last_good_checkpoint() {
    let dir = scratch("nan");
    let cfg = write_config(&dir, 2, "");
    let o =
        afro().args(["pretrain", cfg.to_str().unwrap(), "--quiet", "-s", "pretrain.optim.lr=1e30"]).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("became") && t.contains("by step"), "{t}");
    assert!(t.contains("no checkpoint was written") || t.contains("last good checkpoint"), "{t}");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn pipeline_inputs_are_checked_before_any_work() {
    let dir = scratch("bad");
    let cfg = write_config(&dir, 1, "");
    let run = |args: &[&str]| afro().args(args).output().unwrap();
    let c = cfg.to_str().unwrap();
    // A misspelt key is named.
    let o = run(&["pretrain", c, "-s", "pretrain.epochz=3"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("epochz"), "{}", text(&o));
    // A missing config file.
    let o = run(&["run", dir.join("nope.toml").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("nope.toml"), "{}", text(&o));
    // Missing demos say how to make them.
    std::fs::remove_file(dir.join("out/demos/dial-turn.mcap")).unwrap();
    let o = run(&["pretrain", c]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("no demos at") && text(&o).contains("afro demos"), "{}", text(&o));
    // A truncated demos file is named.
    write_demos(&dir.join("out/demos/dial-turn.mcap"), 3, 20);
    let p = dir.join("out/demos/dial-turn.mcap");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&["pretrain", c]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("dial-turn.mcap"), "{}", text(&o));
    // A method without pretraining has no pretrain stage.
    let o = run(&["pretrain", c, "--method", "dp3"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("no pretraining stage"), "{}", text(&o));
    // Eval of a file that is not a checkpoint.
    let o = run(&["eval", p.to_str().unwrap(), "--task", "dial-turn"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("not a valid safetensors"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn run_trains_policies_evaluates_them_on_mjx_and_reports() {
    let dir = scratch("run");
    let cfg = write_config(
        &dir,
        1,
        &format!("[pretrain.dynamo3d]\nframes = 3\nd_act = 4\n[pretrain.dynamo3d.inverse]\nhidden = 16\ndepth = 1\nheads = 2\n\
         [pretrain.dynamo3d.forward]\nhidden = 16\ndepth = 1\nheads = 2\n\
         [policy]\nepochs = 2\nbatch = 8\neval_every = 1\neval_episodes = 3\neval_batch = 2\neval_max_steps = 12\n\
         log_every = 1\neval_points = 24\n[policy.model.unet]\ndown_dims = [16, 32]\n{STATIC_BASELINES}"
        ),
    );
    // Trained on the demos' 32-point clouds, evaluated on 24-point renders (the reference's 1024 / 512 split).
    let c = cfg.to_str().unwrap();
    let methods = "methods=[\"afro\", \"dp3\", \"random-frozen\", \"dynamo3d\", \"point-mae\", \"pointdif\"]";
    // Evaluated in the reference's crop frame (the synthetic demos have no frame of their own).
    let frame = "demos.point_frame=\"crop\"";
    let o = afro().args(["run", c, "--quiet", "-s", methods, "-s", frame]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let out = dir.join("out");
    // DynaMo-3D trained on windows of 3 consecutive frames: its own pretraining, logged like AFRO's.
    let dynamo = out.join("dial-turn/pretrain-dynamo3d/seed3");
    let log = std::fs::read_to_string(dynamo.join("metrics.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    for k in ["loss", "loss_pred", "loss_cov", "feature_std"] {
        assert!(first[k].as_f64().is_some_and(f64::is_finite), "{k} in {first}");
    }
    assert!(first.get("ema_momentum").is_none(), "stop-gradient targets have no teacher: {first}");
    // The static baselines log their own loss terms.
    for (kind, term) in [("point_mae", "loss_rec"), ("pointdif", "loss_eps")] {
        let log = std::fs::read_to_string(out.join(format!("dial-turn/pretrain-{kind}/seed3/metrics.jsonl"))).unwrap();
        let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
        for k in ["loss", term, "feature_std"] {
            assert!(first[k].as_f64().is_some_and(f64::is_finite), "{kind}: {k} in {first}");
        }
    }
    let kinds = [("afro", "afro"), ("dynamo3d", "dynamo3d"), ("point-mae", "point_mae"), ("pointdif", "pointdif")];
    for method in ["afro", "dp3", "random-frozen", "dynamo3d", "point-mae", "pointdif"] {
        let run = out.join("dial-turn").join(method).join("seed3");
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["method"], method);
        assert_eq!(summary["difficulty"], "Easy");
        let evals = afro_training::policy::read_evaluations(&run.join("policy/eval.jsonl")).unwrap();
        assert_eq!(evals.iter().map(|e| e.epoch).collect::<Vec<_>>(), vec![1, 2], "{method}");
        for e in &evals {
            assert_eq!(e.episodes, 3);
            assert!(e.successes <= 3 && (e.success_rate - e.successes as f64 / 3.0).abs() < 1e-12);
        }
        let last = Checkpoint::load(&run.join("policy/last.safetensors")).unwrap();
        assert_eq!((last.meta.kind.as_str(), last.meta.epoch), ("policy", 2));
        // A frozen pretrained encoder (AFRO's, DynaMo-3D's, Point-MAE's, PointDif's) is its pretraining's; DP3
        // trains its own; the control keeps a random init.
        let own = kinds.iter().find(|(m, _)| *m == method).map(|(_, k)| *k);
        let name = "encoder.mlp.0.weight";
        for (_, kind) in kinds {
            let pre = Checkpoint::load(&out.join(format!("dial-turn/pretrain-{kind}/seed3/last.safetensors"))).unwrap();
            let (p, q) = (&last.params[name], &pre.params[name]);
            assert_eq!(p == q, own == Some(kind), "{method}: encoder = {kind}'s pretrained one: {}", p == q);
        }
        assert!(run.join("pretrain").exists() == own.is_some());
        assert_eq!(summary["pretraining"].as_str(), own, "{summary}");
        // The run's encoder against 3 random inits, on the held-out third episode.
        let probes = afro_report::probes::ProbeReport::load(&run.join("probes.json")).unwrap();
        assert_eq!((probes.episodes, probes.test_episodes, probes.frames), (3, 1, 60));
        assert_eq!(probes.random_seeds.len(), 3);
        assert!(probes.encoders[0].0.starts_with(method), "{:?}", probes.encoders);
        if method == "random-frozen" {
            assert_eq!(probes.encoders[0].0, "random-frozen (random init)");
        }
        assert!(probes.encoders[0].1.spread > 0.0 && probes.random.iter().all(|r| r.spread > 0.0));
    }
    let report = std::fs::read_to_string(out.join("report/report.md")).unwrap();
    assert!(report.contains("dial-turn") && report.contains("afro") && report.contains("dp3"), "{report}");
    assert!(report.contains("Does the encoder know more than a random one?"), "{report}");
    assert!(report.contains("dp3 (trained) − random") && report.contains("random init (3 seeds)"), "{report}");
    assert!(text(&o).contains("report:"), "{}", text(&o));
    // A checkpoint evaluates on its own, with the settings stored in it.
    let ck = out.join("dial-turn/dp3/seed3/policy/last.safetensors");
    let json = dir.join("eval.json");
    let o = afro()
        .args(["eval", ck.to_str().unwrap(), "--task", "dial-turn", "--episodes", "2", "--batch", "2", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("success") && text(&o).contains("/2)"), "{}", text(&o));
    assert!(text(&o).contains("acting with DDIM update textbook"), "the trained-with sampler: {}", text(&o));
    // --json: the same result as one object, its counts consistent with its per-episode record and the line.
    let record: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let success: Vec<bool> = serde_json::from_value(record["success"].clone()).unwrap();
    let first: Vec<i64> = serde_json::from_value(record["first_success"].clone()).unwrap();
    let n = success.iter().filter(|s| **s).count();
    assert_eq!((success.len(), first.len(), record["episodes"].as_u64()), (2, 2, Some(2)), "{record}");
    assert_eq!(record["successes"].as_u64(), Some(n as u64), "{record}");
    assert_eq!(record["success_rate"].as_f64(), Some(n as f64 / 2.0), "{record}");
    assert!(success.iter().zip(&first).all(|(s, f)| *s == (*f >= 0)), "{record}");
    assert!(text(&o).contains(&format!("({n}/2)")), "{}", text(&o));
    assert_eq!((record["task"].as_str(), record["ddim_update"].as_str()), (Some("dial-turn"), Some("textbook")));
    assert_eq!(record["seed"].as_u64(), Some(1_000_000), "the run's default policy.eval_seed: {record}");
    // A file that cannot be written is named.
    let o = afro()
        .args(["eval", ck.to_str().unwrap(), "--episodes", "1", "--batch", "1", "--json", "/nonexistent/dir/e.json"])
        .output()
        .unwrap();
    assert!(!o.status.success() && text(&o).contains("--json /nonexistent/dir/e.json"), "{}", text(&o));
    // `bench eval` acts with the same checkpoint on its own task, and times each part of one batch.
    let o = afro()
        .args(["bench", "eval", "--checkpoint", ck.to_str().unwrap(), "--batch", "2", "--steps", "4"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("afro bench eval: dial-turn on cpu, 2 episodes of 4 steps together"), "{t}");
    assert!(t.contains(&format!("(the policy of {})", ck.display())), "{t}");
    for row in
        ["| physics alone", "| physics + clouds", "| the evaluation (policy acting)", "| the policy's calls alone"]
    {
        assert_eq!(t.matches(row).count(), 1, "{row}: {t}");
    }
    // The same parameters act with the other DDIM update when asked; an unknown one is refused with the choices.
    let eval = |update: &str| {
        afro()
            .args(["eval", ck.to_str().unwrap(), "--episodes", "2", "--batch", "2", "--ddim-update", update])
            .output()
            .unwrap()
    };
    let o = eval("diffusers_0_11");
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("acting with DDIM update diffusers_0_11"), "{}", text(&o));
    let o = eval("ddpm");
    assert!(!o.status.success() && text(&o).contains("unknown DDIM update `ddpm` (textbook, diffusers_0_11)"));
    // --starts-of: a demo set `afro demos` made gives the episodes (its seed, each kept episode's index). Episodes
    // 2 and 0 of seed 5 start as the same episodes of a plain evaluation of seed 5.
    let demos = dir.join("starts.mcap");
    let info = afro_data::DatasetInfo::new("dial-turn", 5, "afro demos test", 0.0125);
    let mut w = afro_data::DatasetWriter::create(&demos, info).unwrap();
    for index in [2u64, 0] {
        w.begin_episode(afro_data::EpisodeInfo { seed: index, tries: 1, ..Default::default() }).unwrap();
        common::write_step(&mut w, &[[0.0; 3]; POINTS], &[0.0; 9], &[0.0; 4]);
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
    let record = |args: &[&str], json: &Path| -> serde_json::Value {
        let o = afro()
            .args(["eval", ck.to_str().unwrap(), "--batch", "2", "--json"])
            .arg(json)
            .args(args)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o));
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap()
    };
    let picked = record(&["--starts-of", demos.to_str().unwrap()], &dir.join("starts.json"));
    let plain = record(&["--seed", "5", "--episodes", "3"], &dir.join("plain.json"));
    assert_eq!((picked["episodes"].as_u64(), picked["seed"].as_u64()), (Some(2), Some(5)), "{picked}");
    assert_eq!(picked["starts_of"].as_str(), demos.to_str(), "{picked}");
    // Where the dial starts (its goal distance at the start is the same in every episode).
    let start = |r: &serde_json::Value| -> Vec<[f64; 3]> {
        serde_json::from_value(r["goal_distance"]["object_start"].clone()).unwrap()
    };
    let (p, q) = (start(&picked), start(&plain));
    assert_eq!((p[0], p[1]), (q[2], q[0]), "{p:?} against {q:?}");
    assert_ne!(q[0], q[2], "the two starts differ");
    // Demos another tool wrote have no starts to replay; episodes and a seed beside them are refused.
    let o = afro()
        .args(["eval", ck.to_str().unwrap(), "--starts-of"])
        .arg(out.join("demos/dial-turn.mcap"))
        .output()
        .unwrap();
    assert!(!o.status.success() && text(&o).contains("written by `test`, not `afro demos`"), "{}", text(&o));
    let o = afro().args(["eval", ck.to_str().unwrap(), "--seed", "1", "--starts-of"]).arg(&demos).output().unwrap();
    assert!(!o.status.success() && text(&o).contains("cannot be used with"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(dir);
}

/// `policy.feature_init = "standardize"` on the random-init control: the frozen encoder's output, measured by the
/// run's own feature file (all 60 demo frames), starts and stays at zero mean and unit spread per dimension,
/// where random inits of the same encoder spread far less; only the final LayerNorm moved.
#[test]
fn standardized_features_have_zero_mean_and_unit_spread_over_the_demos() {
    let dir = scratch("feature-init");
    let cfg = write_config(
        &dir,
        1,
        "[policy]\nepochs = 1\nbatch = 8\neval_every = 1\neval_episodes = 2\neval_batch = 2\neval_max_steps = 4\n\
         feature_init = \"standardize\"\n[policy.model.unet]\ndown_dims = [16, 32]\n",
    );
    let c = cfg.to_str().unwrap();
    let o = afro()
        .args(["run", c, "-s", "methods=[\"random-frozen\"]", "-s", "demos.point_frame=\"crop\""])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("the encoder's output standardised over the demos"), "{}", text(&o));
    let run = dir.join("out/dial-turn/random-frozen/seed3");
    let f = afro_report::features::Features::load(&run.join("features.safetensors")).unwrap();
    assert_eq!((f.n, f.dim), (60, 64));
    for d in 0..f.dim {
        let col: Vec<f64> = (0..f.n).map(|i| f.features[i * f.dim + d] as f64).collect();
        let mean = col.iter().sum::<f64>() / f.n as f64;
        let std = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / f.n as f64).sqrt();
        assert!(mean.abs() < 1e-3 && (std - 1.0).abs() < 1e-3, "dimension {d}: mean {mean}, std {std}");
    }
    let probes = afro_report::probes::ProbeReport::load(&run.join("probes.json")).unwrap();
    assert!((probes.encoders[0].1.spread - 1.0).abs() < 1e-2, "{:?}", probes.encoders[0]);
    assert!(probes.random.iter().all(|r| r.spread < 0.5), "{:?}", probes.random);
    let last = Checkpoint::load(&run.join("policy/last.safetensors")).unwrap();
    let scale = last.params["encoder.final_projection.1.weight"].to_f32().unwrap();
    assert!(scale.iter().all(|&g| g > 1.5), "the LayerNorm's unit scale divided by spreads under 1: {scale:?}");
    // The config is checked before any work: the Point Transformer has no final LayerNorm to rescale, and an
    // unknown value is named.
    let o = afro()
        .args(["run", c, "-s", "pretrain.model.encoder.kind=\"point_transformer\"", "-s", "methods=[\"dp3\"]"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("policy.feature_init = \"standardize\" rescales"), "{}", text(&o));
    let o = afro().args(["run", c, "-s", "policy.feature_init=\"whiten\""]).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("whiten"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn run_takes_an_adroit_task_through_both_methods_into_the_report() {
    // Demos with the door's sizes (agent_pos qpos[4:-2] = 24, action 28); the policy evaluates on the MJX door
    // with its reference camera, 4 env steps per episode to keep the CPU test short.
    let dir = scratch("adroit");
    let path = write_task_config(
        &dir,
        "adroit-door",
        24,
        28,
        1,
        "[policy]\nepochs = 1\nbatch = 8\neval_every = 1\neval_episodes = 2\neval_batch = 2\neval_max_steps = 4\n\
         log_every = 1\n[policy.model.unet]\ndown_dims = [16, 32]\n",
    );
    let o =
        afro().args(["run", path.to_str().unwrap(), "--quiet", "-s", "methods=[\"afro\", \"dp3\"]"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let out = dir.join("out");
    for method in ["afro", "dp3"] {
        let run = out.join("adroit-door").join(method).join("seed3");
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["difficulty"], "Adroit", "{method}");
        let evals = afro_training::policy::read_evaluations(&run.join("policy/eval.jsonl")).unwrap();
        assert_eq!(evals.len(), 1, "{method}");
        assert_eq!(evals[0].episodes, 2);
    }
    let report = std::fs::read_to_string(out.join("report/report.md")).unwrap();
    assert!(report.contains("adroit-door") && report.contains("Adroit"), "{report}");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn an_adroit_task_without_demos_needs_its_expert() {
    let dir = scratch("adroit-expert");
    let cfg = format!(
        "out = \"{}\"\ntasks = [\"adroit-pen\"]\nmethods = [\"dp3\"]\nseeds = [0]\n\
         [demos.experts]\nadroit-pen = \"{}\"\n",
        dir.join("out").display(),
        dir.join("missing.safetensors").display()
    );
    let path = dir.join("run.toml");
    std::fs::write(&path, cfg).unwrap();
    let o = afro().args(["run", path.to_str().unwrap(), "--quiet"]).output().unwrap();
    assert!(!o.status.success());
    assert!(text(&o).contains("missing.safetensors"), "{}", text(&o));
    // An expert for a MetaWorld task is refused by the config check.
    let o = afro()
        .args(["run", path.to_str().unwrap(), "--quiet", "-s", "tasks=[\"push\"]", "-s", "demos.experts={push=\"x\"}"])
        .output()
        .unwrap();
    assert!(!o.status.success() && text(&o).contains("demos.experts.push"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn policy_killed_then_resumed_equals_an_uninterrupted_run() {
    let plain = policy_killed_then_resumed("policy", "", true);
    // With the moving average: `last.safetensors` holds it under the policy's names and the optimised
    // parameters under `online.`; both resume bit for bit.
    let ema = "[policy.ema]\nenabled = true\n";
    let averaged = policy_killed_then_resumed("policy-ema", ema, true);
    // The average changes what is evaluated and saved, never what is trained: the optimised parameters are
    // those of the run without it, bit for bit.
    let (policy, online) = afro_training::policy_ema::split_online(averaged.params.clone());
    assert_eq!(online, plain.params);
    assert_eq!(policy.keys().collect::<Vec<_>>(), plain.params.keys().collect::<Vec<_>>());
    // A few steps an epoch, decays 0, 0, 1 - 2^-0.75, 1 - 3^-0.75, ...: the average lags the parameters.
    let moved = policy.iter().filter(|(name, t)| **t != online[*name]).count();
    assert!(moved > policy.len() / 2, "only {moved} of {} tensors differ from the optimised ones", policy.len());
    // A decay held at 0 (the averaging starts after the last step) leaves the average on the parameters.
    let late = policy_killed_then_resumed("policy-ema-late", &format!("{ema}update_after_step = 100\n"), false);
    let (policy, online) = afro_training::policy_ema::split_online(late.params);
    assert_eq!(online, plain.params);
    assert_eq!(policy, plain.params);

    // `afro eval --online` acts with the optimised parameters of such a run and says which acted (through
    // `PAIR=ema compare-samplers.sh`, which evaluates both on the same episodes); a checkpoint with one set of
    // parameters refuses it.
    let dir = scratch("policy-ema-eval");
    std::fs::create_dir_all(&dir).unwrap();
    let (with_ema, without) = (dir.join("ema.safetensors"), dir.join("plain.safetensors"));
    averaged.save(&with_ema).unwrap();
    plain.save(&without).unwrap();
    // `compare-samplers.sh` with PAIR and its other settings on one checkpoint into dir/NAME, where it writes
    // NAME.jsonl and NAME.md (NAME: the pair's): its records and table.
    let paired = |name: &str, ck: &Path, envs: &[(&str, &str)]| {
        let o = std::process::Command::new("scripts/compare-samplers.sh")
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .arg(dir.join(name))
            .arg(ck)
            .envs(envs.iter().copied())
            .env("EPISODES", "2")
            .env("AFRO", env!("CARGO_BIN_EXE_afro"))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o));
        let read = |ext: &str| std::fs::read_to_string(dir.join(name).join(format!("{name}.{ext}"))).unwrap();
        let records: Vec<serde_json::Value> = read("jsonl").lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        (records, read("md"))
    };
    let (records, table) = paired("average", &with_ema, &[("PAIR", "ema")]);
    let acted: Vec<_> = records.iter().map(|r| (r["parameters"].as_str(), r["episodes"].as_u64())).collect();
    assert_eq!(acted, [(Some("averaged"), Some(2)), (Some("online"), Some(2))]);
    assert!(table.contains("| averaged | online |") && table.contains("ema.safetensors` | 2 |"), "{table}");
    // `PAIR=starts`: the demos' seed's first episodes against as many of the fresh seed, one record each.
    let (records, table) = paired("starts", &without, &[("PAIR", "starts"), ("SEED", "1000"), ("DEMO_SEED", "3")]);
    let seeds: Vec<_> = records.iter().map(|r| (r["choice"].as_str(), r["seed"].as_u64())).collect();
    assert_eq!(seeds, [(Some("demos_starts"), Some(3)), (Some("fresh_starts"), Some(1000))]);
    assert!(table.contains("| demos_starts | fresh_starts |") && table.contains("plain.safetensors` | 2 |"), "{table}");
    let o = afro().args(["eval", without.to_str().unwrap(), "--online"]).output().unwrap();
    assert!(!o.status.success());
    assert!(text(&o).contains("--online needs") && text(&o).contains("plain.safetensors"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(dir);
}

/// Trains a small policy for 3 epochs uninterrupted and (with `resume`) again killed after a checkpoint and
/// resumed, checks the two agree (state and evaluations), and returns the uninterrupted run's `last.safetensors`.
fn policy_killed_then_resumed(name: &str, extra: &str, resume: bool) -> Checkpoint {
    let epochs = 3;
    let policy = format!(
        "[method.small]\npretrain = \"none\"\nencoder = \"scratch\"\n[policy]\nepochs = 3\nbatch = 8\n\
         eval_every = 1\neval_episodes = 2\neval_batch = 2\neval_max_steps = 8\nlog_every = 1\n\
         [policy.model.unet]\ndown_dims = [16, 32]\n{extra}"
    );
    let dir_of = |d: &Path| d.join("out/dial-turn/small/seed3/policy");
    let whole = scratch(&format!("{name}-whole"));
    let cfg = write_config(&whole, 1, &policy);
    let args = |c: &Path| {
        vec!["train-policy".to_string(), c.display().to_string(), "--method".into(), "small".into(), "--quiet".into()]
    };
    let o = afro().args(args(&cfg)).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let reference = Checkpoint::load(&dir_of(&whole).join("last.safetensors")).unwrap();
    assert_eq!((reference.meta.epoch, reference.meta.extra["done"].as_str()), (epochs, "true"));
    if !resume {
        let _ = std::fs::remove_dir_all(whole);
        return reference;
    }

    let killed = scratch(&format!("{name}-killed"));
    let cfg = write_config(&killed, 1, &policy);
    let a = args(&cfg);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    kill_after_checkpoint(&a, &dir_of(&killed).join("last.safetensors"), epochs);
    let o = afro().args(&a).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let resumed = Checkpoint::load(&dir_of(&killed).join("last.safetensors")).unwrap();
    assert_eq!(resumed.meta.step, reference.meta.step);
    assert_same_state(&reference, &resumed);
    // One evaluation record per epoch, with the same outcomes (fixed episode seeds, the step rng of each call).
    let (x, y) = (
        afro_training::policy::read_evaluations(&dir_of(&whole).join("eval.jsonl")).unwrap(),
        afro_training::policy::read_evaluations(&dir_of(&killed).join("eval.jsonl")).unwrap(),
    );
    assert_eq!(
        x.iter().map(|e| (e.epoch, e.successes)).collect::<Vec<_>>(),
        y.iter().map(|e| (e.epoch, e.successes)).collect::<Vec<_>>()
    );
    assert_eq!(y.iter().map(|e| e.epoch).collect::<Vec<_>>(), vec![1, 2, 3]);
    for d in [whole, killed] {
        let _ = std::fs::remove_dir_all(d);
    }
    reference
}

#[test]
fn pretrain_on_four_devices_equals_one_device() {
    // 4 windows x 2 frame pairs per step, split over 4 CPU devices; the child's JAX gets them from XLA_FLAGS.
    let run = |name: &str, devices: usize, target_norm: &str| -> (Checkpoint, Vec<(u64, f64)>) {
        let dir = scratch(name);
        let cfg = write_config(&dir, 2, &format!("[parallel]\ndevices = {devices}\n"));
        let norm = format!("pretrain.model.target_norm=\"{target_norm}\"");
        let o = afro()
            .args(["pretrain", cfg.to_str().unwrap(), "--quiet", "-s", &norm])
            .env("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o));
        let out = (Checkpoint::load(&last_checkpoint(&dir)).unwrap(), losses(&dir, "afro"));
        let _ = std::fs::remove_dir_all(dir);
        out
    };
    let same_losses = |a: &[(u64, f64)], b: &[(u64, f64)]| {
        assert_eq!(a.len(), b.len());
        for ((s, x), (_, y)) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "step {s}: loss {x} on 1 device, {y} on 4");
        }
    };
    // The split itself, to the f32 tolerance of every parameter, on the raw targets.
    let (one, one_losses) = run("devices1", 1, "none");
    let (four, four_losses) = run("devices4", 4, "none");
    assert_eq!(four.meta.step, one.meta.step);
    same_losses(&one_losses, &four_losses);
    for (name, t) in &one.params {
        let (x, y) = (t.to_f32().unwrap(), four.params[name].to_f32().unwrap());
        let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs() / (1e-5 + 1e-4 * p.abs())).fold(0f32, f32::max);
        assert!(worst <= 1.0, "`{name}` differs by {worst} x the f32 tolerance between 1 and 4 devices");
    }
    // Standardised targets use the whole batch's statistics on any mesh (per-device statistics over one window
    // would change the loss). Their division by the targets' small batch std turns reduction-order rounding into
    // parameter differences above the f32 tolerance (measured: 2.3x on `fdm.final.bias`), so the losses are the
    // check here.
    let (_, one_losses) = run("devices1-norm", 1, "batch");
    let (_, four_losses) = run("devices4-norm", 4, "batch");
    same_losses(&one_losses, &four_losses);
    // More devices than JAX sees: refused with the setting named.
    let dir = scratch("devices8");
    let cfg = write_config(&dir, 1, "[parallel]\ndevices = 8\n");
    let o = afro()
        .args(["pretrain", cfg.to_str().unwrap(), "--quiet"])
        .env("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("parallel.devices = 8: 8 devices requested but JAX sees 4"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn ema_timing_before_the_step_leaves_the_teacher_one_step_behind() {
    // With momentum 0 the teacher is the student it was last updated from: after the step that is the final
    // student; before the step it is the student the last step started from, which that step then changed.
    for (timing, same) in [("after_step", true), ("before_step", false)] {
        let dir = scratch(&format!("ema-{timing}"));
        let extra = format!("[pretrain.model.ema]\nbase = 0.0\nend = 0.0\ntiming = \"{timing}\"\n");
        let cfg = write_config(&dir, 1, &extra);
        let o = afro().args(["pretrain", cfg.to_str().unwrap(), "--quiet"]).output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
        let ck = Checkpoint::load(&last_checkpoint(&dir)).unwrap();
        let mut compared = 0;
        for (name, t) in &ck.params {
            let Some(rest) = name.strip_prefix("encoder.") else { continue };
            let teacher = &ck.params[&format!("target_encoder.{rest}")];
            let (s, q) = (t.to_f32().unwrap(), teacher.to_f32().unwrap());
            let worst = s.iter().zip(&q).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            if same {
                assert_eq!(worst, 0.0, "{timing}: {name} differs from its teacher by {worst}");
            }
            compared += (worst > 0.0) as usize;
        }
        if !same {
            assert!(compared > 0, "{timing}: the teacher equals the final student");
        }
        let _ = std::fs::remove_dir_all(dir);
    }
}

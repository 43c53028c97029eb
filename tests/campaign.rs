//! The GPU campaign's scripts on the CPU against a tiny config: the campaign picks the paper's next task without
//! results, `scripts/device-protocol.sh` runs DP3 beside AFRO and a baseline (each: pretraining then policy) and the
//! report, and
//! `device-gpu.sh protocol-wait` + `scripts/gpu-results.sh` file what came back under a results folder with its
//! report. The device's `python3 -m afro` is the binary under test here.

mod common;

use common::text;
use std::path::{Path, PathBuf};
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const AFRO: &str = env!("CARGO_BIN_EXE_afro");

fn script(name: &str) -> Command {
    let mut c = Command::new("bash");
    c.arg(Path::new(ROOT).join("scripts").join(name)).current_dir(ROOT);
    c
}

/// `scripts/device-gpu.sh ARGS` run in `dir`, as on the device (its relative `.device*` paths are `dir`'s).
fn device_gpu(dir: &Path, args: &[&str]) -> Command {
    let mut c = script("device-gpu.sh");
    c.args(args).current_dir(dir).env("OUT", dir.join("out"));
    c
}

/// `.device/parts.sha256` in `dir`, as `pack` writes it, for the archives `names` in `from`.
fn record_checksums(dir: &Path, from: &Path, names: &[&str]) {
    let sums = Command::new("sha256sum").args(names).current_dir(from).output().unwrap();
    assert!(sums.status.success(), "{}", text(&sums));
    std::fs::create_dir_all(dir.join(".device")).unwrap();
    std::fs::write(dir.join(".device/parts.sha256"), &sums.stdout).unwrap();
}

/// A folder holding `python3`: `python3 -m afro ...` runs the binary under test (the wheel's entry point on the
/// device), anything else the project's venv Python.
fn device_python(dir: &Path) -> PathBuf {
    let o = common::afro().arg("env-path").output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let venv = String::from_utf8(o.stdout).unwrap().trim().to_string();
    let bin = dir.join("shim");
    std::fs::create_dir_all(&bin).unwrap();
    let shim = format!(
        "#!/bin/sh\nif [ \"$1\" = -m ] && [ \"$2\" = afro ]; then shift 2; exec {AFRO} \"$@\"; fi\nexec {venv}/bin/python \"$@\"\n"
    );
    let path = bin.join("python3");
    std::fs::write(&path, shim).unwrap();
    Command::new("chmod").arg("+x").arg(&path).status().unwrap();
    bin
}

fn with_path(c: &mut Command, bin: &Path) {
    c.env("PATH", format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default()));
}

fn next_task(bin: &Path, results: &Path, config: &Path) -> String {
    next_unclaimed_task(bin, results, config, None)
}

/// `campaign-next.sh RESULTS CONFIG [CLAIMED]`: the next task, skipping those listed in `claimed`.
fn next_unclaimed_task(bin: &Path, results: &Path, config: &Path, claimed: Option<&Path>) -> String {
    let mut c = script("campaign-next.sh");
    c.arg(results).arg(config);
    if let Some(claimed) = claimed {
        c.arg(claimed);
    }
    with_path(&mut c, bin);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8(o.stdout).unwrap().trim().to_string()
}

/// Synthetic dial-turn demos and a tiny config over them (small networks, 1 pretraining and 2 policy epochs,
/// evaluated twice on 2 MJX episodes of 8 steps, DynaMo-3D's sizes for a baseline) in `dir`: the config's path.
fn tiny_dial_turn_config(dir: &Path) -> PathBuf {
    // 3 synthetic episodes of 20 frames with dial-turn's sizes (agent_pos 9, action 4), 32 points a cloud.
    let demos = dir.join("dial-turn.mcap");
    common::write_sliding_boxes(&demos, "dial-turn", (9, 4), 3, 20, 32);
    // Small networks, 1 pretraining and 2 policy epochs, evaluated twice on 2 MJX episodes of 8 steps.
    let config = dir.join("tiny.toml");
    std::fs::write(
        &config,
        format!(
            "tasks = [\"dial-turn\"]\nmethods = [\"afro\", \"dp3\"]\nseeds = [0]\n[datasets]\ndial-turn = \"{}\"\n\
             [demos]\npoints = 32\npoint_frame = \"crop\"\n[pretrain]\nepochs = 1\nbatch = 4\nwindow = 5\nlog_every = 1\n\
             [pretrain.model]\ninterval = 2\n[pretrain.model.fdm]\nhidden = 32\ndepth = 1\nheads = 2\n\
             [policy]\nepochs = 2\nbatch = 8\neval_every = 1\neval_episodes = 2\neval_batch = 2\neval_max_steps = 8\n\
             log_every = 1\n[policy.model.unet]\ndown_dims = [16, 32]\n\
             [pretrain.dynamo3d]\nframes = 3\nd_act = 4\n[pretrain.dynamo3d.inverse]\nhidden = 16\ndepth = 1\nheads = 2\n\
             [pretrain.dynamo3d.forward]\nhidden = 16\ndepth = 1\nheads = 2\n",
            demos.display()
        ),
    )
    .unwrap();
    config
}

#[test]
fn the_campaign_picks_the_first_task_of_the_config_without_results() {
    let dir = common::scratch("campaign", "next");
    let bin = device_python(&dir);
    let config = dir.join("tasks.toml");
    std::fs::write(&config, "tasks = [\"dial-turn\", \"handle-press\", \"push\"]\n").unwrap();
    let results = dir.join("results");
    std::fs::create_dir_all(results.join("dial-turn")).unwrap();
    std::fs::write(results.join("README.md"), "a file is not a task's results").unwrap();
    assert_eq!(next_task(&bin, &results, &config), "handle-press");
    // A task a protocol already started on this machine (`.device-claimed`) is skipped, so a second
    // `protocol-start next` beside the first takes the task after it; a claimed file not yet written claims none.
    let claimed = dir.join("claimed");
    assert_eq!(next_unclaimed_task(&bin, &results, &config, Some(&claimed)), "handle-press");
    std::fs::write(&claimed, "handle-press\n").unwrap();
    assert_eq!(next_unclaimed_task(&bin, &results, &config, Some(&claimed)), "push");
    std::fs::write(&claimed, "handle-press\npush\n").unwrap();
    assert_eq!(next_unclaimed_task(&bin, &results, &config, Some(&claimed)), "", "every task taken");
    std::fs::create_dir_all(results.join("handle-press")).unwrap();
    assert_eq!(next_task(&bin, &results, &config), "push");
    std::fs::create_dir_all(results.join("push")).unwrap();
    assert_eq!(next_task(&bin, &results, &config), "", "every task has results");
    // The paper's order starts with dial-turn, whatever the results folder holds of other tasks.
    let paper = Path::new(ROOT).join("configs/paper.toml");
    assert_eq!(next_task(&bin, &dir.join("none"), &paper), "dial-turn");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn the_protocol_script_runs_both_methods_and_its_results_are_filed_with_a_report() {
    let dir = common::scratch("campaign", "protocol");
    let bin = device_python(&dir);
    let config = tiny_dial_turn_config(&dir);
    let runs = dir.join("runs");
    std::fs::create_dir_all(&runs).unwrap();
    let log = std::fs::File::create(runs.join("protocol.log")).unwrap();
    let mut c = script("device-protocol.sh");
    // A baseline beside AFRO and DP3, as `PRETRAINED="afro dynamo3d" device-gpu.sh protocol-start` runs it, and a
    // method that fails (as one stopped with `device-gpu.sh stop` does): the report run must leave it out rather
    // than start it again.
    c.arg("dial-turn").arg(&runs).env("CONFIG", &config).env("PRETRAINED", "afro dynamo3d nosuch");
    // Each finished policy then acts with both DDIM updates on the same 2 episodes.
    c.env("SAMPLERS", "2");
    c.stdout(log.try_clone().unwrap()).stderr(log);
    with_path(&mut c, &bin);
    let status = c.status().unwrap();
    let read = |p: &Path| std::fs::read_to_string(p).unwrap_or_else(|e| format!("{}: {e}", p.display()));
    let logs = || {
        ["protocol.log", "dp3.log", "afro.log", "dynamo3d.log", "export.log", "report.log"]
            .map(|l| read(&runs.join(l)))
            .join("\n")
    };
    assert!(status.success(), "{}", logs());
    let protocol = read(&runs.join("protocol.log"));
    // AFRO starts once the demos are loaded, beside DP3; both end, then the report over both.
    for (a, b) in [("dp3: demos", "afro: pretraining"), ("afro: pretraining", "afro: policy"), ("afro done", "report")]
    {
        let (i, j) = (protocol.find(a), protocol.find(b));
        assert!(i.is_some() && j.is_some() && i < j, "`{a}` before `{b}`:\n{}", logs());
    }
    // The pretrained methods beside DP3 share the card's memory evenly (four processes: 0.9 / 4).
    assert!(protocol.contains("4 processes, each 0.23 of the GPU's memory"), "{protocol}");
    assert!(protocol.contains("nosuch done (exit") && !protocol.contains("nosuch: policy"), "{protocol}");
    assert!(read(&runs.join("report.log")).contains("run 3/3"), "dp3, afro, dynamo3d only:\n{}", logs());
    assert!(protocol.find("dynamo3d: pretraining") < protocol.find("dynamo3d: policy"), "{protocol}");
    for line in ["afro done (exit 0)", "dynamo3d done (exit 0)", "dp3 done (exit 0)", "report (exit 0)"] {
        assert!(protocol.contains(line), "{line}:\n{}", logs());
    }
    // What the device returns, then filed as the campaign does.
    let out = dir.join("out");
    let mut c = script("device-gpu.sh");
    c.args(["protocol-wait", "0"]).env("RUNS", &runs).env("OUT", &out);
    with_path(&mut c, &bin);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let results = dir.join("results");
    let mut c = script("gpu-results.sh");
    c.arg(out.join("runs.tgz")).arg("CPU test").env("DOCS", &results).env("AFRO", AFRO);
    with_path(&mut c, &bin);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let task = results.join("dial-turn");
    for method in ["afro", "dp3", "dynamo3d"] {
        let summary: serde_json::Value =
            serde_json::from_str(&read(&task.join(method).join("seed0/summary.json"))).unwrap();
        assert_eq!(summary["method"], method);
        let evals =
            afro_training::policy::read_evaluations(&task.join(method).join("seed0/policy/eval.jsonl")).unwrap();
        assert_eq!(evals.iter().map(|e| (e.epoch, e.episodes)).collect::<Vec<_>>(), vec![(1, 2), (2, 2)], "{method}");
    }
    // Training logs are filed gzipped, and the report still draws their curves.
    assert!(task.join("pretrain-afro/seed0/metrics.jsonl.gz").is_file());
    assert!(
        !task.join("afro/seed0/policy/metrics.jsonl").exists()
            && task.join("afro/seed0/policy/metrics.jsonl.gz").is_file()
    );
    assert!(results.join("plots/loss_dial-turn.png").is_file(), "{}", logs());
    // The pretrained encoder comes back alone, in PyTorch names (AFRO's `VisEncoder`), its tensors the checkpoint's.
    let encoder = std::fs::read(task.join("pretrain-afro/seed0/encoder.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(encoder[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8_lossy(&encoder[8..8 + header_len]);
    assert!(header.contains("\"extractor."), "{header}");
    assert!(!task.join("pretrain-afro/seed0/last.safetensors").exists());
    assert!(task.join("pretrain-dynamo3d/seed0/encoder.safetensors").is_file(), "{}", logs());
    assert!(read(&task.join("logs/protocol.log")).contains("report (exit 0)"));
    assert!(protocol.contains("samplers (exit 0)"), "{}", read(&runs.join("samplers.log")));
    let samplers = read(&task.join("samplers/samplers.md"));
    for method in ["dp3", "afro", "dynamo3d"] {
        // The row names the runs folder too (for a variant, its name), then TASK/METHOD/seedN/policy/FILE.
        let row = format!("| `runs/dial-turn/{method}/seed0/policy/last.safetensors` | 2 |");
        assert!(samplers.contains(&row), "{row}:\n{samplers}");
    }
    let evaluations = read(&task.join("samplers/samplers.jsonl"));
    assert_eq!(evaluations.lines().count(), 6, "3 policies x 2 updates:\n{evaluations}");
    assert!(evaluations.contains("\"ddim_update\": \"diffusers_0_11\""), "{evaluations}");
    assert_eq!(read(&task.join("machine.txt")).trim(), "CPU test");
    assert!(!task.join("afro/seed0/policy/last.safetensors").exists(), "no checkpoints are filed");
    let report = read(&results.join("report.md"));
    assert!(report.contains("dial-turn") && report.contains("afro") && report.contains("dp3"), "{report}");
    assert!(report.contains("| dynamo3d |") && !report.contains("nosuch"), "{report}");
    assert!(report.contains("The paper's numbers"), "{report}");
    // The next campaign run moves on to the paper's second task.
    assert_eq!(next_task(&bin, &results, &Path::new(ROOT).join("configs/paper.toml")), "handle-press");

    // A second protocol on the same machine returns both tasks' runs but only its own logs: handle-press is filed
    // with them, dial-turn keeps what it was filed with. (The runs are dial-turn's, renamed: only the filing is
    // under test, so the report is skipped.)
    let second = dir.join("second");
    std::fs::create_dir_all(&second).unwrap();
    assert!(Command::new("tar")
        .arg("-C")
        .arg(&second)
        .arg("-xzf")
        .arg(out.join("runs.tgz"))
        .status()
        .unwrap()
        .success());
    assert!(Command::new("cp")
        .arg("-r")
        .arg(second.join("dial-turn"))
        .arg(second.join("handle-press"))
        .status()
        .unwrap()
        .success());
    let run_toml = read(&second.join("run.toml")).replace("\"dial-turn\"", "\"handle-press\"");
    std::fs::write(second.join("run.toml"), run_toml).unwrap();
    std::fs::write(second.join("protocol.log"), "the second protocol\n").unwrap();
    let tgz = dir.join("second.tgz");
    assert!(Command::new("tar").arg("-C").arg(&second).arg("-czf").arg(&tgz).arg(".").status().unwrap().success());
    let mut c = script("gpu-results.sh");
    c.arg(&tgz).arg("CPU test, second").env("DOCS", &results).env("AFRO", "true");
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("dial-turn: kept as filed before"), "{}", text(&o));
    assert!(read(&task.join("logs/protocol.log")).contains("report (exit 0)"));
    assert_eq!(read(&task.join("machine.txt")).trim(), "CPU test");
    let hp = results.join("handle-press");
    assert_eq!(read(&hp.join("logs/protocol.log")), "the second protocol\n");
    assert!(read(&hp.join("run.toml")).contains("\"handle-press\""));
    assert!(hp.join("afro/seed0/summary.json").is_file() && hp.join("dp3/seed0/policy/eval.jsonl").is_file());

    // A second seed of a filed task (`protocol-start TASK -s 'seeds=[1]'`) goes beside the first: seed 0's runs,
    // logs and machine stay, seed 1's logs and machine get names of their own. (dial-turn's runs renamed.)
    let third = dir.join("third");
    std::fs::create_dir_all(&third).unwrap();
    let untar = Command::new("tar").arg("-C").arg(&third).arg("-xzf").arg(out.join("runs.tgz")).status().unwrap();
    assert!(untar.success());
    for method in ["afro", "dp3", "dynamo3d", "pretrain-afro", "pretrain-dynamo3d"] {
        let from = third.join("dial-turn").join(method);
        std::fs::rename(from.join("seed0"), from.join("seed1")).unwrap();
    }
    std::fs::write(third.join("protocol.log"), "the seed-1 protocol\n").unwrap();
    let tgz = dir.join("third.tgz");
    assert!(Command::new("tar").arg("-C").arg(&third).arg("-czf").arg(&tgz).arg(".").status().unwrap().success());
    let file_seed1 = || {
        let mut c = script("gpu-results.sh");
        c.arg(&tgz).arg("CPU test, seed 1").env("DOCS", &results).env("AFRO", "true");
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
        text(&o)
    };
    assert!(file_seed1().contains("dial-turn: seed1 beside seed0 filed before"));
    for method in ["afro", "dp3", "dynamo3d"] {
        assert!(task.join(method).join("seed0/summary.json").is_file(), "{method} seed 0 kept");
        assert!(task.join(method).join("seed1/policy/eval.jsonl").is_file(), "{method} seed 1 filed");
    }
    assert!(task.join("pretrain-afro/seed1/encoder.safetensors").is_file());
    assert!(read(&task.join("logs/protocol.log")).contains("report (exit 0)"));
    assert_eq!(read(&task.join("logs-seed1/protocol.log")), "the seed-1 protocol\n");
    assert_eq!(read(&task.join("machine.txt")).trim(), "CPU test");
    assert_eq!(read(&task.join("machine-seed1.txt")).trim(), "CPU test, seed 1");
    // Filing the same seed again replaces it alone.
    std::fs::write(task.join("dp3/seed1/stale.txt"), "from the first filing").unwrap();
    assert!(file_seed1().contains("dial-turn: seed1 beside seed0 filed before"));
    assert!(!task.join("dp3/seed1/stale.txt").exists() && task.join("dp3/seed0/summary.json").is_file());
    let _ = std::fs::remove_dir_all(dir);
}

/// `device-gpu.sh variants-start` runs one `afro run` per line of a variants file side by side (DP3 unless a
/// line names its methods), `protocol-wait` waits for them, and `scripts/gpu-variants.sh` files each variant under
/// its own folder with the settings it ran with and one table over all.
#[test]
fn policy_variants_run_side_by_side_and_are_filed_with_one_table() {
    let dir = common::scratch("campaign", "variants");
    let bin = device_python(&dir);
    let config = tiny_dial_turn_config(&dir);
    let variants = dir.join("variants.txt");
    std::fs::write(
        &variants,
        "# a comment line\nbase -s policy.ema.enabled=true\nddim011 -s policy.model.sampler.ddim_update='\"diffusers_0_11\"'\n\
         frozen -s 'methods=[\"random-frozen\"]'\n",
    )
    .unwrap();
    let runs = dir.join("runs");
    let mut c = device_gpu(&dir, &["variants-start", "dial-turn", variants.to_str().unwrap()]);
    // PAIR=ema: once the runs end, the average against the optimised parameters of the one variant with both.
    c.env("RUNS", &runs).env("CONFIG", &config).env("PAIR", "ema").env("EPISODES", "2");
    with_path(&mut c, &bin);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(text(&o).matches("started ").count(), 4, "{}", text(&o));
    assert!(text(&o).contains("started the ema comparison after them"), "{}", text(&o));
    // The bound only matters if a run hangs: three runs compiling on a loaded 2-core CI machine took ~15 minutes.
    let mut c = device_gpu(&dir, &["protocol-wait", "1800"]);
    c.env("RUNS", &runs);
    with_path(&mut c, &bin);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let read = |p: &Path| std::fs::read_to_string(p).unwrap_or_else(|e| format!("{}: {e}", p.display()));
    let logs = || ["base", "ddim011", "frozen"].map(|n| read(&runs.join(format!("{n}.log")))).join("\n");
    let docs = dir.join("docs");
    let mut c = script("gpu-variants.sh");
    c.arg(dir.join("out/runs.tgz")).arg("CPU test").env("DOCS", &docs).env("AFRO", AFRO);
    with_path(&mut c, &bin);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}\n{}", text(&o), logs());
    for (name, method) in [("base", "dp3"), ("ddim011", "dp3"), ("frozen", "random-frozen")] {
        let run = docs.join(name).join("dial-turn");
        assert!(run.join(method).join("seed0/summary.json").is_file(), "{name}:\n{}", logs());
        let sampler = read(&run.join("run.toml")).contains("ddim_update = \"diffusers_0_11\"");
        assert_eq!(sampler, name == "ddim011", "{name}'s stored config");
        assert_eq!(read(&run.join("machine.txt")).trim(), "CPU test");
        // Each policy's encoder comes back beside its evaluations (AFRO's `VisEncoder` names), its checkpoint not.
        let policy = run.join(method).join("seed0/policy");
        let encoder = std::fs::read(policy.join("encoder.safetensors")).unwrap_or_default();
        assert!(String::from_utf8_lossy(&encoder).contains("\"extractor.mlp.0.weight\""), "{name}:\n{}", logs());
        assert!(!policy.join("last.safetensors").exists());
    }
    // The comparison ran after the runs (protocol-wait waited for it) on base's checkpoint only, and is filed.
    let average = read(&docs.join("average.md"));
    assert!(
        average.contains("`base/dial-turn/dp3/seed0/policy/last.safetensors` | 2 |"),
        "{average}\n{}",
        read(&runs.join("pair.log"))
    );
    assert!(!average.contains("ddim011") && !average.contains("frozen"), "{average}");
    let records = read(&docs.join("average.jsonl"));
    assert_eq!(records.lines().count(), 2, "averaged and online:\n{records}");
    let table = read(&docs.join("variants.md"));
    for row in [
        "| base | `-s policy.ema.enabled=true` | dp3 | 2 |",
        "| ddim011 | `-s policy.model.sampler.ddim_update",
        "| frozen |",
    ] {
        assert!(table.contains(row), "{row}:\n{table}");
    }
    assert!(table.contains("| random-frozen | 2 |"), "{table}");
    let _ = std::fs::remove_dir_all(dir);
}

/// A variant the machine's end cut short (evaluations, no summary) is filed with what it finished, its training
/// log gzipped and its log without the short compiles, and its row in the table counts its evaluations and leaves
/// a top-k blank where it has fewer than k; a variant of which nothing came back is named.
#[test]
fn an_unfinished_variant_is_filed_with_the_evaluations_it_finished() {
    let dir = common::scratch("campaign", "unfinished");
    let archive = dir.join("archive");
    let policy = archive.join("cut/dial-turn/dp3/seed0/policy");
    std::fs::create_dir_all(&policy).unwrap();
    std::fs::create_dir_all(archive.join("cut/demos")).unwrap();
    std::fs::write(
        archive.join("variants.txt"),
        "# comment\ncut -s policy.epochs=100\ngone -s policy.epochs=5\nearly -s policy.epochs=7\n",
    )
    .unwrap();
    // `early` was taken back during its demos: no evaluation to report, and the others are filed all the same.
    std::fs::create_dir_all(archive.join("early/demos")).unwrap();
    std::fs::write(archive.join("early/run.toml"), "tasks = [\"dial-turn\"]\n").unwrap();
    std::fs::write(archive.join("cut/run.toml"), "tasks = [\"dial-turn\"]\n").unwrap();
    std::fs::write(archive.join("cut/demos/dial-turn.json"), "{}").unwrap();
    let evals: String = [(10, 0.1), (20, 0.5), (30, 0.3)]
        .iter()
        .map(|(e, r)| format!("{{\"epoch\":{e},\"success_rate\":{r}}}\n"))
        .collect();
    std::fs::write(policy.join("eval.jsonl"), &evals).unwrap();
    std::fs::write(policy.join("metrics.jsonl"), "{\"epoch\":1,\"loss\":0.5}\n").unwrap();
    std::fs::write(policy.join("last.safetensors"), "checkpoint").unwrap();
    std::fs::write(
        archive.join("cut.log"),
        "demos: 25 of 25 kept\nFinished tracing f for jit in 0.1 sec\nFinished XLA compilation of jit(g) in 0.5 sec\n\
         Finished XLA compilation of jit(train_step_loss) in 57.3 sec\n",
    )
    .unwrap();
    let tgz = dir.join("runs.tgz");
    let o = Command::new("tar").arg("-C").arg(&archive).arg("-czf").arg(&tgz).arg(".").output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let docs = dir.join("docs");
    let o = script("gpu-variants.sh").arg(&tgz).arg("CPU test").env("DOCS", &docs).env("AFRO", AFRO).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("cut: unfinished, 3 evaluations filed"), "{}", text(&o));
    assert!(text(&o).contains("gone: nothing came back"), "{}", text(&o));
    assert!(text(&o).contains("early: unfinished, 0 evaluations filed"), "{}", text(&o));
    let filed = docs.join("cut/dial-turn/dp3/seed0/policy");
    assert_eq!(std::fs::read_to_string(filed.join("eval.jsonl")).unwrap(), evals);
    assert!(filed.join("metrics.jsonl.gz").is_file() && !filed.join("metrics.jsonl").exists());
    assert!(!filed.join("last.safetensors").exists(), "no checkpoint is filed");
    assert!(docs.join("cut/run.toml").is_file() && docs.join("cut/demos/dial-turn.json").is_file());
    assert_eq!(std::fs::read_to_string(docs.join("cut/machine.txt")).unwrap().trim(), "CPU test");
    let log = Command::new("gzip").arg("-dc").arg(docs.join("cut/logs/cut.log.gz")).output().unwrap();
    let log = String::from_utf8_lossy(&log.stdout);
    assert!(log.contains("demos: 25 of 25 kept") && log.contains("train_step_loss) in 57.3 sec"), "{log}");
    assert!(!log.contains("Finished tracing") && !log.contains("in 0.5 sec"), "{log}");
    // Best 50 %; top-3 the mean of all three, (50 + 30 + 10) / 3; top-5 the same over the three there are,
    // marked. The variant's own report (afro report on a run without summary.json) marks it unfinished too.
    let table = std::fs::read_to_string(docs.join("variants.md")).unwrap();
    assert!(table.contains("| cut | `-s policy.epochs=100` | dp3 | 3 (unfinished) | 50 | 30.0 | 30.0* |"), "{table}");
    let report = std::fs::read_to_string(docs.join("cut/report.md")).unwrap();
    assert!(report.contains("| dial-turn | dp3 | 0 | 3 (unfinished) | 50.0 | 30.0 | 30.0 |"), "{report}");
    assert!(!table.contains("| gone |") && !table.contains("| early |"), "{table}");
    let _ = std::fs::remove_dir_all(dir);
}

/// `device-gpu.sh stop METHOD` ends that method's processes and no other (nor the shell that runs it, whose own
/// command line names the method too).
#[test]
fn stop_ends_the_named_methods_processes_only() {
    let dir = common::scratch("campaign", "stop");
    // Processes whose command lines read like the protocol's in RUNS (`-s out="RUNS"`, then the method), and
    // the same of another runs folder (another protocol on the machine, or another test), which stays.
    let runs = dir.join("runs").display().to_string();
    let out_of = |runs: &str| format!("out=\"{runs}\"");
    let sleeper = |out: &str, tail: &[&str]| {
        let mut c = Command::new("python3");
        c.args(["-c", "import time; time.sleep(120)", "afro"]).args(tail.iter().map(|t| t.replace("OUT", out)));
        c.spawn().unwrap()
    };
    let pretrain = |out: &str, method: &str| sleeper(out, &["pretrain", "-s", "OUT", "--quiet", "--method", method]);
    let other = format!("{runs}-other");
    let mut baseline = pretrain(&out_of(&runs), "dynamo3d");
    let mut afro = pretrain(&out_of(&runs), "afro");
    let mut elsewhere = pretrain(&out_of(&other), "dynamo3d");
    // DP3 is the protocol's `afro run` over DP3 alone (its `methods` last), not a variant's run of DP3.
    let mut dp3 = sleeper(&out_of(&runs), &["run", "cfg.toml", "-s", "OUT", "-s", "methods=[\"dp3\"]"]);
    let variant = ["run", "cfg.toml", "-s", "methods=[\"dp3\"]", "-s", "OUT", "-s", "policy.epochs=3"];
    let mut variant = sleeper(&out_of(&format!("{runs}/v")), &variant);
    // A pretraining with a time limit: its method is not the command line's last word everywhere.
    let mut limited = sleeper(&out_of(&runs), &["pretrain", "-s", "OUT", "--method", "pointdif", "--max-seconds", "9"]);
    std::thread::sleep(std::time::Duration::from_millis(300));
    let stop = |methods: &[&str]| {
        let mut c = device_gpu(&dir, &[&["stop"], methods].concat());
        let o = c.env("RUNS", &runs).output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
        text(&o)
    };
    let said = stop(&["dynamo3d", "point-mae"]);
    assert!(said.contains(&format!("stopped dynamo3d ({})", baseline.id())), "{said}");
    assert!(said.contains("no point-mae process"), "{said}");
    assert!(!baseline.wait().unwrap().success(), "dynamo3d was ended by a signal");
    let said = stop(&["dp3", "pointdif"]);
    assert!(said.contains(&format!("stopped dp3 ({})", dp3.id())), "{said}");
    assert!(said.contains(&format!("stopped pointdif ({})", limited.id())), "{said}");
    assert!(!dp3.wait().unwrap().success() && !limited.wait().unwrap().success());
    for p in [&mut afro, &mut elsewhere, &mut variant] {
        assert!(p.try_wait().unwrap().is_none(), "afro, the other folder's dynamo3d and the variant run on");
        p.kill().unwrap();
        let _ = p.wait();
    }
    let _ = std::fs::remove_dir_all(dir);
}

/// The device's archives come in parts spread over several carried folders; setup joins them by the parts' names
/// (not the folders') and checks the result against the checksum `pack` wrote, naming what is missing.
#[test]
fn setup_joins_an_archives_parts_by_name_and_names_a_missing_one() {
    let dir = common::scratch("campaign", "parts");
    let whole: Vec<u8> = (0..30_000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    std::fs::write(dir.join("core.tar.xz"), &whole).unwrap();
    record_checksums(&dir, &dir, &["core.tar.xz"]);
    // Parts 00, 01, 02 carried in folders whose order is not theirs.
    for (part, folder) in [(0, "p3"), (1, "p0"), (2, "p1")] {
        let d = dir.join(format!(".device-{folder}"));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(format!("xzpart0{part}")), &whole[part * 10_000..(part + 1) * 10_000]).unwrap();
    }
    let join = || device_gpu(&dir, &["join", "core", "xzpart", "joined"]).output().unwrap();
    let o = join();
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(std::fs::read(dir.join("joined")).unwrap(), whole);

    std::fs::remove_file(dir.join(".device-p0/xzpart01")).unwrap();
    let o = join();
    assert!(!o.status.success(), "a missing part must fail: {}", text(&o));
    let msg = text(&o);
    assert!(msg.contains("xzpart00") && msg.contains("xzpart02") && !msg.contains("xzpart01"), "{msg}");
    assert!(msg.contains("parts.sha256"), "{msg}");
}

/// A Warp kernel cache is cut to what a GPU loads (CUBIN and metadata) whether it is given as the cache or as
/// its version folder: module folders are found as folders (their files are also named `wp_*`).
#[test]
fn trimming_a_kernel_cache_keeps_the_cubin_modules_from_either_level() {
    for level in ["", "1.18.0"] {
        let dir = common::scratch("campaign", &format!("trim{}", level.len()));
        let version = dir.join("1.18.0");
        let gpu = version.join("wp_render_1c3b_50939fb");
        let cpu = version.join("wp_render_1c3b_bee9d88");
        for d in [&gpu, &cpu, &gpu.join("lto")] {
            std::fs::create_dir_all(d).unwrap();
        }
        for f in [gpu.join("wp_render_1c3b_50939fb.sm90.cubin"), gpu.join("wp_render_1c3b_50939fb.meta")] {
            std::fs::write(f, b"kept").unwrap();
        }
        for f in [gpu.join("wp_render_1c3b_50939fb.cu"), cpu.join("wp_render_1c3b_bee9d88.o"), cpu.join("a.meta")] {
            std::fs::write(f, b"dropped").unwrap();
        }
        let o = device_gpu(&dir, &["trim", dir.join(level).to_str().unwrap()]).output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
        let mut left: Vec<String> =
            walk(&version).iter().map(|p| p.strip_prefix(&version).unwrap().display().to_string()).collect();
        left.sort();
        assert_eq!(
            left,
            [
                "wp_render_1c3b_50939fb/wp_render_1c3b_50939fb.meta",
                "wp_render_1c3b_50939fb/wp_render_1c3b_50939fb.sm90.cubin"
            ],
            "from level `{level}`"
        );
        let _ = std::fs::remove_dir_all(dir);
    }
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// `n` bytes that look random (xz archives do not compress further), different for each `salt`.
fn noise(n: u32, salt: u32) -> Vec<u8> {
    (0..n).map(|i| ((i ^ salt).wrapping_mul(2_654_435_761) >> 11) as u8).collect()
}

/// The core and extra archives as an earlier pack left them in `dir`: one part each in `.device-p0`, their
/// checksums in `.device/parts.sha256`; returns the (removed) stage folder `repart` joins them into.
fn packed_in_one_part(dir: &Path, core: &[u8], extra: &[u8]) -> PathBuf {
    let stage = dir.join("stage");
    std::fs::create_dir_all(&stage).unwrap();
    std::fs::write(stage.join("core.tar.xz"), core).unwrap();
    std::fs::write(stage.join("extra.tar.xz"), extra).unwrap();
    record_checksums(dir, &stage, &["core.tar.xz", "extra.tar.xz"]);
    std::fs::create_dir_all(dir.join(".device-p0")).unwrap();
    std::fs::write(dir.join(".device-p0/xzpart00"), core).unwrap();
    std::fs::write(dir.join(".device-p0/extrapart00"), extra).unwrap();
    std::fs::remove_dir_all(&stage).unwrap();
    stage
}

/// `pack`/`repart` cut the archives into parts that each fit one call beside the working tree, spread over as
/// few folders as first fit gives, and the parts join back into the archives, checked.
#[test]
fn repart_cuts_the_archives_to_fit_a_call_beside_the_tree_and_they_join_back() {
    let dir = common::scratch("campaign", "repart");
    let (core, extra) = (noise(3_000, 1), noise(2_300, 2));
    let stage = packed_in_one_part(&dir, &core, &extra);
    // A call of 2,500 bytes beside a tree of 500: parts of at most 2,000 bytes.
    let repart = |tree: &str| {
        let mut c = device_gpu(&dir, &["repart"]);
        c.env("STAGE", &stage).env("CALL_BYTES", "2500").env("TREE_BYTES", tree).output().unwrap()
    };
    let o = repart("500");
    assert!(o.status.success(), "{}", text(&o));
    let mut folders: Vec<(String, u64)> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with(".device-p"))
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                walk(&p).iter().map(|f| f.metadata().unwrap().len()).sum(),
            )
        })
        .collect();
    folders.sort();
    // 5,300 bytes in parts of 2,000 and 1,000 (core) and 2,000 and 300 (extra): first fit, largest first, gives
    // two folders of 2,000 and one of 1,300.
    let want = [(".device-p0", 2000), (".device-p1", 2000), (".device-p2", 1300)].map(|(f, n)| (f.to_string(), n));
    assert_eq!(folders, want, "{}", text(&o));
    for (name, prefix, want) in [("core", "xzpart", &core), ("extra", "extrapart", &extra)] {
        let o = device_gpu(&dir, &["join", name, prefix, "joined"]).output().unwrap();
        assert!(o.status.success(), "{name}: {}", text(&o));
        assert_eq!(&std::fs::read(dir.join("joined")).unwrap(), want, "{name}");
    }
    // A tree that leaves no room is refused with its size.
    let o = repart("2600");
    assert!(!o.status.success() && text(&o).contains("the working tree (2600 bytes) leaves no room"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(dir);
}

/// `fit` moves what of `.device` does not fit one call beside the tree into part folders, largest first, cutting
/// a file larger than a call (an XLA cache) into checked pieces that join back; `repart` then brings the moved
/// files back into `.device` before it makes the part folders anew, keeping the pieces' checksum.
#[test]
fn fit_moves_what_does_not_fit_a_call_into_part_folders_and_cut_files_join_back() {
    let dir = common::scratch("campaign", "fit");
    let (core, extra, wheel, cache) = (noise(1_200, 1), noise(600, 2), noise(1_500, 3), noise(5_000, 4));
    let stage = packed_in_one_part(&dir, &core, &extra);
    std::fs::write(dir.join(".device/afro-0.1.0-cp311-abi3-manylinux_2_34_x86_64.whl"), &wheel).unwrap();
    std::fs::write(dir.join(".device/jax-cache-h200.tar.xz"), &cache).unwrap();
    // A call of 2,500 bytes beside a tree of 500: 2,000 bytes a folder.
    let run = |args: &[&str]| {
        let mut c = device_gpu(&dir, args);
        c.env("STAGE", &stage).env("CALL_BYTES", "2500").env("TREE_BYTES", "500").output().unwrap()
    };
    let folder_bytes = |name: &str| -> u64 { walk(&dir.join(name)).iter().map(|f| f.metadata().unwrap().len()).sum() };
    let o = run(&["fit"]);
    assert!(o.status.success(), "{}", text(&o));
    // The cache (5,000) is cut into 2,000 + 2,000 + 1,000; the two full pieces take a new folder each (p0 holds
    // 1,800 of parts), the wheel a third; .device keeps the last piece and the checksums, within 2,000.
    assert!(!dir.join(".device/jax-cache-h200.tar.xz").exists());
    for d in [".device-p1", ".device-p2", ".device-p3"] {
        assert!(dir.join(d).is_dir(), "{d}: {}", text(&o));
    }
    assert!(!dir.join(".device-p4").exists(), "{}", text(&o));
    assert!(dir.join(".device-p3/afro-0.1.0-cp311-abi3-manylinux_2_34_x86_64.whl").is_file(), "{}", text(&o));
    assert_eq!(folder_bytes(".device-p0"), 1_800);
    for d in [".device-p0", ".device-p1", ".device-p2", ".device-p3", ".device"] {
        assert!(folder_bytes(d) <= 2_000, "{d} holds {} bytes: {}", folder_bytes(d), text(&o));
    }
    assert!(
        text(&o).contains("carry, one call each: .device-p0 .device-p1 .device-p2 .device-p3 then .device"),
        "{}",
        text(&o)
    );
    let joins_to = |name: &str, prefix: &str, want: &[u8]| {
        let o = run(&["join", name, prefix, "joined"]);
        assert!(o.status.success(), "{name}: {}", text(&o));
        assert_eq!(std::fs::read(dir.join("joined")).unwrap(), want, "{name}");
    };
    joins_to("jax-cache-h200", "jax-cache-h200.tar.xz.part", &cache);
    // A newer cache of the same name cut again replaces the old pieces and their checksum.
    let newer = noise(4_500, 5);
    std::fs::write(dir.join(".device/jax-cache-h200.tar.xz"), &newer).unwrap();
    let o = run(&["fit"]);
    assert!(o.status.success(), "{}", text(&o));
    let sums = std::fs::read_to_string(dir.join(".device/parts.sha256")).unwrap();
    assert_eq!(sums.matches(" jax-cache-h200.tar.xz\n").count(), 1, "{sums}");
    let pieces: Vec<PathBuf> =
        walk(&dir).into_iter().filter(|p| p.to_string_lossy().contains("jax-cache-h200.tar.xz.part")).collect();
    assert_eq!(pieces.len(), 3, "{pieces:?}");
    joins_to("jax-cache-h200", "jax-cache-h200.tar.xz.part", &newer);
    // Any file is cut, an archive or not, and joins back by its whole name.
    let recording = noise(2_100, 6);
    std::fs::write(dir.join(".device/blocks.mcap"), &recording).unwrap();
    let o = run(&["fit"]);
    assert!(o.status.success() && text(&o).contains("cut blocks.mcap (2100 bytes)"), "{}", text(&o));
    joins_to("blocks.mcap", "blocks.mcap.part", &recording);
    let cache = newer;
    // A newer wheel moves whole as the first did; the older copy in its part folder goes, or setup would find
    // two wheels of one name.
    let newer_wheel = noise(1_400, 8);
    std::fs::write(dir.join(".device/afro-0.1.0-cp311-abi3-manylinux_2_34_x86_64.whl"), &newer_wheel).unwrap();
    let o = run(&["fit"]);
    assert!(o.status.success(), "{}", text(&o));
    let wheels: Vec<PathBuf> = walk(&dir).into_iter().filter(|p| p.to_string_lossy().ends_with(".whl")).collect();
    assert_eq!(wheels.len(), 1, "{wheels:?}");
    assert_eq!(std::fs::read(&wheels[0]).unwrap(), newer_wheel);
    let wheel = newer_wheel;

    // repart: what fit moved comes back into .device whole (the pieces joined, their checksums gone, for fit to
    // cut anew), and the parts rejoin.
    let o = run(&["repart"]);
    assert!(o.status.success(), "{}", text(&o));
    for (name, want) in [
        ("afro-0.1.0-cp311-abi3-manylinux_2_34_x86_64.whl", &wheel),
        ("jax-cache-h200.tar.xz", &cache),
        ("blocks.mcap", &recording),
    ] {
        assert_eq!(&std::fs::read(dir.join(".device").join(name)).unwrap(), want, "{name}");
    }
    assert!(walk(&dir).iter().all(|p| !p.to_string_lossy().contains(".part0")), "{:?}", walk(&dir));
    let sums = std::fs::read_to_string(dir.join(".device/parts.sha256")).unwrap();
    assert_eq!(sums.lines().count(), 2, "{sums}");
    joins_to("core", "xzpart", &core);
    joins_to("extra", "extrapart", &extra);
    // A stale piece is not joined into a wrong file: repart stops naming it and keeps the pieces.
    std::fs::write(dir.join(".device/blocks.mcap"), &recording).unwrap();
    assert!(run(&["fit"]).status.success());
    let piece = walk(&dir).into_iter().find(|p| p.to_string_lossy().ends_with("blocks.mcap.part00")).unwrap();
    std::fs::write(&piece, noise(2_000, 7)).unwrap();
    let o = run(&["repart"]);
    assert!(!o.status.success() && text(&o).contains("blocks.mcap"), "{}", text(&o));
    assert!(!dir.join(".device/blocks.mcap").exists(), "{}", text(&o));
    assert!(dir.join(".device/blocks.mcap.part00").is_file(), "{:?}", walk(&dir));
    let _ = std::fs::remove_dir_all(dir);
}

/// `device-gpu.sh slim` leaves docs/ but docs/results/ and docs/experts/ out of the checkout (git's sparse checkout: nothing
/// changes in git, the campaign still finds the filed tasks), the tree it reports and `fit` sizes parts by counts
/// only what is left, and `full` brings every file back.
#[test]
fn slim_leaves_the_filed_docs_but_the_results_out_of_the_tree_and_full_restores_them() {
    let dir = common::scratch("campaign", "slim");
    let git = |args: &[&str]| {
        let o = Command::new("git").args(args).current_dir(&dir).output().unwrap();
        assert!(o.status.success(), "git {args:?}: {}", text(&o));
        String::from_utf8(o.stdout).unwrap()
    };
    git(&["init", "-q"]);
    let files: [(&str, usize); 5] = [
        ("src.txt", 5),
        ("docs/results/dial-turn/summary.json", 10),
        ("docs/experts/adroit-door/expert.safetensors", 7),
        ("docs/results-variants/a.bin", 1_000),
        ("docs/b.md", 200),
    ];
    for (name, size) in files {
        let path = dir.join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, vec![b'x'; size]).unwrap();
    }
    git(&["add", "."]);
    git(&["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "tree"]);
    let o = device_gpu(&dir, &["slim"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("the working tree is 22 bytes"), "{}", text(&o));
    for kept in ["src.txt", "docs/results/dial-turn/summary.json", "docs/experts/adroit-door/expert.safetensors"] {
        assert!(dir.join(kept).is_file(), "{kept}");
    }
    assert!(!dir.join("docs/results-variants/a.bin").exists() && !dir.join("docs/b.md").exists());
    assert_eq!(git(&["status", "--porcelain"]), "", "git sees no change");
    let o = device_gpu(&dir, &["full"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("the working tree is 1222 bytes"), "{}", text(&o));
    for (name, size) in files {
        assert_eq!(std::fs::metadata(dir.join(name)).unwrap().len(), size as u64, "{name}");
    }
}

/// `EX=.device-experts-NAME experts-start TASK` trains that task's expert in its own folder (here the pen with a
/// normal policy, a few hundred env steps on the CPU), beside the default folder's runs, and `experts-wait` with
/// the same EX returns that folder's run for the next machine to resume.
#[test]
fn an_expert_folder_of_its_own_trains_and_comes_back_apart_from_the_default_one() {
    let dir = common::scratch("campaign", "experts-folder");
    let bin = device_python(&dir);
    // The device runs in the checkout, where `afro expert train` finds configs/experts/.
    std::os::unix::fs::symlink(Path::new(ROOT).join("configs"), dir.join("configs")).unwrap();
    let sets = "ppo.num_timesteps=80 ppo.num_envs=4 ppo.episode_length=20 ppo.unroll_length=5 ppo.batch_size=4 \
                ppo.num_minibatches=2 ppo.num_updates_per_batch=1 ppo.num_evals=2 ppo.num_eval_envs=4 \
                ppo.policy_hidden=[16] ppo.value_hidden=[16] ppo.init_action_std=0.3";
    let mut c = device_gpu(&dir, &["experts-start", "adroit-pen"]);
    c.env("EX", ".device-experts-quiet").env("SETS", sets).env("NO_EVAL", "1").env("BUDGET", "600");
    with_path(&mut c, &bin);
    let o = c.output().unwrap();
    assert!(o.status.success() && text(&o).contains("started adroit-pen"), "{}", text(&o));
    let mut c = device_gpu(&dir, &["experts-wait", "600"]);
    c.env("EX", ".device-experts-quiet");
    with_path(&mut c, &bin);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let run = dir.join(".device-experts-quiet/adroit-pen");
    assert!(run.join("expert.safetensors").is_file(), "{}", text(&o));
    assert!(std::fs::read_to_string(run.join("config.toml")).unwrap().contains("init_action_std = 0.3"));
    assert!(!dir.join(".device-experts/adroit-pen").exists(), "the default folder is left alone");
    assert!(dir.join("out/adroit-pen.tar").is_file() && dir.join("out/adroit-pen.log").is_file(), "{}", text(&o));
    let listed = Command::new("tar").arg("-tf").arg(dir.join("out/adroit-pen.tar")).output().unwrap();
    assert!(text(&listed).contains("adroit-pen/expert.safetensors"), "{}", text(&listed));
    // `expert-carry` packs the run, as filed under docs/experts/, into the folder setup resumes that EX from.
    let o = device_gpu(&dir, &["expert-carry", run.to_str().unwrap(), "quiet"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let listed = Command::new("tar").arg("-tf").arg(dir.join(".device/experts-quiet/adroit-pen.tar")).output().unwrap();
    for f in ["adroit-pen/expert.safetensors", "adroit-pen/config.toml", "adroit-pen/curve.jsonl"] {
        assert!(text(&listed).contains(f), "{f}: {}", text(&listed));
    }
    let o = device_gpu(&dir, &["expert-carry", dir.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success() && text(&o).contains("has no expert.safetensors"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A protocol longer than one machine's lease, in two pieces. On the first machine DP3 finishes while AFRO's
/// pretraining stops at `PRETRAIN_SECONDS` (saved, no policy); DP3 is filed, `protocol-return` sends the
/// pretraining's folder and the demos back in checked pieces, `protocol-carry` joins them into `.device/`, and on
/// the next machine (`resume`, as `setup` does) the pretraining resumes where it stopped with `DP3=0`, its policy
/// follows, and the filing adds AFRO beside the DP3 filed from the first machine.
#[test]
fn a_protocol_resumes_on_the_next_machine_and_is_filed_beside_its_first_piece() {
    use afro_training::checkpoint::Checkpoint;
    let dir = common::scratch("campaign", "pieces");
    let bin = device_python(&dir);
    let tiny = std::fs::read_to_string(tiny_dial_turn_config(&dir)).unwrap();
    // The demos as the first machine made them (in the runs folder, not a `[datasets]` file), and two
    // pretraining epochs so that stopping after the first leaves it unfinished.
    let datasets = tiny.find("[datasets]").unwrap();
    let tiny = format!("{}{}", &tiny[..datasets], &tiny[tiny.find("[demos]").unwrap()..])
        .replace("[demos]\n", "[demos]\nepisodes = 3\n")
        .replace("[pretrain]\nepochs = 1", "[pretrain]\nepochs = 2");
    let config = dir.join("pieces.toml");
    std::fs::write(&config, tiny).unwrap();
    let (first, next) = (dir.join("first"), dir.join("next"));
    std::fs::create_dir_all(first.join("runs/demos")).unwrap();
    std::fs::copy(dir.join("dial-turn.mcap"), first.join("runs/demos/dial-turn.mcap")).unwrap();
    std::fs::create_dir_all(&next).unwrap();
    let read = |p: &Path| std::fs::read_to_string(p).unwrap_or_else(|e| format!("{}: {e}", p.display()));
    let protocol = |runs: &Path, envs: &[(&str, &str)]| {
        let log = std::fs::File::create(runs.join("protocol.log")).unwrap();
        let mut c = script("device-protocol.sh");
        c.arg("dial-turn").arg(runs).env("CONFIG", &config).env("PRETRAINED", "afro");
        c.envs(envs.iter().copied()).stdout(log.try_clone().unwrap()).stderr(log);
        with_path(&mut c, &bin);
        let status = c.status().unwrap();
        let logs = ["protocol.log", "dp3.log", "afro.log", "report.log"].map(|l| read(&runs.join(l))).join("\n");
        assert!(status.success(), "{logs}");
        logs
    };
    let device = |at: &Path, args: &[&str], envs: &[(&str, &Path)]| {
        let mut c = device_gpu(at, args);
        c.envs(envs.iter().copied());
        with_path(&mut c, &bin);
        c.output().unwrap()
    };
    let results = dir.join("results");
    let file = |tgz: &Path, machine: &str| {
        let mut c = script("gpu-results.sh");
        c.arg(tgz).arg(machine).env("DOCS", &results).env("AFRO", AFRO);
        with_path(&mut c, &bin);
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
        text(&o)
    };

    // The first machine: DP3 whole, AFRO's pretraining one epoch of two.
    let runs = first.join("runs");
    let logs = protocol(&runs, &[("PRETRAIN_SECONDS", "0")]);
    assert!(logs.contains("afro: pretraining stopped at its time limit (resumable)"), "{logs}");
    assert!(!logs.contains("afro: policy") && logs.contains("dp3 done (exit 0)"), "{logs}");
    assert!(logs.contains("report (exit 0)") && read(&runs.join("afro.log")).contains("resumes"), "{logs}");
    let pretrain = Path::new("dial-turn/pretrain-afro/seed0");
    let meta = Checkpoint::read_meta(&runs.join(pretrain).join("last.safetensors")).unwrap();
    assert_eq!((meta.epoch, meta.extra.get("done").map(String::as_str)), (1, Some("false")));
    let log_before = read(&runs.join(pretrain).join("metrics.jsonl"));
    let records_before = log_before.lines().count();
    let out = first.join("out");
    let o = device(&first, &["protocol-wait", "0"], &[("RUNS", &runs), ("OUT", &out)]);
    assert!(o.status.success(), "{}", text(&o));
    file(&out.join("runs.tgz"), "CPU test, first machine");
    assert!(results.join("dial-turn/dp3/seed0/summary.json").is_file());
    // The unfinished pretraining is filed with its log so far but no encoder: it is not the pretrained one.
    let filed_pretrain = results.join("dial-turn").join(pretrain.strip_prefix("dial-turn").unwrap());
    assert!(filed_pretrain.join("metrics.jsonl.gz").is_file() && !filed_pretrain.join("encoder.safetensors").exists());

    // What goes back, each in a call of its own, in pieces with their checksum; a method with nothing is named.
    let back = |what: &str| {
        let got = dir.join(format!("back-{what}"));
        let o = device(&first, &["protocol-return", what], &[("RUNS", &runs), ("OUT", &got)]);
        assert!(o.status.success(), "{}", text(&o));
        got
    };
    // Pieces of a quarter of the checkpoint (xz shrinks floats little): several to join.
    let quarter = std::fs::metadata(runs.join(pretrain).join("last.safetensors")).unwrap().len() / 4;
    let mut c = device_gpu(&first, &["protocol-return", "pretrain"]);
    c.env("RUNS", &runs).env("OUT", dir.join("back-pretrain")).env("PIECE_BYTES", quarter.to_string());
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let pieces = std::fs::read_dir(dir.join("back-pretrain"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("resume-pretrain.tar.xz.part"))
        .count();
    assert!(pieces >= 2, "{}", text(&o));
    assert!(text(&o).contains("last.safetensors") && !text(&o).contains("best.safetensors"), "{}", text(&o));
    let demos = back("demos");
    let o = device(&first, &["protocol-return", "pretrain", "dynamo3d"], &[("RUNS", &runs), ("OUT", &dir)]);
    assert!(!o.status.success() && text(&o).contains("nothing to return"), "{}", text(&o));

    // Here: joined and checked into .device/ (a damaged piece is refused by name), then unpacked on the next
    // machine as its setup does.
    let bad = dir.join("back-bad");
    assert!(Command::new("cp").arg("-r").arg(&demos).arg(&bad).status().unwrap().success());
    std::fs::write(bad.join("resume-demos.tar.xz.part00"), "not the demos").unwrap();
    let o = device(&next, &["protocol-carry", bad.to_str().unwrap()], &[]);
    assert!(!o.status.success() && text(&o).contains("do not match its checksum"), "{}", text(&o));
    let pieces_dir = dir.join("back-pretrain");
    let o = device(&next, &["protocol-carry", pieces_dir.to_str().unwrap(), demos.to_str().unwrap()], &[]);
    assert!(o.status.success(), "{}", text(&o));
    let carried = [".device/resume-pretrain.tar.xz", ".device/resume-demos.tar.xz"];
    assert!(carried.iter().all(|f| next.join(f).is_file()), "{}", text(&o));
    // Larger than a call beside the tree, the checkpoint's archive is cut by `fit` and joined as setup does.
    let archive = next.join(".device/resume-pretrain.tar.xz");
    let whole = std::fs::read(&archive).unwrap();
    std::fs::write(next.join(".device/parts.sha256"), "").unwrap();
    let mut c = device_gpu(&next, &["fit"]);
    let room = (whole.len() / 2 + 1).to_string();
    c.env("CALL_BYTES", &room).env("TREE_BYTES", "0");
    let o = c.output().unwrap();
    assert!(o.status.success() && text(&o).contains("cut resume-pretrain.tar.xz"), "{}", text(&o));
    assert!(!archive.exists());
    std::fs::create_dir_all(next.join(".device-joined")).unwrap();
    let name = "resume-pretrain.tar.xz";
    let joined = format!(".device-joined/{name}");
    let o = device(&next, &["join", name, &format!("{name}.part"), &joined], &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(std::fs::read(next.join(&joined)).unwrap(), whole);
    // Carried again (a later machine's return of the same name), it replaces the pieces `fit` cut, and a
    // whole copy `fit` moved into a part folder: setup would unpack every copy it finds.
    let parts = next.join(".device-p9");
    std::fs::create_dir_all(&parts).unwrap();
    std::fs::write(parts.join("resume-demos.tar.xz"), "an older carry").unwrap();
    let o = device(&next, &["protocol-carry", pieces_dir.to_str().unwrap(), demos.to_str().unwrap()], &[]);
    assert!(o.status.success(), "{}", text(&o));
    let left = |name: &str| walk(&next).iter().filter(|p| p.to_string_lossy().contains(name)).count();
    assert_eq!((left("resume-pretrain.tar.xz"), left("resume-demos.tar.xz")), (2, 1), "{:?}", walk(&next));
    let runs = next.join("runs");
    let o = device(&next, &["resume"], &[("RUNS", &runs)]);
    assert!(o.status.success() && text(&o).contains("protocol state from"), "{}", text(&o));
    assert!(runs.join("demos/dial-turn.mcap").is_file() && runs.join(pretrain).join("last.safetensors").is_file());
    assert!(!runs.join(pretrain).join("best.safetensors").exists());

    // The next machine: DP3 left out, AFRO's pretraining goes on from its first epoch, then its policy.
    let logs = protocol(&runs, &[("DP3", "0")]);
    assert!(logs.contains("dp3 left out") && logs.contains("afro done (exit 0)"), "{logs}");
    assert!(logs.contains("report (exit 0)") && !runs.join("dial-turn/dp3").exists(), "{logs}");
    let meta = Checkpoint::read_meta(&runs.join(pretrain).join("last.safetensors")).unwrap();
    assert_eq!((meta.epoch, meta.extra.get("done").map(String::as_str)), (2, Some("true")));
    // The first epoch's records are the first machine's, as written there (their measured rates differ in a
    // run that trains it again): only the second epoch was trained here.
    let log = read(&runs.join(pretrain).join("metrics.jsonl"));
    assert!(log.starts_with(&log_before) && log.len() > log_before.len(), "{log_before}\n---\n{log}");
    let records: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(records[records_before..].iter().all(|r| r["epoch"] == 1), "{records:?}");
    let out = next.join("out");
    let o = device(&next, &["protocol-wait", "0"], &[("RUNS", &runs), ("OUT", &out)]);
    assert!(o.status.success(), "{}", text(&o));
    let said = file(&out.join("runs.tgz"), "CPU test, next machine");
    assert!(said.contains("beside dp3/seed0 filed before"), "{said}");
    let task = results.join("dial-turn");
    for method in ["afro", "dp3"] {
        let evals = afro_training::policy::read_evaluations(&task.join(method).join("seed0/policy/eval.jsonl"));
        assert_eq!(evals.unwrap().len(), 2, "{method}");
    }
    assert_eq!(read(&task.join("machine.txt")).trim(), "CPU test, first machine");
    assert_eq!(read(&task.join("machine-afro.txt")).trim(), "CPU test, next machine");
    assert!(read(&task.join("logs-afro/protocol.log")).contains("dp3 left out"));
    let report = read(&results.join("report.md"));
    assert!(report.contains("| afro |") && report.contains("| dp3 |"), "{report}");
    // The first piece filed again leaves the finished pretraining as it is.
    assert!(filed_pretrain.join("encoder.safetensors").is_file());
    let said = file(&first.join("out/runs.tgz"), "CPU test, first machine again");
    assert!(said.contains("pretrain-afro/seed0 kept as filed"), "{said}");
    assert!(filed_pretrain.join("encoder.safetensors").is_file() && task.join("afro/seed0/summary.json").is_file());
    let _ = std::fs::remove_dir_all(dir);
}

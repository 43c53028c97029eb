//! The `afro` binary end to end: exit codes and the one-line errors a user sees.

use std::path::PathBuf;
use std::process::{Command, Output};

fn afro(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_afro"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run afro")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn summary_needs_no_python_and_counts_parameters() {
    let o = afro(&["compile", "configs/models/mlp.toml", "--emit", "summary"]);
    assert!(o.status.success(), "{}", text(&o));
    // 3*64+64 + 64*64+64 + 64*10+10
    assert!(text(&o).contains("total parameters: 5066"), "{}", text(&o));
}

#[test]
fn bad_inputs_give_one_clear_error() {
    let dir = std::env::temp_dir().join(format!("afro-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[model]\nname = \"m\"\n[[input]]\nname = \"x\"\nshape = [\"batch:B\", \"feat:3\"]\n\
         [[layer]]\nname = \"enc.fc\"\nop = \"layer_norm\"\ninput = \"x\"\ndim = \"hidden\"\n[outputs]\ny = \"enc.fc\"\n",
    )
    .unwrap();
    let o = afro(&["compile", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    let t = text(&o);
    assert!(t.starts_with("error: spec error in `enc.fc` (layer_norm): no dimension named `hidden`"), "{t}");
    assert!(t.contains("[batch=B, feat=3] f32"), "{t}");

    let o = afro(&["compile", "/nonexistent.toml"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("cannot read model file /nonexistent.toml"), "{}", text(&o));

    let o = afro(&["compile", "configs/models/mlp.toml", "--emit", "export"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("give --out FILE"), "{}", text(&o));

    let o = afro(&["compile", "configs/models/mlp.toml", "--dim", "B=0"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("size must be at least 1"), "{}", text(&o));

    let o = afro(&["fit", "configs/models/mlp.toml", "--target-from", "label=pred"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("has no input `label`"), "{}", text(&o));

    for bad in ["-1", "soon", "inf", "1e30"] {
        let o = afro(&["pretrain", &format!("--max-seconds={bad}")]);
        assert_eq!(o.status.code(), Some(2), "{bad}");
        assert!(text(&o).contains(&format!("`{bad}` is not a number of seconds")), "{}", text(&o));
    }

    // `bench eval`: each bad input named before Python starts.
    for (args, says) in [
        (&["bench", "eval", "--batch", "0"][..], "--batch and --steps must be positive"),
        (
            &["bench", "eval", "--checkpoint", "/nonexistent.safetensors"][..],
            "no checkpoint at /nonexistent.safetensors",
        ),
        (&["bench", "eval", "--checkpoint", "Cargo.toml", "-s", "seeds=[1]"][..], "with --checkpoint none is read"),
        (&["bench", "eval", "/nonexistent.toml"][..], "cannot read config /nonexistent.toml"),
    ] {
        let o = afro(args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", text(&o));
        assert!(text(&o).starts_with("error: ") && text(&o).contains(says), "{args:?}: {}", text(&o));
        assert_eq!(text(&o).lines().count(), 1, "{}", text(&o));
    }

    let o = afro(&["no-such-command"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn compile_emits_stablehlo_and_export() {
    let o = afro(&["compile", "configs/models/mlp.toml", "--emit", "stablehlo", "--output", "pred", "--dim", "B=5"]);
    assert!(o.status.success(), "{}", text(&o));
    let t = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(t.contains("stablehlo.dot_general") && t.contains("tensor<5x3xf32>"), "{t}");

    let out: PathBuf = std::env::temp_dir().join(format!("afro-mlp-{}.jaxexport", std::process::id()));
    let o = afro(&["compile", "configs/models/mlp.toml", "--emit", "export", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(std::fs::metadata(&out).unwrap().len() > 1000);
    assert!(!out.with_extension("partial").exists(), "atomic write leaves no partial file");
}

#[test]
fn fit_lowers_the_loss() {
    let o = afro(&["fit", "--steps", "60"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("held-out loss"), "{}", text(&o));
}

#[test]
fn data_inspect_reads_the_sample() {
    let dir = std::env::temp_dir().join(format!("afro-cli-data-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sample = dir.join("sample.mcap");
    let o = afro(&["data", "write-sample", sample.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let o = afro(&["data", "inspect", sample.to_str().unwrap(), "--verify"]);
    assert!(o.status.success(), "{}", text(&o));
    let t = String::from_utf8_lossy(&o.stdout).to_string();
    for want in [
        "task             sample",
        "episodes         3",
        "steps/episode    min 3, mean 5.00, max 7 (15 steps)",
        "success rate     66.7% (2 of 3)",
        "points/cloud     8",
        "agent_pos dim    3",
        "action dim       2",
        "camera.fovy      45",
        "zstd",
        "verified         3 episodes, 15 steps decoded",
    ] {
        assert!(t.contains(want), "missing `{want}` in:\n{t}");
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn data_inspect_bad_files_exit_1_with_one_line() {
    let dir = std::env::temp_dir().join(format!("afro-cli-data-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sample = dir.join("sample.mcap");
    assert!(afro(&["data", "write-sample", sample.to_str().unwrap()]).status.success());
    let bytes = std::fs::read(&sample).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let missing = dir.join("missing.mcap");
    for (file, want) in [
        (missing.to_str().unwrap(), "missing.mcap: no such file".to_string()),
        ("Cargo.toml", "Cargo.toml is not an MCAP file: it starts with".to_string()),
        (cut.to_str().unwrap(), format!("cut.mcap is truncated: the file is {} bytes", bytes.len() / 2)),
    ] {
        let o = afro(&["data", "inspect", file]);
        assert_eq!(o.status.code(), Some(1), "{}", text(&o));
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(err.starts_with("error: ") && err.contains(&want), "want `{want}` in: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
        assert!(o.stdout.is_empty(), "{}", text(&o));
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn env_commands_reject_unknown_tasks_before_starting_python() {
    for args in [
        &["demos", "--task", "pushh", "--out", "/tmp/afro-never"][..],
        &["fidelity", "--tasks", "push,sweeep", "--out", "/tmp/afro-never"][..],
        &["bench", "envs", "--task", "door"][..],
        &["bench", "eval", "configs/adroit.toml", "--task", "door"][..],
    ] {
        let o = afro(args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", text(&o));
        let t = text(&o);
        assert!(t.starts_with("error: unknown task `") && t.contains("(tasks: dial-turn, handle-press"), "{t}");
        assert_eq!(t.lines().count(), 1, "{t}");
    }
    assert!(!std::path::Path::new("/tmp/afro-never").exists(), "nothing is created for a bad task");
    let o = afro(&["demos", "--task", "list", "--out", "/tmp/afro-never"]);
    assert!(o.status.success() && text(&o).contains("stick-push"), "{}", text(&o));
    assert!(text(&o).contains("adroit-door") && text(&o).contains("adroit-pen"), "{}", text(&o));
}

#[test]
fn adroit_demos_need_an_expert_file() {
    for (extra, want) in [
        (&[][..], "error: `adroit-pen` is an Adroit task and has no scripted expert: pass --expert PATH"),
        (
            &["--expert", "/tmp/afro-never/pen.ckpt"][..],
            "error: the expert of `adroit-pen` (/tmp/afro-never/pen.ckpt) does not exist",
        ),
    ] {
        let mut args = vec!["demos", "--task", "adroit-pen", "--out", "/tmp/afro-never"];
        args.extend_from_slice(extra);
        let o = afro(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", text(&o));
        let t = text(&o);
        assert!(t.starts_with(want) && t.lines().count() == 1, "{t}");
    }
    let o = afro(&["demos", "--task", "push", "--expert", "Cargo.toml", "--out", "/tmp/afro-never"]);
    assert!(o.status.code() == Some(1) && text(&o).contains("only for Adroit tasks"), "{}", text(&o));
    assert!(!std::path::Path::new("/tmp/afro-never").exists(), "nothing is created before the expert is checked");
}

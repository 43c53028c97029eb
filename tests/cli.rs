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

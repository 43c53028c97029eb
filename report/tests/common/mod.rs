//! Tiny run directories written by hand, in the pipeline's layout.

#![allow(dead_code)]

use std::fs;
use std::path::{Path, PathBuf};

pub struct RunSpec<'a> {
    pub task: &'a str,
    pub difficulty: &'a str,
    pub method: &'a str,
    pub seed: u64,
    /// Success rates, evaluated every 10 epochs.
    pub evals: &'a [f64],
    pub stages: &'a str,
    pub pretrain_losses: Option<&'a [f64]>,
    pub policy_losses: Option<&'a [f64]>,
}

impl Default for RunSpec<'_> {
    fn default() -> Self {
        RunSpec {
            task: "dial-turn",
            difficulty: "Easy",
            method: "afro",
            seed: 0,
            evals: &[],
            stages: "{}",
            pretrain_losses: None,
            policy_losses: None,
        }
    }
}

/// Writes OUT/<task>/<method>/seed<k>/ and returns it.
pub fn write_run(root: &Path, spec: &RunSpec) -> PathBuf {
    let dir = root.join(spec.task).join(spec.method).join(format!("seed{}", spec.seed));
    fs::create_dir_all(dir.join("policy")).unwrap();
    fs::write(
        dir.join("summary.json"),
        format!(
            r#"{{"task": "{}", "difficulty": "{}", "method": "{}", "seed": {}, "stages": {}}}"#,
            spec.task, spec.difficulty, spec.method, spec.seed, spec.stages
        ),
    )
    .unwrap();
    let evals: String = spec
        .evals
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let successes = (r * 50.0).round();
            format!(
                "{{\"epoch\": {}, \"success_rate\": {r}, \"successes\": {successes}, \"episodes\": 50, \"seconds\": 30.0}}\n",
                10 * (i + 1)
            )
        })
        .collect();
    fs::write(dir.join("policy").join("eval.jsonl"), evals).unwrap();
    let metrics = |losses: &[f64]| -> String {
        losses
            .iter()
            .enumerate()
            .map(|(i, l)| format!("{{\"step\": {}, \"epoch\": {}, \"loss\": {l}, \"lr\": 0.0001}}\n", 10 * i, i / 5))
            .collect()
    };
    if let Some(l) = spec.pretrain_losses {
        fs::create_dir_all(dir.join("pretrain")).unwrap();
        fs::write(dir.join("pretrain").join("metrics.jsonl"), metrics(l)).unwrap();
    }
    if let Some(l) = spec.policy_losses {
        fs::write(dir.join("policy").join("metrics.jsonl"), metrics(l)).unwrap();
    }
    dir
}

/// A fresh temp dir, or with AFRO_REPORT_KEEP=DIR set, DIR/<name> kept for looking at the output by eye.
pub fn scratch(name: &str) -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var("AFRO_REPORT_KEEP") {
        Ok(dir) => {
            let p = Path::new(&dir).join(name);
            let _ = fs::remove_dir_all(&p);
            fs::create_dir_all(&p).unwrap();
            (None, p)
        }
        Err(_) => {
            let t = tempfile::tempdir().unwrap();
            let p = t.path().to_path_buf();
            (Some(t), p)
        }
    }
}

/// Deterministic standard normals (SplitMix64 + Box–Muller), so tests need no RNG crate.
pub struct Normal(u64);

impl Normal {
    pub fn new(seed: u64) -> Self {
        Normal(seed)
    }

    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (((z ^ (z >> 31)) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    pub fn sample(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// A file exists, is non-empty, and (for PNGs) starts with the PNG signature.
pub fn assert_plot(path: &Path) {
    let bytes = fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.len() > 1000, "{} has only {} bytes", path.display(), bytes.len());
    match path.extension().and_then(|e| e.to_str()) {
        Some("png") => assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display()),
        Some("svg") => assert!(String::from_utf8_lossy(&bytes).contains("<svg"), "{}", path.display()),
        _ => {}
    }
}

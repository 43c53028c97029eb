//! `afro doctor`: the interpreter, the pinned packages, JAX's backend and devices, MuJoCo, the caches.

use crate::error::{PyResultExt, Result};
use crate::pyenv::{afro_home, host, start_python, Host};
use pyo3::prelude::*;
use std::fmt::Write;

/// Packages the project relies on, by distribution name.
pub const PACKAGES: &[&str] = &[
    "jax",
    "jaxlib",
    "optax",
    "numpy",
    "scipy",
    "mujoco",
    "mujoco-mjx",
    "warp-lang",
    "brax",
    "metaworld",
    "trimesh",
    "flatbuffers",
];

fn dir_size(path: &std::path::Path) -> (u64, usize) {
    let mut total = (0, 0);
    if let Ok(rd) = std::fs::read_dir(path) {
        for e in rd.flatten() {
            if let Ok(m) = e.metadata() {
                if m.is_dir() {
                    let (b, n) = dir_size(&e.path());
                    total.0 += b;
                    total.1 += n;
                } else {
                    total.0 += m.len();
                    total.1 += 1;
                }
            }
        }
    }
    total
}

/// A plain-text report; problems are listed, not raised, so the report always prints.
pub fn report() -> Result<String> {
    let env = start_python()?;
    Python::attach(|py| {
        let mut s = String::new();
        let sys = py.import("sys").py_context(py, "sys")?;
        let version: String = sys.getattr("version").and_then(|v| v.extract()).py_context(py, "sys.version")?;
        let _ = writeln!(s, "afro {}", env!("CARGO_PKG_VERSION"));
        let host_name = match host() {
            Host::Embedded => "embedded in the afro binary",
            Host::Extension => "host Python (wheel)",
        };
        let _ = writeln!(s, "python         {} ({host_name})", version.split_whitespace().next().unwrap_or(&version));
        let _ = writeln!(s, "environment    {}", env.prefix.display());
        let _ = writeln!(s, "afro home      {}", afro_home().display());
        let _ = writeln!(s, "\npackages");
        let metadata = py.import("importlib.metadata").py_context(py, "importlib.metadata")?;
        for p in PACKAGES {
            let v = metadata.call_method1("version", (*p,)).and_then(|v| v.extract::<String>());
            let _ = writeln!(s, "  {p:<14} {}", v.unwrap_or_else(|_| "MISSING".into()));
        }
        let _ = writeln!(s, "\njax");
        match py.import("jax") {
            Ok(jax) => {
                let backend: String = jax.call_method0("default_backend").and_then(|b| b.extract()).unwrap_or_default();
                let _ = writeln!(s, "  backend      {backend}");
                if let Ok(devs) = jax.call_method0("devices") {
                    for d in devs.try_iter().into_iter().flatten().flatten() {
                        let kind: String = d.getattr("device_kind").and_then(|k| k.extract()).unwrap_or_default();
                        let _ = writeln!(
                            s,
                            "  device       {} ({kind})",
                            d.str().map(|x| x.to_string()).unwrap_or_default()
                        );
                    }
                }
                if backend == "cpu" {
                    let _ = writeln!(s, "  note         no accelerator found: JAX runs on the CPU");
                }
            }
            Err(e) => {
                let _ = writeln!(s, "  cannot import jax: {}", crate::error::describe(py, &e));
            }
        }
        let _ = writeln!(s, "\nmujoco");
        match py.import("mujoco") {
            Ok(m) => {
                let v: String = m.getattr("__version__").and_then(|v| v.extract()).unwrap_or_default();
                let _ = writeln!(s, "  version      {v}");
            }
            Err(e) => {
                let _ = writeln!(s, "  not importable: {}", crate::error::describe(py, &e));
            }
        }
        let (bytes, files) = dir_size(&env.compile_cache);
        let _ = writeln!(s, "\ncaches");
        let _ = writeln!(
            s,
            "  jax compile  {} ({files} entries, {:.1} MiB)",
            env.compile_cache.display(),
            bytes as f64 / (1024.0 * 1024.0)
        );
        Ok(s)
    })
}

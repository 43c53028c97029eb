//! `afro data ...`: look into episode dataset files (the MCAP format of the `afro-data` crate).

use afro_data::{DatasetReader, FileStats};
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Subcommand, Debug)]
pub enum DataCommand {
    /// Print a dataset file's metadata, episode and step counts, array sizes, success rate and compression.
    Inspect(InspectArgs),
    /// Write the small deterministic sample dataset (see afro_data::sample) to OUT; for tests.
    #[command(hide = true)]
    WriteSample {
        /// Where to write the .mcap file.
        out: PathBuf,
    },
}

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// The .mcap dataset file.
    pub file: PathBuf,
    /// Also decode every episode (checks every message against the index and the shapes).
    #[arg(long)]
    pub verify: bool,
}

pub fn run(cmd: DataCommand) -> Result<()> {
    match cmd {
        DataCommand::Inspect(a) => {
            let reader = DatasetReader::open(&a.file)?;
            let mut rows = inspect(&reader);
            if a.verify {
                let mut steps = 0;
                for e in 0..reader.num_episodes() {
                    steps += reader.episode(e)?.len();
                }
                rows.push(("verified".into(), format!("{} episodes, {steps} steps decoded", reader.num_episodes())));
            }
            print!("{}", table(&rows));
            Ok(())
        }
        DataCommand::WriteSample { out } => {
            afro_data::sample::write_sample(&out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
    }
}

/// The rows `afro data inspect` prints (from the index and metadata only: no chunk is decompressed).
pub fn inspect(r: &DatasetReader) -> Vec<(String, String)> {
    let mut rows: Vec<(String, String)> = Vec::new();
    let mut row = |k: &str, v: String| rows.push((k.to_string(), v));
    let info = r.info();
    let stats = r.stats();
    row("file", r.path().display().to_string());
    row("size", format!("{} ({} bytes)", human_bytes(stats.file_size), stats.file_size));
    row("compression", compression(stats));
    row("messages", format!("{} on {} channels", stats.messages, stats.channels));
    row("task", info.task.clone());
    row("generator", info.generator.clone());
    row("seed", info.seed.to_string());
    row("dt", format!("{} s", info.dt));
    row("frame_id", info.frame_id.clone());
    for (k, v) in &info.camera {
        row(&format!("camera.{k}"), v.clone());
    }
    for (k, v) in &info.extra {
        row(k, v.clone());
    }
    let eps = r.episodes();
    row("episodes", eps.len().to_string());
    if !eps.is_empty() {
        let lens: Vec<usize> = eps.iter().map(|e| e.length).collect();
        let total: usize = lens.iter().sum();
        let (min, max) = (lens.iter().min().unwrap(), lens.iter().max().unwrap());
        row(
            "steps/episode",
            format!("min {min}, mean {:.2}, max {max} ({total} steps)", total as f64 / lens.len() as f64),
        );
        let ok = eps.iter().filter(|e| e.success).count();
        row("success rate", format!("{:.1}% ({ok} of {})", 100.0 * ok as f64 / eps.len() as f64, eps.len()));
    }
    let shape = r.shape();
    row("points/cloud", shape.points.to_string());
    row("agent_pos dim", shape.agent_pos_dim.to_string());
    row("action dim", shape.action_dim.to_string());
    rows
}

/// Two aligned columns.
pub fn table(rows: &[(String, String)]) -> String {
    let width = rows.iter().map(|(k, _)| k.len()).max().unwrap_or(0) + 2;
    rows.iter().map(|(k, v)| format!("{k:<width$}{v}\n")).collect()
}

fn compression(s: &FileStats) -> String {
    let names: Vec<&str> = s.compression.iter().map(|c| if c.is_empty() { "none" } else { c.as_str() }).collect();
    let ratio = if s.compressed_bytes > 0 { s.uncompressed_bytes as f64 / s.compressed_bytes as f64 } else { 1.0 };
    format!(
        "{} chunks, {} ({} -> {}, {ratio:.2}x)",
        s.chunks,
        if names.is_empty() { "-".to_string() } else { names.join(", ") },
        human_bytes(s.uncompressed_bytes),
        human_bytes(s.compressed_bytes)
    )
}

fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = n as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{n} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

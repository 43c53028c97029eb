//! Finding run directories: every folder below the arguments that holds a `summary.json`, and, when asked
//! (`afro report --unfinished`), every `TASK/METHOD/seedN` folder without one that holds evaluations (a run cut
//! short; `summary::unfinished`). Off by default: a results folder may keep cut attempts beside their reruns.

use crate::error::{ReportError, Result};
use std::path::{Path, PathBuf};

pub const SUMMARY: &str = "summary.json";

/// Run directories under `paths` (each a run dir, a folder of them, or a summary.json), sorted, without repeats;
/// with `unfinished`, runs cut short too.
pub fn find_runs<P: AsRef<Path>>(paths: &[P], unfinished: bool) -> Result<Vec<PathBuf>> {
    let mut runs = Vec::new();
    for p in paths {
        let p = p.as_ref();
        if !p.exists() {
            return Err(ReportError::NotFound(p.to_path_buf()));
        }
        if p.is_file() {
            if p.file_name().is_some_and(|n| n == SUMMARY) {
                runs.push(p.parent().map(Path::to_path_buf).unwrap_or_default());
                continue;
            }
            return Err(ReportError::bad_file(p, "expected a run directory (or its summary.json)"));
        }
        walk(p, unfinished, &mut runs)?;
    }
    runs.sort();
    runs.dedup();
    if runs.is_empty() {
        let list: Vec<_> = paths.iter().map(|p| p.as_ref().display().to_string()).collect();
        return Err(ReportError::NoRuns(list.join(", ")));
    }
    Ok(runs)
}

/// A `seedN` folder with `policy/eval.jsonl` and no `summary.json`.
pub fn is_unfinished_run(dir: &Path) -> bool {
    let seed_folder = dir
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_prefix("seed"))
        .is_some_and(|s| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()));
    seed_folder && !dir.join(SUMMARY).exists() && dir.join("policy").join("eval.jsonl").is_file()
}

fn walk(dir: &Path, unfinished: bool, runs: &mut Vec<PathBuf>) -> Result<()> {
    if dir.join(SUMMARY).is_file() || (unfinished && is_unfinished_run(dir)) {
        // A run's own subfolders (pretrain/, policy/) hold no further runs.
        runs.push(dir.to_path_buf());
        return Ok(());
    }
    let entries = std::fs::read_dir(dir).map_err(|e| ReportError::io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| ReportError::io(dir, e))?;
        // Symlinked folders are not followed, so a link back up cannot loop.
        let kind = entry.file_type().map_err(|e| ReportError::io(entry.path(), e))?;
        if kind.is_dir() {
            walk(&entry.path(), unfinished, runs)?;
        }
    }
    Ok(())
}

//! `summary.json`: which task, difficulty, method and seed a run is, and its stages' wall times.

use crate::error::{ReportError, Result};
use serde_json::Value;
use std::path::Path;

/// The paper's column groups: four MetaWorld difficulties, then Adroit; last, tasks of users' own datasets
/// (no simulator, so pretraining only: they have no success columns).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Difficulty {
    Easy,
    Medium,
    Hard,
    VeryHard,
    Adroit,
    Dataset,
}

impl Difficulty {
    pub const ALL: [Difficulty; 6] = [
        Difficulty::Easy,
        Difficulty::Medium,
        Difficulty::Hard,
        Difficulty::VeryHard,
        Difficulty::Adroit,
        Difficulty::Dataset,
    ];

    /// The paper's spelling ("Very hard"); the benchmark groups spell as the task registry does.
    pub fn label(self) -> &'static str {
        self.of_tasks().map_or("Dataset", afro_tasks::Difficulty::label)
    }

    /// The task registry's difficulty of this group (none for users' datasets).
    pub fn of_tasks(self) -> Option<afro_tasks::Difficulty> {
        Some(match self {
            Difficulty::Easy => afro_tasks::Difficulty::Easy,
            Difficulty::Medium => afro_tasks::Difficulty::Medium,
            Difficulty::Hard => afro_tasks::Difficulty::Hard,
            Difficulty::VeryHard => afro_tasks::Difficulty::VeryHard,
            Difficulty::Adroit => afro_tasks::Difficulty::Adroit,
            Difficulty::Dataset => return None,
        })
    }

    pub fn is_metaworld(self) -> bool {
        matches!(self, Difficulty::Easy | Difficulty::Medium | Difficulty::Hard | Difficulty::VeryHard)
    }

    /// Accepts the spellings the pipeline may write: "Easy", "very_hard" (afro-envs' serde form), "Very hard",
    /// "VeryHard", "very-hard", in any case.
    pub fn parse(s: &str) -> Option<Difficulty> {
        let key: String = s.chars().filter(|c| c.is_alphanumeric()).collect::<String>().to_lowercase();
        Difficulty::ALL.into_iter().find(|d| d.label().replace(' ', "").to_lowercase() == key)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub task: String,
    pub difficulty: Difficulty,
    pub method: String,
    pub seed: u64,
    /// Which pretraining the run's `pretrain` stage was (`afro`, `dynamo3d`; absent in older summaries and for
    /// methods without one): runs share a pretraining only if it is the same kind.
    pub pretraining: Option<String>,
    /// Stage name and seconds, in the pipeline's order (see `stage_order`).
    pub stages: Vec<(String, f64)>,
    /// False for a run cut short before it wrote `summary.json` (a machine taken back, a budget spent): its
    /// identity comes from its path, `TASK/METHOD/seedN`, and its evaluations are those it finished.
    pub finished: bool,
}

/// Known pipeline stages first, in the order they run; others after them, alphabetically.
pub fn stage_order(name: &str) -> (usize, &str) {
    const KNOWN: [&str; 5] = ["demos", "pretrain", "features", "policy", "eval"];
    (KNOWN.iter().position(|k| *k == name).unwrap_or(KNOWN.len()), name)
}

pub fn read(path: &Path) -> Result<Summary> {
    let text = std::fs::read_to_string(path).map_err(|e| ReportError::io(path, e))?;
    let value: Value =
        serde_json::from_str(&text).map_err(|source| ReportError::BadJson { path: path.to_path_buf(), source })?;
    parse(path, &value)
}

fn parse(path: &Path, value: &Value) -> Result<Summary> {
    let bad = |msg: String| ReportError::bad_file(path, msg);
    let obj = value.as_object().ok_or_else(|| bad("expected a JSON object".into()))?;
    let text = |key: &str| -> Result<String> {
        match obj.get(key) {
            Some(Value::String(s)) if !s.is_empty() => Ok(s.clone()),
            Some(v) => Err(bad(format!("`{key}` must be a non-empty string, found `{v}`"))),
            None => Err(bad(format!("missing `{key}`"))),
        }
    };
    let task = text("task")?;
    let method = text("method")?;
    let difficulty_text = text("difficulty")?;
    let difficulty = Difficulty::parse(&difficulty_text).ok_or_else(|| {
        let known: Vec<_> = Difficulty::ALL.iter().map(|d| d.label()).collect();
        bad(format!("unknown difficulty `{difficulty_text}` (one of: {})", known.join(", ")))
    })?;
    let seed = match obj.get("seed") {
        Some(v) => v.as_u64().ok_or_else(|| bad(format!("`seed` must be a non-negative integer, found `{v}`")))?,
        None => return Err(bad("missing `seed`".into())),
    };
    let pretraining = match obj.get("pretraining") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(v) => return Err(bad(format!("`pretraining` must be a string, found `{v}`"))),
    };
    let mut stages = Vec::new();
    match obj.get("stages") {
        None | Some(Value::Null) => {}
        Some(Value::Object(m)) => {
            for (name, v) in m {
                let secs = v.as_f64().ok_or_else(|| bad(format!("stage `{name}` must be seconds, found `{v}`")))?;
                stages.push((name.clone(), secs));
            }
        }
        Some(v) => return Err(bad(format!("`stages` must be an object of seconds, found `{v}`"))),
    }
    stages.sort_by(|a, b| stage_order(&a.0).cmp(&stage_order(&b.0)));
    Ok(Summary { task, difficulty, method, seed, pretraining, stages, finished: true })
}

/// The summary of an unfinished run at `dir` (`TASK/METHOD/seedN`, no `summary.json`): task, method and seed
/// from the path, the difficulty from the task registry.
pub fn unfinished(dir: &Path) -> Result<Summary> {
    let bad = |msg: String| ReportError::bad_file(dir, msg);
    let name = |p: Option<&Path>| p.and_then(Path::file_name).map(|n| n.to_string_lossy().into_owned());
    let seed = name(Some(dir))
        .and_then(|n| n.strip_prefix("seed").and_then(|s| s.parse::<u64>().ok()))
        .ok_or_else(|| bad("an unfinished run's folder is named seedN".into()))?;
    let method = name(dir.parent()).ok_or_else(|| bad("an unfinished run sits in METHOD/seedN".into()))?;
    let task = name(dir.parent().and_then(Path::parent))
        .ok_or_else(|| bad("an unfinished run sits in TASK/METHOD/seedN".into()))?;
    let registered = afro_tasks::find_simulated(&task).map_err(|e| bad(format!("unfinished run: {e}")))?.difficulty();
    let difficulty = Difficulty::ALL
        .into_iter()
        .find(|d| d.of_tasks() == Some(registered))
        .ok_or_else(|| bad(format!("no report group for {task}'s difficulty")))?;
    Ok(Summary { task, difficulty, method, seed, pretraining: None, stages: Vec::new(), finished: false })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn difficulty_spellings() {
        for s in ["Very hard", "very_hard", "VeryHard", "very-hard"] {
            assert_eq!(Difficulty::parse(s), Some(Difficulty::VeryHard), "{s}");
        }
        assert_eq!(Difficulty::parse("easy"), Some(Difficulty::Easy));
        assert_eq!(Difficulty::parse("adroit"), Some(Difficulty::Adroit));
        assert_eq!(Difficulty::parse("extreme"), None);
    }

    #[test]
    fn summary_fields_and_stage_order() {
        let v: Value = serde_json::from_str(
            r#"{"task": "push", "difficulty": "Hard", "method": "dp3", "seed": 2,
                "stages": {"policy": 3.0, "zz": 1.0, "demos": 2.0}}"#,
        )
        .unwrap();
        let s = parse(Path::new("s.json"), &v).unwrap();
        assert_eq!((s.task.as_str(), s.difficulty, s.method.as_str(), s.seed), ("push", Difficulty::Hard, "dp3", 2));
        let names: Vec<_> = s.stages.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["demos", "policy", "zz"]);
        let v: Value = serde_json::from_str(r#"{"task": "push", "difficulty": "Hard", "method": "dp3"}"#).unwrap();
        assert_eq!(parse(Path::new("s.json"), &v).unwrap_err().to_string(), "s.json: missing `seed`");
    }

    #[test]
    fn an_unfinished_runs_identity_comes_from_its_path_and_the_task_registry() {
        let s = unfinished(Path::new("runs/sweep/random-frozen/seed1")).unwrap();
        assert_eq!((s.task.as_str(), s.method.as_str(), s.seed, s.finished), ("sweep", "random-frozen", 1, false));
        assert_eq!(s.difficulty, Difficulty::Medium, "sweep is one of the paper's Medium tasks");
        assert_eq!(unfinished(Path::new("x/stick-pull/dp3/seed0")).unwrap().difficulty, Difficulty::VeryHard);
        let e = unfinished(Path::new("runs/sweep/dp3/last")).unwrap_err().to_string();
        assert!(e.contains("seedN"), "{e}");
        let e = unfinished(Path::new("runs/no-such-task/dp3/seed0")).unwrap_err().to_string();
        assert!(e.contains("no-such-task"), "{e}");
    }
}

//! The success table's numbers: per run, per (task, method) over seeds, and per column group.

use crate::error::{ReportError, Result};
use crate::run::Run;
use crate::scores::{mean_std, Metric, Scores};
use crate::summary::Difficulty;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Clone, Debug, PartialEq)]
pub struct RunScore {
    pub task: String,
    pub difficulty: Difficulty,
    pub method: String,
    pub seed: u64,
    /// `None` when the run has no evaluation yet.
    pub scores: Option<Scores>,
    /// False for a run cut short (no `summary.json`): its scores are over the evaluations it finished.
    pub finished: bool,
    pub dir: PathBuf,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    pub name: String,
    pub difficulty: Difficulty,
}

/// One (task, method) entry: mean and sample std over the seeds that have evaluations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    pub mean: f64,
    pub std: Option<f64>,
    pub seeds: usize,
    /// Some run had fewer evaluations than the metric averages over.
    pub short: bool,
    /// Some run was cut short before its last evaluation.
    pub unfinished: bool,
}

/// A mean over a group's task cells, and how many of the group's tasks it covers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroupMean {
    pub mean: f64,
    pub present: usize,
    pub of: usize,
}

/// Column groups of means: one per difficulty, MetaWorld's 14 tasks together, and everything.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Group {
    Difficulty(Difficulty),
    MetaWorld,
    All,
}

impl Group {
    pub fn label(self) -> &'static str {
        match self {
            Group::Difficulty(d) => d.label(),
            Group::MetaWorld => "MetaWorld",
            Group::All => "All",
        }
    }

    pub fn contains(self, d: Difficulty) -> bool {
        match self {
            Group::Difficulty(g) => g == d,
            Group::MetaWorld => d.is_metaworld(),
            Group::All => true,
        }
    }
}

#[derive(Clone, Debug)]
pub struct Table {
    /// Grouped by difficulty, in the paper's order.
    pub tasks: Vec<Task>,
    /// Alphabetical.
    pub methods: Vec<String>,
    /// Sorted by task column, method, seed.
    pub runs: Vec<RunScore>,
}

fn task_key(t: &Task) -> (Difficulty, usize, String) {
    // The paper's order inside each difficulty; other tasks follow alphabetically.
    let pos = afro_tasks::names().position(|n| n == t.name).unwrap_or(usize::MAX);
    (t.difficulty, pos, t.name.clone())
}

impl Table {
    /// Fails when a task has two difficulties or a (task, method, seed) appears twice.
    pub fn from_runs(runs: &[Run]) -> Result<Table> {
        let mut tasks: BTreeMap<String, (Difficulty, PathBuf)> = BTreeMap::new();
        let mut seen: BTreeMap<(String, String, u64), PathBuf> = BTreeMap::new();
        for r in runs {
            let s = &r.summary;
            let (d, first) = tasks.entry(s.task.clone()).or_insert((s.difficulty, r.dir.clone()));
            if *d != s.difficulty {
                return Err(ReportError::Inconsistent(format!(
                    "task `{}` is {} in {} but {} in {}",
                    s.task,
                    d.label(),
                    first.display(),
                    s.difficulty.label(),
                    r.dir.display()
                )));
            }
            if let Some(other) = seen.insert((s.task.clone(), s.method.clone(), s.seed), r.dir.clone()) {
                return Err(ReportError::Inconsistent(format!(
                    "run {} appears twice: {} and {}",
                    r.label(),
                    other.display(),
                    r.dir.display()
                )));
            }
        }
        let mut tasks: Vec<Task> = tasks.into_iter().map(|(name, (difficulty, _))| Task { name, difficulty }).collect();
        tasks.sort_by_key(task_key);
        let mut methods: Vec<String> = runs.iter().map(|r| r.summary.method.clone()).collect();
        methods.sort();
        methods.dedup();
        let column = |name: &str| tasks.iter().position(|t| t.name == name);
        let mut rows: Vec<RunScore> = runs
            .iter()
            .map(|r| RunScore {
                task: r.summary.task.clone(),
                difficulty: r.summary.difficulty,
                method: r.summary.method.clone(),
                seed: r.summary.seed,
                scores: Scores::of(&r.success_rates()),
                finished: r.summary.finished,
                dir: r.dir.clone(),
            })
            .collect();
        rows.sort_by(|a, b| (column(&a.task), &a.method, a.seed).cmp(&(column(&b.task), &b.method, b.seed)));
        Ok(Table { tasks, methods, runs: rows })
    }

    pub fn cell(&self, method: &str, task: &str, metric: Metric) -> Option<Cell> {
        let runs: Vec<&RunScore> =
            self.runs.iter().filter(|r| r.method == method && r.task == task && r.scores.is_some()).collect();
        let scored: Vec<&Scores> = runs.iter().filter_map(|r| r.scores.as_ref()).collect();
        let values: Vec<f64> = scored.iter().map(|s| metric.of(s)).collect();
        let (mean, std) = mean_std(&values)?;
        Some(Cell {
            mean,
            std,
            seeds: values.len(),
            short: scored.iter().any(|s| s.short_of(metric)),
            unfinished: runs.iter().any(|r| !r.finished),
        })
    }

    /// The groups that have at least one task column; MetaWorld only when Adroit is there too (else it
    /// would repeat All).
    pub fn groups(&self) -> Vec<Group> {
        let has = |g: Group| self.tasks.iter().any(|t| g.contains(t.difficulty));
        let mut groups: Vec<Group> = Difficulty::ALL.into_iter().map(Group::Difficulty).filter(|g| has(*g)).collect();
        if has(Group::MetaWorld) && has(Group::Difficulty(Difficulty::Adroit)) {
            groups.push(Group::MetaWorld);
        }
        groups.push(Group::All);
        groups
    }

    pub fn group_tasks(&self, group: Group) -> impl Iterator<Item = &Task> {
        self.tasks.iter().filter(move |t| group.contains(t.difficulty))
    }

    /// Mean over the group's tasks of the per-task seed means (tasks weigh equally, as in the paper).
    pub fn group_mean(&self, method: &str, group: Group, metric: Metric) -> Option<GroupMean> {
        let cells: Vec<f64> =
            self.group_tasks(group).filter_map(|t| self.cell(method, &t.name, metric)).map(|c| c.mean).collect();
        let (mean, _) = mean_std(&cells)?;
        Some(GroupMean { mean, present: cells.len(), of: self.group_tasks(group).count() })
    }
}

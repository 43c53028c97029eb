//! The success tables in markdown: the paper's shape (methods × tasks grouped by difficulty, then group
//! means), one per metric, and the list of runs behind them.

use crate::markdown::{pct, table, MISSING};
use crate::scores::Metric;
use crate::table::{Cell, GroupMean, Table};

/// "82.0 ± 3.1" (std only with two or more seeds), "*" when some run had fewer evaluations than the metric needs,
/// "‡" when some run was cut short.
pub fn cell_text(cell: Option<Cell>) -> String {
    let Some(c) = cell else { return MISSING.into() };
    let mut s = pct(c.mean);
    if let Some(std) = c.std {
        s += &format!(" ± {}", pct(std));
    }
    if c.short {
        s += "*";
    }
    if c.unfinished {
        s += "‡";
    }
    s
}

/// "76.0", with "†" when some of the group's tasks have no cell for this method.
pub fn group_text(g: Option<GroupMean>) -> String {
    match g {
        None => MISSING.into(),
        Some(g) if g.present < g.of => format!("{}†", pct(g.mean)),
        Some(g) => pct(g.mean),
    }
}

pub fn metric_table(t: &Table, metric: Metric) -> String {
    let groups = t.groups();
    let mut header = vec!["Method".to_string()];
    header.extend(t.tasks.iter().map(|task| task.name.clone()));
    header.extend(groups.iter().map(|g| format!("{} ({})", g.label(), t.group_tasks(*g).count())));
    // Markdown has a single header row, so the difficulty of each column goes in the first row.
    let mut difficulty_row = vec!["*difficulty*".to_string()];
    difficulty_row.extend(t.tasks.iter().map(|task| format!("*{}*", task.difficulty.label())));
    difficulty_row.extend(groups.iter().map(|_| "*mean*".to_string()));
    let mut rows = vec![difficulty_row];
    for m in &t.methods {
        let mut row = vec![m.clone()];
        row.extend(t.tasks.iter().map(|task| cell_text(t.cell(m, &task.name, metric))));
        row.extend(groups.iter().map(|g| group_text(t.group_mean(m, *g, metric))));
        rows.push(row);
    }
    table(&header, &rows)
}

pub fn section(t: &Table) -> String {
    let mut out = String::from("## Success rate (%)\n\n");
    out += "Cells: mean ± sample std over seeds of each run's number; group columns: mean over the group's tasks \
            (tasks weigh equally). `*`: some run had fewer evaluations than the metric averages over (mean of \
            those there are). `‡`: some run was cut short before its last evaluation (no `summary.json`; its \
            evaluations so far). `†`: some of the group's tasks have no result for this method. `—`: no result.\n\n";
    for metric in Metric::ALL {
        out += &format!("### {}\n\n{}\n", capitalise(metric.title()), metric_table(t, metric));
    }
    out
}

pub fn runs_section(t: &Table) -> String {
    let header: Vec<String> =
        ["Task", "Method", "Seed", "Evaluations", "Best", "Top 3", "Top 5", "Run"].map(String::from).to_vec();
    let rows: Vec<Vec<String>> = t
        .runs
        .iter()
        .map(|r| {
            let mut row = vec![r.task.clone(), r.method.clone(), r.seed.to_string()];
            match &r.scores {
                Some(s) => {
                    let n =
                        if r.finished { s.evaluations.to_string() } else { format!("{} (unfinished)", s.evaluations) };
                    row.extend([n, pct(s.best), pct(s.top3), pct(s.top5)])
                }
                None => row.extend(["0".into(), MISSING.into(), MISSING.into(), MISSING.into()]),
            }
            row.push(format!("`{}`", r.dir.display()));
            row
        })
        .collect();
    format!("## Runs\n\n{}\n", table(&header, &rows))
}

/// The paper's own numbers (success %, best over runs; main table), for comparison.
pub fn paper_section() -> String {
    const ROWS: [(&str, [&str; 8]); 5] = [
        ("AFRO", ["88.0", "69.7", "55.0", "90.7", "76.0", "82", "84", "83.0"]),
        ("DP3", ["82.7", "65.0", "49.0", "80.0", "69.7", "70", "80", "75.0"]),
        ("DynaMo-3D", ["84.7", "55.3", "41.0", "80.0", "64.9", "73", "76", "74.5"]),
        ("PointMAE", ["77.3", "61.3", "42.0", "70.0", "63.9", "64", "76", "70.0"]),
        ("PointDif", ["83.3", "58.0", "41.0", "58.7", "61.1", "76", "78", "77.0"]),
    ];
    let header: Vec<String> = [
        "Method",
        "Easy (3)",
        "Medium (6)",
        "Hard (2)",
        "Very hard (3)",
        "MetaWorld (14)",
        "door",
        "pen",
        "Adroit (2)",
    ]
    .map(String::from)
    .to_vec();
    let rows: Vec<Vec<String>> = ROWS
        .iter()
        .map(|(m, v)| std::iter::once(m.to_string()).chain(v.iter().map(|s| s.to_string())).collect())
        .collect();
    format!("## The paper's numbers (best success, %)\n\n{}\n", table(&header, &rows))
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    c.next().map(|f| f.to_uppercase().chain(c).collect()).unwrap_or_default()
}

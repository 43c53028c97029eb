//! report.csv: one row per run, success numbers as fractions in [0, 1] like eval.jsonl (6 decimals).

use crate::table::Table;

pub const HEADER: &str = "task,difficulty,method,seed,best,top3,top5,evaluations";

pub fn render(t: &Table) -> String {
    let mut out = format!("{HEADER}\n");
    for r in &t.runs {
        let nums = match &r.scores {
            Some(s) => format!("{:.6},{:.6},{:.6},{}", s.best, s.top3, s.top5, s.evaluations),
            None => ",,,0".to_string(),
        };
        out += &format!("{},{},{},{},{nums}\n", field(&r.task), field(r.difficulty.label()), field(&r.method), r.seed);
    }
    out
}

/// Quotes a field only when it needs it (RFC 4180).
fn field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

//! Markdown building blocks: pipe tables and number formats.

/// A pipe table; `|` inside cells is escaped so it cannot split a column.
pub fn table(header: &[String], rows: &[Vec<String>]) -> String {
    let line = |cells: &[String]| {
        let cells: Vec<String> = cells.iter().map(|c| c.replace('|', "\\|")).collect();
        format!("| {} |\n", cells.join(" | "))
    };
    let mut out = line(header);
    out += &format!("|{}\n", "---|".repeat(header.len()));
    for r in rows {
        out += &line(r);
    }
    out
}

pub const MISSING: &str = "—";

/// A success rate in [0, 1] as a percentage with one decimal.
pub fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

/// Seconds as "12.5s", "5m 01s" or "2h 03m".
pub fn duration(secs: f64) -> String {
    if secs < 60.0 {
        return format!("{secs:.1}s");
    }
    let s = secs.round() as u64;
    if s < 3600 {
        format!("{}m {:02}s", s / 60, s % 60)
    } else {
        format!("{}h {:02}m", s / 3600, (s % 3600) / 60)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats() {
        assert_eq!(pct(0.825), "82.5");
        assert_eq!(
            (duration(12.46), duration(301.2), duration(7384.0)),
            ("12.5s".into(), "5m 01s".into(), "2h 03m".into())
        );
        let t = table(&["a".into(), "b|c".into()], &[vec!["1".into(), "2".into()]]);
        assert_eq!(t, "| a | b\\|c |\n|---|---|\n| 1 | 2 |\n");
    }
}

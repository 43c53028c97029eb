//! JSON-lines files: one object per line, blank lines skipped, errors carry the line number.

use crate::error::{ReportError, Result};
use serde_json::{Map, Value};
use std::path::Path;

/// One parsed line, with its 1-based line number for later messages.
pub struct Line {
    pub number: usize,
    pub object: Map<String, Value>,
}

pub fn read(path: &Path) -> Result<Vec<Line>> {
    let text = std::fs::read_to_string(path).map_err(|e| ReportError::io(path, e))?;
    parse(path, &text)
}

pub fn parse(path: &Path, text: &str) -> Result<Vec<Line>> {
    let mut lines = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let number = i + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let bad = |msg: String| ReportError::BadLine { path: path.to_path_buf(), line: number, msg };
        match serde_json::from_str::<Value>(raw) {
            Ok(Value::Object(object)) => lines.push(Line { number, object }),
            Ok(other) => return Err(bad(format!("expected a JSON object, found `{other}`"))),
            Err(e) => return Err(bad(format!("malformed JSON: {e}"))),
        }
    }
    Ok(lines)
}

impl Line {
    /// A numeric field; `Ok(None)` when absent or null, an error when present but not a number.
    pub fn number_field(&self, path: &Path, key: &str) -> Result<Option<f64>> {
        match self.object.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => v.as_f64().map(Some).ok_or_else(|| ReportError::BadLine {
                path: path.to_path_buf(),
                line: self.number,
                msg: format!("`{key}` must be a number, found `{v}`"),
            }),
        }
    }

    /// Every numeric field (strings, bools and nested values are ignored: they are not curves).
    pub fn numeric_fields(&self) -> impl Iterator<Item = (&str, f64)> {
        self.object.iter().filter_map(|(k, v)| v.as_f64().map(|x| (k.as_str(), x)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blank_lines_are_skipped_and_bad_lines_named() {
        let p = Path::new("m.jsonl");
        let ok = parse(p, "{\"a\": 1}\n\n{\"a\": 2}\n").unwrap();
        assert_eq!(ok.iter().map(|l| l.number).collect::<Vec<_>>(), vec![1, 3]);
        let e = parse(p, "{\"a\": 1}\n{\"a\": \n").err().unwrap().to_string();
        assert!(e.starts_with("m.jsonl:2: malformed JSON"), "{e}");
        let e = parse(p, "[1, 2]\n").err().unwrap().to_string();
        assert!(e.starts_with("m.jsonl:1: expected a JSON object"), "{e}");
    }
}

//! JSON-lines files: one object per line, blank lines skipped, errors carry the line number. A file named
//! `*.gz` is read through gzip: filed results keep their training logs compressed (`metrics.jsonl.gz`), since
//! every filed byte travels with each GPU call.

use crate::error::{ReportError, Result};
use serde_json::{Map, Value};
use std::io::Read;
use std::path::{Path, PathBuf};

/// One parsed line, with its 1-based line number for later messages.
pub struct Line {
    pub number: usize,
    pub object: Map<String, Value>,
}

pub fn read(path: &Path) -> Result<Vec<Line>> {
    let text = if path.extension().is_some_and(|e| e == "gz") {
        let file = std::fs::File::open(path).map_err(|e| ReportError::io(path, e))?;
        let mut text = String::new();
        flate2::read::GzDecoder::new(file)
            .read_to_string(&mut text)
            .map_err(|e| ReportError::bad_file(path, format!("not a readable gzip file of JSON lines: {e}")))?;
        text
    } else {
        std::fs::read_to_string(path).map_err(|e| ReportError::io(path, e))?
    };
    parse(path, &text)
}

/// The file as a run writes it (`path`) or as results are filed (`path.gz`), whichever exists, the plain one
/// first (a run still writing its log); `None` when neither does.
pub fn find(path: &Path) -> Option<PathBuf> {
    let mut gz = path.as_os_str().to_owned();
    gz.push(".gz");
    [path.to_path_buf(), PathBuf::from(gz)].into_iter().find(|p| p.is_file())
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

    #[test]
    fn a_gzipped_file_reads_as_its_plain_text_and_a_broken_one_is_named() {
        use std::io::Write;
        let dir = tempfile::tempdir().unwrap();
        let text = "{\"step\": 1, \"loss\": 0.5}\n\n{\"step\": 2, \"loss\": 0.25}\n";
        let plain = dir.path().join("metrics.jsonl");
        assert_eq!(find(&plain), None);
        let gz = dir.path().join("metrics.jsonl.gz");
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        enc.write_all(text.as_bytes()).unwrap();
        std::fs::write(&gz, enc.finish().unwrap()).unwrap();
        assert_eq!(find(&plain), Some(gz.clone()));
        let lines = read(&gz).unwrap();
        assert_eq!(lines.iter().map(|l| l.number).collect::<Vec<_>>(), vec![1, 3]);
        assert_eq!(lines[1].number_field(&gz, "loss").unwrap(), Some(0.25));
        // A run that is still writing its plain log wins over a filed copy.
        std::fs::write(&plain, "{\"step\": 9}\n").unwrap();
        assert_eq!(find(&plain), Some(plain.clone()));
        // A plain file under a .gz name (filed without compressing) is one clear error naming the file.
        std::fs::write(&gz, text).unwrap();
        let e = read(&gz).err().unwrap().to_string();
        assert!(e.contains("metrics.jsonl.gz") && e.contains("gzip"), "{e}");
    }
}

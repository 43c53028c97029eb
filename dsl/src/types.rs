//! Tensor types: a dtype and an ordered list of named dimensions whose sizes are known or symbolic.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Element types the lowering understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    Bf16,
    F16,
    I32,
    Bool,
}

impl DType {
    pub fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::Bf16 | DType::F16)
    }

    /// The numpy / jax.numpy name of the dtype.
    pub fn numpy_name(self) -> &'static str {
        match self {
            DType::F32 => "float32",
            DType::Bf16 => "bfloat16",
            DType::F16 => "float16",
            DType::I32 => "int32",
            DType::Bool => "bool",
        }
    }

    pub fn parse(s: &str) -> Option<DType> {
        Some(match s {
            "f32" | "float32" => DType::F32,
            "bf16" | "bfloat16" => DType::Bf16,
            "f16" | "float16" => DType::F16,
            "i32" | "int32" => DType::I32,
            "bool" => DType::Bool,
            _ => return None,
        })
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DType::F32 => "f32",
            DType::Bf16 => "bf16",
            DType::F16 => "f16",
            DType::I32 => "i32",
            DType::Bool => "bool",
        })
    }
}

/// The size of one dimension: a number, or a symbol bound when the function is traced.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Size {
    Known(usize),
    Sym(String),
}

impl Size {
    pub fn known(&self) -> Option<usize> {
        match self {
            Size::Known(n) => Some(*n),
            Size::Sym(_) => None,
        }
    }
}

impl fmt::Display for Size {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Size::Known(n) => write!(f, "{n}"),
            Size::Sym(s) => f.write_str(s),
        }
    }
}

/// One named dimension.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Dim {
    pub name: String,
    pub size: Size,
}

impl Dim {
    pub fn new(name: impl Into<String>, size: usize) -> Dim {
        Dim { name: name.into(), size: Size::Known(size) }
    }

    pub fn sym(name: impl Into<String>, symbol: impl Into<String>) -> Dim {
        Dim { name: name.into(), size: Size::Sym(symbol.into()) }
    }

    /// Parses `name:size`, `name:SYMBOL` or a bare `SYMBOL` (a dimension named after its symbol).
    pub fn parse(s: &str) -> Result<Dim, String> {
        let (name, size) = match s.split_once(':') {
            Some((n, sz)) => (n.trim(), sz.trim()),
            None => (s.trim(), s.trim()),
        };
        if name.is_empty() || size.is_empty() {
            return Err(format!("bad dimension `{s}`: expected `name:size` or `name:SYMBOL`"));
        }
        if !name.chars().all(|c| c.is_alphanumeric() || c == '_') {
            return Err(format!("bad dimension name `{name}` in `{s}`"));
        }
        let size = match size.parse::<usize>() {
            Ok(0) => return Err(format!("dimension `{s}` has size 0")),
            Ok(n) => Size::Known(n),
            Err(_) if size.chars().all(|c| c.is_alphanumeric() || c == '_') => Size::Sym(size.to_string()),
            Err(_) => return Err(format!("bad dimension size `{size}` in `{s}`")),
        };
        Ok(Dim { name: name.to_string(), size })
    }
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}={}", self.name, self.size)
    }
}

/// A tensor's static type.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TensorType {
    pub dtype: DType,
    pub dims: Vec<Dim>,
}

impl TensorType {
    pub fn new(dtype: DType, dims: Vec<Dim>) -> TensorType {
        TensorType { dtype, dims }
    }

    pub fn scalar(dtype: DType) -> TensorType {
        TensorType { dtype, dims: vec![] }
    }

    pub fn rank(&self) -> usize {
        self.dims.len()
    }

    /// Position of the dimension called `name`.
    pub fn axis(&self, name: &str) -> Option<usize> {
        self.dims.iter().position(|d| d.name == name)
    }

    pub fn dim(&self, name: &str) -> Option<&Dim> {
        self.dims.iter().find(|d| d.name == name)
    }

    pub fn last(&self) -> Option<&Dim> {
        self.dims.last()
    }

    /// Number of elements, when every size is known.
    pub fn numel(&self) -> Option<usize> {
        self.dims.iter().map(|d| d.size.known()).product()
    }

    pub fn with_dtype(&self, dtype: DType) -> TensorType {
        TensorType { dtype, dims: self.dims.clone() }
    }
}

impl fmt::Display for TensorType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, d) in self.dims.iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        write!(f, "] {}", self.dtype)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_dimensions() {
        assert_eq!(Dim::parse("feat:3").unwrap(), Dim::new("feat", 3));
        assert_eq!(Dim::parse("batch:B").unwrap(), Dim::sym("batch", "B"));
        assert_eq!(Dim::parse("B").unwrap(), Dim::sym("B", "B"));
        assert!(Dim::parse("feat:0").unwrap_err().contains("size 0"));
        assert!(Dim::parse("fe at:3").is_err());
        assert!(Dim::parse("x:3.5").is_err());
    }

    #[test]
    fn displays_types() {
        let t = TensorType::new(DType::F32, vec![Dim::sym("batch", "B"), Dim::new("feat", 3)]);
        assert_eq!(t.to_string(), "[batch=B, feat=3] f32");
        assert_eq!(t.numel(), None);
        assert_eq!(TensorType::new(DType::I32, vec![Dim::new("a", 2), Dim::new("b", 5)]).numel(), Some(10));
    }
}

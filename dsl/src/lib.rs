//! afro-dsl: declarative model specs.
//!
//! A model is a [`Graph`] of typed nodes built with [`ModelBuilder`] (Rust) or read from a TOML model file
//! ([`parse_model`]). Every op's result type is inferred when the op is added, so a bad spec fails with the
//! layer path and the shapes involved before any Python runs. The lowering crate turns a graph into JAX.

pub mod builder;
pub mod error;
pub mod graph;
pub mod infer;
pub mod layers;
pub mod optim;
pub mod samples;
pub mod summary;
pub mod toml_spec;
pub mod types;

pub use builder::{ModelBuilder, Tensor};
pub use error::{Result, SpecError};
pub use graph::{BinaryOp, Graph, Init, Node, Op, ParamSpec, ReduceKind, SinCosOrder, UnaryOp, ValueId};
pub use layers::{Activation, LinearInit};
pub use optim::{OptimizerSpec, ParamGroup, Schedule};
pub use summary::summary;
pub use toml_spec::{load_model_file, parse_model, ModelSpec};
pub use types::{DType, Dim, Size, TensorType};

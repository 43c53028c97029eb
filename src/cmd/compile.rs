//! `afro compile SPEC.toml --emit summary|jaxpr|stablehlo|export`.

use super::{dims_map, parse_compute, parse_dim_override, with_python};
use afro_dsl::load_model_file;
use afro_lowering::emit::{emit, Emit, Emitted};
use afro_lowering::{LowerOptions, Model};
use anyhow::Context;
use std::path::PathBuf;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum EmitKind {
    /// Inputs, outputs, parameters and op counts (no Python needed).
    Summary,
    /// The traced jaxpr of apply.
    Jaxpr,
    /// The StableHLO module of the jitted apply.
    Stablehlo,
    /// A serialized jax.export artifact (needs --out).
    Export,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A TOML model file (see configs/models/).
    #[arg(required_unless_present = "zoo", conflicts_with = "zoo")]
    pub spec: Option<PathBuf>,
    /// A model of the zoo instead of a file: afro, dp3_pointnet, unet, dit_block.
    #[arg(long)]
    pub zoo: Option<String>,
    /// The zoo model's TOML config (e.g. configs/models/afro.toml; defaults when absent).
    #[arg(long, requires = "zoo")]
    pub config: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "summary")]
    pub emit: EmitKind,
    /// Write the result here instead of standard output (required for export).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Size of a symbolic dimension, e.g. --dim B=8 (overrides the file's [dims]).
    #[arg(long = "dim", value_parser = parse_dim_override)]
    pub dims: Vec<(String, usize)>,
    /// Only these outputs (default: all).
    #[arg(long = "output")]
    pub outputs: Vec<String>,
    /// Compute dtype; parameters stay f32.
    #[arg(long, value_parser = parse_compute, default_value = "f32")]
    pub compute: LowerOptions,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let graph = match (&a.spec, &a.zoo) {
        (Some(path), _) => load_model_file(path)?.graph,
        (None, Some(name)) => {
            let text = match &a.config {
                Some(p) => {
                    Some(std::fs::read_to_string(p).with_context(|| format!("cannot read config {}", p.display()))?)
                }
                None => None,
            };
            afro_models::zoo::build(name, text.as_deref())?
        }
        (None, None) => anyhow::bail!("give a model file or --zoo NAME"),
    };
    if a.emit == EmitKind::Summary {
        return write(&a.out, afro_dsl::summary(&graph).as_bytes());
    }
    if a.emit == EmitKind::Export && a.out.is_none() {
        anyhow::bail!("--emit export writes a binary artifact: give --out FILE");
    }
    let what = match a.emit {
        EmitKind::Jaxpr => Emit::Jaxpr,
        EmitKind::Stablehlo => Emit::StableHlo,
        _ => Emit::Export,
    };
    with_python(|py| {
        let outs: Vec<&str> = a.outputs.iter().map(String::as_str).collect();
        let model = Model::lower(py, graph, (!outs.is_empty()).then_some(&outs[..]), a.compute)?;
        match emit(py, &model, what, &dims_map(&a.dims))? {
            Emitted::Text(t) => write(&a.out, t.as_bytes()),
            Emitted::Bytes { data, description } => {
                write(&a.out, &data)?;
                eprintln!("{description}; {} bytes", data.len());
                Ok(())
            }
        }
    })
}

/// Writes to `out` atomically (temp file + rename), or to standard output.
fn write(out: &Option<PathBuf>, data: &[u8]) -> anyhow::Result<()> {
    use std::io::Write;
    match out {
        None => {
            std::io::stdout().write_all(data)?;
            Ok(())
        }
        Some(p) => {
            crate::cmd::write_atomic(p, data)?;
            eprintln!("wrote {}", p.display());
            Ok(())
        }
    }
}

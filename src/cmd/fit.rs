//! `afro fit SPEC.toml`: trains a model file's loss on synthetic teacher-student data.
//!
//! A frozen teacher with the same spec (another seed) labels random N(0, 1) inputs: every input named in
//! `--target-from INPUT=OUTPUT` (default `target=pred`) is filled with the teacher's OUTPUT. The student
//! starts from its own initialisation and trains with the file's [optimizer] through the lowered, jitted
//! train step. It exercises the whole chain spec -> lowering -> optax -> jit on any machine.

use super::{dims_map, parse_compute, parse_dim_override, with_python};
use afro_dsl::{load_model_file, OptimizerSpec, Schedule};
use afro_lowering::emit::{example_inputs, resolve_dims};
use afro_lowering::error::PyResultExt;
use afro_lowering::{LowerOptions, Model, TrainStep};
use indicatif::{ProgressBar, ProgressStyle};
use pyo3::prelude::*;
use std::path::PathBuf;
use std::time::Instant;

fn parse_pair(s: &str) -> Result<(String, String), String> {
    let (a, b) = s.split_once('=').ok_or_else(|| format!("`{s}`: expected INPUT=OUTPUT"))?;
    Ok((a.trim().to_string(), b.trim().to_string()))
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A TOML model file with a scalar loss output.
    #[arg(default_value = "configs/models/mlp.toml")]
    pub spec: PathBuf,
    #[arg(long, default_value_t = 300)]
    pub steps: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The scalar output to minimise.
    #[arg(long, default_value = "loss")]
    pub loss: String,
    /// Inputs filled from the teacher's outputs.
    #[arg(long = "target-from", value_parser = parse_pair, default_value = "target=pred")]
    pub target_from: Vec<(String, String)>,
    /// Size of a symbolic dimension, e.g. --dim B=256.
    #[arg(long = "dim", value_parser = parse_dim_override)]
    pub dims: Vec<(String, usize)>,
    #[arg(long, value_parser = parse_compute, default_value = "f32")]
    pub compute: LowerOptions,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let spec = load_model_file(&a.spec)?;
    let graph = spec.graph;
    for (input, output) in &a.target_from {
        if graph.input_type(input).is_none() {
            anyhow::bail!("--target-from {input}={output}: model `{}` has no input `{input}`", graph.name);
        }
    }
    let optimizer = spec.optimizer.unwrap_or(OptimizerSpec {
        lr: 1e-3,
        schedule: Schedule::WarmupCosine { warmup_steps: 10, decay_steps: a.steps.max(11), end_value: 0.0 },
        ..OptimizerSpec::afro_default(a.steps.max(11), 10)
    });
    let dims = resolve_dims(&graph, &dims_map(&a.dims))?;
    with_python(|py| {
        let outs: Vec<&str> = a.target_from.iter().map(|(_, o)| o.as_str()).collect();
        let teacher = Model::lower(py, graph.clone(), Some(&outs), a.compute)?;
        let student = TrainStep::new(py, graph.clone(), &a.loss, &optimizer, a.compute)?;
        let run = || -> PyResult<(f64, f64, f64)> {
            let t_params = teacher.init(py, a.seed + 1)?;
            let mut params = teacher.init(py, a.seed)?.into_any();
            let mut state = student.init_state(py, &params)?;
            let rng = py.import("jax.random")?.call_method1("key", (a.seed,))?;
            let batch_for = |i: u64| -> PyResult<Bound<'_, pyo3::types::PyDict>> {
                let inputs = example_inputs(py, &teacher, &dims, 1000 + i)?;
                let labels = teacher.apply(py, t_params.as_any(), inputs.as_any(), None, false)?;
                for (input, output) in &a.target_from {
                    inputs.set_item(input, labels.get_item(output)?.expect("planned output"))?;
                }
                Ok(inputs)
            };
            let held_out = batch_for(1 << 30)?;
            let loss_of = |p: &Bound<'_, PyAny>| -> PyResult<f64> {
                let out = student.loss.bind(py).call1((p, &held_out, &rng, false))?;
                out.get_item(0)?.extract::<f64>()
            };
            let first = loss_of(&params)?;
            let bar = ProgressBar::new(a.steps);
            bar.set_style(
                ProgressStyle::with_template("fit [{bar:30}] {pos}/{len} {msg} {per_sec}")
                    .unwrap()
                    .progress_chars("=> "),
            );
            let t0 = Instant::now();
            for i in 0..a.steps {
                let batch = batch_for(i)?;
                let (p, s, m) = student.step(py, params, state, batch.as_any(), &rng)?;
                params = p;
                state = s;
                if i % 20 == 0 || i + 1 == a.steps {
                    let loss: f64 = m.get_item(&a.loss)?.expect("loss").extract()?;
                    if !loss.is_finite() {
                        bar.abandon();
                        return Err(pyo3::exceptions::PyFloatingPointError::new_err(format!(
                            "loss became {loss} at step {i}"
                        )));
                    }
                    bar.set_message(format!("loss {loss:.5}"));
                }
                bar.inc(1);
            }
            bar.finish();
            let secs = t0.elapsed().as_secs_f64();
            Ok((first, loss_of(&params)?, a.steps as f64 / secs))
        };
        let (first, last, rate) = run().py_context(py, "fit")?;
        let backend: String = py.import("jax")?.call_method0("default_backend")?.extract()?;
        println!(
            "model `{}` on {backend}: held-out {} {first:.5} -> {last:.5} after {} steps ({rate:.1} steps/s)",
            graph.name, a.loss, a.steps
        );
        if last >= first {
            anyhow::bail!("the loss did not fall ({first} -> {last}): check the optimizer settings");
        }
        Ok(())
    })
}

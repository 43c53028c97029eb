//! `afro bench parallel`: data-parallel train-step throughput on 1, 2, 4, 8 ... devices of this machine in one
//! process, with the scaling efficiency against one device (samples/s on N devices / (N x samples/s on one)).
//! Each device count is the pipeline's path: a mesh over the first N devices (`afro_lowering::Parallel`),
//! parameters and optimiser state replicated once, every step's host batch uploaded sharded on its leading axis.

use crate::cmd::{parse_compute, with_python};
use afro_dsl::{Graph, OptimizerSpec};
use afro_lowering::emit::example_inputs;
use afro_lowering::{LowerOptions, Model, Parallel, TrainStep};
use afro_models::afro::{afro_objective, AfroConfig};
use afro_models::encoder::EncoderConfig;
use afro_models::policy::{policy_objective, PolicyConfig};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::collections::BTreeMap;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Device counts to time (each at most the visible devices; larger ones are skipped with a note).
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    pub devices: Vec<usize>,
    /// Which train step.
    #[arg(long, value_enum, default_value = "afro")]
    pub case: Case,
    /// weak: the batch below is per device (the global batch grows with N); strong: it is the global batch.
    #[arg(long, value_enum, default_value = "weak")]
    pub scaling: Scaling,
    #[command(flatten)]
    pub batch: crate::bench::models::BatchArgs,
    /// Timed steps per round (after a compile step and a warm-up step), median of --rounds.
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    #[arg(long, value_parser = parse_compute, default_value = "f32")]
    pub compute: LowerOptions,
    /// Keep one batch on the devices instead of uploading a host batch every step.
    #[arg(long)]
    pub resident: bool,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum Case {
    Afro,
    Policy,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum Scaling {
    Weak,
    Strong,
}

struct Timing {
    compile_s: f64,
    step_s: f64,
}

/// Host copies (numpy) of example inputs with `rows` on the leading axis.
fn host_batch<'py>(py: Python<'py>, model: &Model, rows: usize) -> PyResult<Vec<(String, Bound<'py, PyAny>)>> {
    let np = py.import("numpy")?;
    let inputs = example_inputs(py, model, &BTreeMap::from([("B".to_string(), rows)]), 1)?;
    inputs.iter().map(|(k, v)| Ok((k.extract()?, np.call_method1("asarray", (v,))?))).collect()
}

fn time_on(py: Python<'_>, graph: &Graph, rows: usize, parallel: &Parallel, a: &Args) -> anyhow::Result<Timing> {
    let opt = OptimizerSpec::afro_default(10_000, 5);
    let mut step = TrainStep::new(py, graph.clone(), "loss", &opt, a.compute)?;
    step.distribute(py, parallel)?;
    let model = Model::lower(py, graph.clone(), Some(&["loss"]), a.compute)?;
    let params = model.init(py, 0)?.into_any();
    let state = step.init_state(py, &params)?;
    let (mut params, mut state) = (parallel.replicate(params)?, parallel.replicate(state)?);
    let host = host_batch(py, &model, rows)?;
    let upload = || -> PyResult<Bound<'_, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in &host {
            d.set_item(k, parallel.shard_batch(v)?)?;
        }
        Ok(d)
    };
    let resident = upload()?;
    let rng = py.import("jax.random")?.call_method1("key", (0,))?;
    let block = py.import("jax")?.getattr("block_until_ready")?;
    let mut run = |n: usize| -> anyhow::Result<f64> {
        let t0 = Instant::now();
        let mut loss = None;
        for _ in 0..n {
            let batch = if a.resident { resident.clone() } else { upload()? };
            let (p, s, m) = step.step(py, params.clone(), state.clone(), batch.as_any(), &rng)?;
            (params, state) = (p, s);
            loss = m.get_item("loss")?;
        }
        block.call1((&params,))?;
        let loss: f64 = loss.expect("at least one step").extract()?;
        anyhow::ensure!(loss.is_finite(), "loss is {loss}");
        Ok(t0.elapsed().as_secs_f64())
    };
    let compile_s = run(1)?;
    run(1)?;
    let mut rounds: Vec<f64> = (0..a.rounds.max(1)).map(|_| run(a.iters)).collect::<anyhow::Result<_>>()?;
    rounds.sort_by(f64::total_cmp);
    Ok(Timing { compile_s, step_s: rounds[rounds.len() / 2] / a.iters as f64 })
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.iters > 0 && !a.devices.is_empty(), "--iters must be positive and --devices name a count");
    anyhow::ensure!(a.devices.iter().all(|&n| n > 0), "--devices: counts must be at least 1");
    with_python(|py| {
        let jax = py.import("jax")?;
        let visible: usize = jax.call_method0("device_count")?.extract()?;
        let backend: String = jax.call_method0("default_backend")?.extract()?;
        let batch = a.batch.resolve(&backend);
        let (graph, per, unit) = match a.case {
            Case::Afro => {
                let cfg =
                    AfroConfig { points: batch.points, encoder: EncoderConfig::default(), ..AfroConfig::default() };
                (afro_objective(&cfg)?, batch.windows * batch.pairs, "frame pairs")
            }
            Case::Policy => {
                let cfg = PolicyConfig { points: batch.points, ..PolicyConfig::default() };
                (policy_objective(&cfg)?, batch.policy_batch, "sequences")
            }
        };
        let kind = crate::cmd::device_kind(py)?;
        println!(
            "afro bench parallel on {visible} x {backend} ({kind}), {:?} step, {:?} scaling, compute {:?}, {}",
            a.case,
            a.scaling,
            a.compute.compute,
            if a.resident { "batch resident on the devices" } else { "host batch uploaded every step" }
        );
        let mut rows = vec![];
        for &n in &a.devices {
            if n > visible {
                println!("skipping {n} devices: JAX sees {visible}");
                continue;
            }
            let global = if a.scaling == Scaling::Weak { per * n } else { per };
            if global % n != 0 {
                println!("skipping {n} devices: {global} {unit} do not split over them");
                continue;
            }
            let parallel = Parallel::new(py, n)?;
            let t = time_on(py, &graph, global, &parallel, &a)?;
            eprintln!("{n} devices: {:.2} ms per step", t.step_s * 1e3);
            rows.push((n, global, t));
        }
        let Some(base) = rows.iter().find(|r| r.0 == 1).map(|r| r.1 as f64 / r.2.step_s) else {
            anyhow::bail!("no 1-device baseline was timed (include 1 in --devices)");
        };
        println!("\n| devices | global batch ({unit}) | per device | first step (compile) s | step ms | samples/s | speedup | efficiency |");
        println!("|---|---|---|---|---|---|---|---|");
        for (n, global, t) in &rows {
            let rate = *global as f64 / t.step_s;
            println!(
                "| {n} | {global} | {} | {:.1} | {:.2} | {:.0} | {:.2} | {:.0}% |",
                global / n,
                t.compile_s,
                t.step_s * 1e3,
                rate,
                rate / base,
                100.0 * rate / (base * *n as f64)
            );
        }
        println!("\nefficiency = samples/s on N devices / (N x samples/s on 1 device)");
        Ok(())
    })
}

//! `afro bench models`: throughput of the AFRO pretraining step (pair lists, the baseline, and whole windows with
//! each frame encoded once, as the pipeline runs it; the ratio of the two is printed) and the DP3 policy train
//! step. Defaults are the paper's sizes (192 windows x 16 pairs, 512 points; policy batch 128).

use crate::cmd::{parse_compute, with_python};
use afro_dsl::{Graph, OptimizerSpec};
use afro_lowering::emit::example_inputs;
use afro_lowering::{LowerOptions, Model, TrainStep};
use afro_models::afro::{afro_objective, afro_window_objective, AfroConfig};
use afro_models::encoder::EncoderConfig;
use afro_models::policy::{policy_objective, PolicyConfig};
use pyo3::prelude::*;
use std::collections::BTreeMap;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub batch: BatchArgs,
    /// Timed steps per case (after one compile step and one warm-up step).
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    #[arg(long, value_parser = parse_compute, default_value = "f32")]
    pub compute: LowerOptions,
    /// The point-cloud encoder of both cases.
    #[arg(long, value_enum, default_value = "pointnet")]
    pub encoder: EncoderArg,
    /// Which train steps to time.
    #[arg(long, value_enum, default_value = "all")]
    pub case: CaseArg,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum CaseArg {
    All,
    /// The two AFRO pretraining steps (pairs, shared frames).
    Afro,
    /// The DP3 policy train step.
    Policy,
}

/// The batch shapes of both train-step benchmarks (`bench models`, `bench parallel`). Unset sizes are the
/// paper's on an accelerator and [`BatchArgs::CPU`]'s on a CPU (the paper's need ~27 GB there and fail).
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct BatchArgs {
    /// AFRO: windows per batch (x --pairs frame pairs each) [default: 192, on a CPU 16].
    #[arg(long)]
    pub windows: Option<usize>,
    /// Frame pairs per window [default: 16, on a CPU 8].
    #[arg(long)]
    pub pairs: Option<usize>,
    #[arg(long, default_value_t = 512)]
    pub points: usize,
    /// Policy: sequences per batch [default: 128, on a CPU 4].
    #[arg(long)]
    pub policy_batch: Option<usize>,
}

/// Batch sizes with every default filled in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Batch {
    pub windows: usize,
    pub pairs: usize,
    pub points: usize,
    pub policy_batch: usize,
}

impl BatchArgs {
    pub const PAPER: (usize, usize, usize) = (192, 16, 128);
    pub const CPU: (usize, usize, usize) = (16, 8, 4);

    /// The sizes for `backend` ("cpu" gets the small defaults); says so when a default was shrunk.
    pub fn resolve(&self, backend: &str) -> Batch {
        let cpu = backend == "cpu";
        let (w, p, b) = if cpu { Self::CPU } else { Self::PAPER };
        if cpu && (self.windows.is_none() || self.pairs.is_none() || self.policy_batch.is_none()) {
            println!(
                "no accelerator: unset sizes are the CPU's ({w} windows x {p} pairs, policy batch {b}; the paper's \
                 192 x 16 and 128 need ~27 GB)"
            );
        }
        Batch {
            windows: self.windows.unwrap_or(w),
            pairs: self.pairs.unwrap_or(p),
            points: self.points,
            policy_batch: self.policy_batch.unwrap_or(b),
        }
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum EncoderArg {
    Pointnet,
    PointTransformer,
}

struct Row {
    case: &'static str,
    batch: String,
    samples: usize,
    compile_s: f64,
    step_s: f64,
}

fn time_case(
    py: Python<'_>,
    graph: Graph,
    batch: usize,
    iters: usize,
    opts: LowerOptions,
) -> anyhow::Result<(f64, f64)> {
    let opt = OptimizerSpec::afro_default(10_000, 5);
    let step = TrainStep::new(py, graph.clone(), "loss", &opt, opts)?;
    let model = Model::lower(py, graph, Some(&["loss"]), opts)?;
    let mut params = model.init(py, 0)?.into_any();
    let mut state = step.init_state(py, &params)?;
    let inputs = example_inputs(py, &model, &BTreeMap::from([("B".to_string(), batch)]), 1)?;
    let rng = py.import("jax.random")?.call_method1("key", (0,))?;
    let mut run = |n: usize| -> anyhow::Result<f64> {
        let t0 = Instant::now();
        let mut loss = 0.0;
        for _ in 0..n {
            let (p, s, m) = step.step(py, params.clone(), state.clone(), inputs.as_any(), &rng)?;
            (params, state) = (p, s);
            loss = m.get_item("loss")?.expect("loss").extract::<f64>()?; // waits for the step
        }
        anyhow::ensure!(loss.is_finite(), "loss is {loss}");
        Ok(t0.elapsed().as_secs_f64())
    };
    let compile = run(1)?;
    run(1)?;
    Ok((compile, run(iters)? / iters as f64))
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.iters > 0, "--iters must be positive");
    let encoder = match a.encoder {
        EncoderArg::Pointnet => EncoderConfig::default(),
        EncoderArg::PointTransformer => EncoderConfig::point_transformer(),
    };
    with_python(|py| {
        let jax = py.import("jax")?;
        let kind = crate::cmd::device_kind(py)?;
        let backend: String = jax.call_method0("default_backend")?.extract()?;
        println!("afro bench models on {backend} ({kind}), compute {:?}, encoder {:?}", a.compute.compute, a.encoder);
        let batch = a.batch.resolve(&backend);
        anyhow::ensure!(
            batch.windows * batch.pairs > 1 && batch.pairs > 0 && batch.policy_batch > 1,
            "batch sizes must exceed 1"
        );
        let afro_cfg = AfroConfig { points: batch.points, encoder: encoder.clone(), ..AfroConfig::default() };
        let afro = afro_objective(&afro_cfg)?;
        let afro_windows = afro_window_objective(&afro_cfg, batch.pairs)?;
        let policy = policy_objective(&PolicyConfig { points: batch.points, encoder, ..PolicyConfig::default() })?;
        let pairs = batch.windows * batch.pairs;
        let mut rows = vec![];
        let mut ratio = None;
        if a.case != CaseArg::Policy {
            let label = format!("{} windows x {} pairs", batch.windows, batch.pairs);
            let (c, pair_step) = time_case(py, afro, pairs, a.iters, a.compute)?;
            let case = "afro_pretrain_step (pairs)";
            rows.push(Row { case, batch: label.clone(), samples: pairs, compile_s: c, step_s: pair_step });
            let (c, window_step) = time_case(py, afro_windows, batch.windows, a.iters, a.compute)?;
            let case = "afro_pretrain_step (shared frames)";
            rows.push(Row { case, batch: label, samples: pairs, compile_s: c, step_s: window_step });
            ratio = Some(pair_step / window_step);
        }
        if a.case != CaseArg::Afro {
            let (c, s) = time_case(py, policy, batch.policy_batch, a.iters, a.compute)?;
            rows.push(Row {
                case: "policy_train_step",
                batch: batch.policy_batch.to_string(),
                samples: batch.policy_batch,
                compile_s: c,
                step_s: s,
            });
        }
        println!("\n| case | batch | points | first step (compile) s | step ms | steps/s | samples/s |");
        println!("|---|---|---|---|---|---|---|");
        for r in rows {
            println!(
                "| {} | {} | {} | {:.1} | {:.2} | {:.2} | {:.0} |",
                r.case,
                r.batch,
                batch.points,
                r.compile_s,
                r.step_s * 1e3,
                1.0 / r.step_s,
                r.samples as f64 / r.step_s
            );
        }
        if let Some(ratio) = ratio {
            println!(
                "\nshared frames vs pairs: {ratio:.2}x the pairs/s ({} frames encoded per window instead of {})",
                batch.pairs + 1,
                2 * batch.pairs
            );
        }
        println!(
            "samples: frame pairs for AFRO (pairs: each encodes its 2 frames with the online and the teacher \
             encoder; shared frames: each frame of a window once), episodes' windows for the policy"
        );
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unset_sizes_are_the_papers_on_an_accelerator_and_small_on_a_cpu() {
        let unset = BatchArgs { windows: None, pairs: None, points: 512, policy_batch: None };
        let paper = Batch { windows: 192, pairs: 16, points: 512, policy_batch: 128 };
        assert_eq!(unset.resolve("gpu"), paper);
        assert_eq!(unset.resolve("cpu"), Batch { windows: 16, pairs: 8, points: 512, policy_batch: 4 });
        let given = BatchArgs { windows: Some(64), policy_batch: Some(32), ..unset };
        assert_eq!(given.resolve("cpu"), Batch { windows: 64, pairs: 8, points: 512, policy_batch: 32 });
        assert_eq!(given.resolve("gpu"), Batch { windows: 64, policy_batch: 32, ..paper });
    }
}

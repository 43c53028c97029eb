//! AFRO on synthetic moving point clouds: the loss falls and the features keep their spread; the teacher
//! starts as a copy of the online encoder and follows it by EMA after every step, as the pipeline does.
//! The MSE ablation does not collapse here either (measured: 600 steps, loss 2.94 -> 0.0095, feature std
//! 0.186 -> 0.265; VICReg 0.186 -> 0.323): with the FDM as a predictor and an EMA target this is BYOL's
//! setting, which is known to avoid collapse, so no test claims the paper's collapse.

use afro_dsl::{OptimizerSpec, Schedule};
use afro_lowering::pyenv::start_python;
use afro_lowering::teacher::{copy_into_teacher, teacher_ema};
use afro_lowering::{LowerOptions, Model, TrainStep};
use afro_models::afro::{afro_objective, AfroConfig, PredictionLoss, ENCODER, TARGET_ENCODER};
use afro_models::dit::FdmConfig;
use afro_models::encoder::EncoderConfig;
use afro_models::idm::IdmConfig;
use afro_models::pointnet::PointNetConfig;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn config(loss: PredictionLoss) -> AfroConfig {
    AfroConfig {
        points: 32,
        encoder: EncoderConfig {
            pointnet: PointNetConfig { widths: vec![16, 32, 64], out: 16, ..PointNetConfig::default() },
            ..EncoderConfig::default()
        },
        idm: IdmConfig { hidden: vec![32, 32], d_act: 4 },
        fdm: FdmConfig { hidden: 32, depth: 1, heads: 2, freq: 32, zero_init_output: false, ..FdmConfig::default() },
        loss,
        ..AfroConfig::default()
    }
}

/// Point clouds of boxes of random size at random places, and the same boxes moved by a random velocity.
fn moving_boxes<'py>(py: Python<'py>, seed: u64, batch: usize) -> PyResult<Bound<'py, PyDict>> {
    let random = py.import("jax.random")?;
    let key = random.call_method1("key", (seed,))?;
    let k = |i: u64| random.call_method1("fold_in", (&key, i));
    let unit = random.call_method1("uniform", (k(0)?, (batch, 32, 3), "float32", -1.0, 1.0))?;
    let size = random.call_method1("uniform", (k(1)?, (batch, 1, 3), "float32", 0.2, 1.0))?;
    let centre = random.call_method1("uniform", (k(2)?, (batch, 1, 3), "float32", -1.0, 1.0))?;
    let velocity = random.call_method1("uniform", (k(3)?, (batch, 1, 3), "float32", -0.5, 0.5))?;
    let obs_t = unit.mul(size)?.add(centre)?;
    let out = PyDict::new(py);
    out.set_item("obs_tk", obs_t.add(velocity)?)?;
    out.set_item("obs_t", obs_t)?;
    Ok(out)
}

/// (first loss, last loss, first feature std, last feature std) after `steps` steps with EMA 0.99.
fn train(loss: PredictionLoss, steps: usize) -> (f64, f64, f64, f64) {
    start_python().unwrap();
    let g = afro_objective(&config(loss)).unwrap();
    Python::attach(|py| -> PyResult<(f64, f64, f64, f64)> {
        let opt =
            OptimizerSpec { lr: 1e-3, schedule: Schedule::Constant, ..OptimizerSpec::afro_default(steps as u64, 1) };
        let step = TrainStep::new(py, g.clone(), "loss", &opt, LowerOptions::default()).unwrap();
        let model = Model::lower(py, g.clone(), None, LowerOptions::default()).unwrap();
        let params = model.init(py, 0)?;
        let params = copy_into_teacher(&params, ENCODER, TARGET_ENCODER)?;
        let mut params = params.into_any();
        let mut state = step.init_state(py, &params)?;
        let ema = teacher_ema(py, ENCODER, TARGET_ENCODER)?;
        let rng_mod = py.import("jax.random")?;
        let (mut first, mut last) = ((0.0, 0.0), (0.0, 0.0));
        for i in 0..steps {
            let batch = moving_boxes(py, i as u64, 64)?;
            let rng = rng_mod.call_method1("key", (i as u64,))?;
            let (p, s, m) = step.step(py, params, state, batch.as_any(), &rng)?;
            let metrics =
                (m.get_item("loss")?.unwrap().extract::<f64>()?, m.get_item("feature_std")?.unwrap().extract::<f64>()?);
            if i == 0 {
                first = metrics;
            }
            last = metrics;
            let p = ema.bind(py).call1((p, 0.99))?;
            (params, state) = (p, s);
        }
        Ok((first.0, last.0, first.1, last.1))
    })
    .unwrap()
}

#[test]
fn afro_loss_falls_without_collapse() {
    let (l0, l1, s0, s1) = train(PredictionLoss::Vicreg, 150);
    eprintln!("vicreg: loss {l0:.4} -> {l1:.4}, feature std {s0:.4} -> {s1:.4}");
    assert!(l1 < l0, "loss {l0} -> {l1}");
    assert!(s1 > 0.5 * s0, "features collapsed: std {s0} -> {s1}");
}

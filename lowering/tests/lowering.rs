//! Lowering through the embedded interpreter: trace counts, vmap against a loop, TOML/Rust parity at the
//! jaxpr level, train step, EMA, mixed precision and call-time errors.

use afro_dsl::{load_model_file, samples, Dim, Graph, ModelBuilder, OptimizerSpec, Schedule};
use afro_lowering::emit::{emit, example_inputs, Emit, Emitted};
use afro_lowering::testing::with_py;
use afro_lowering::{ema_update, LowerOptions, Model, TrainStep};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::collections::BTreeMap;
use std::path::PathBuf;

fn repo_file(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

fn max_abs<'py>(py: Python<'py>, a: &Bound<'py, PyAny>, b: &Bound<'py, PyAny>) -> PyResult<f64> {
    py.import("jax.numpy")?.call_method1("max", (a.sub(b)?.call_method0("__abs__")?,))?.extract()
}

fn dims(b: usize) -> BTreeMap<String, usize> {
    BTreeMap::from([("B".to_string(), b)])
}

#[test]
fn one_trace_per_spec_and_shape() {
    with_py(|py| {
        let model = Model::lower(py, samples::mlp().unwrap(), Some(&["pred"]), LowerOptions::default()).unwrap();
        let params = model.init(py, 0)?;
        let base = model.trace_count();
        let x4 = example_inputs(py, &model, &dims(4), 0)?;
        for _ in 0..3 {
            model.apply(py, params.as_any(), x4.as_any(), None, false)?;
        }
        assert_eq!(model.trace_count(), base + 1, "same shape: one trace");
        let x7 = example_inputs(py, &model, &dims(7), 0)?;
        model.apply(py, params.as_any(), x7.as_any(), None, false)?;
        model.apply(py, params.as_any(), x7.as_any(), None, false)?;
        assert_eq!(model.trace_count(), base + 2, "a new batch size traces once more");
        Ok(())
    })
}

/// A DiT block with random (not zero) modulation weights, so the block is not the identity.
fn dit_with_random_params<'py>(py: Python<'py>, model: &Model) -> PyResult<Bound<'py, PyDict>> {
    let params = model.init(py, 3)?;
    let random = py.import("jax.random")?;
    let name = "block.adaLN_modulation.1.weight";
    let shape = params.get_item(name)?.unwrap().getattr("shape")?;
    let w = random.call_method1("normal", (random.call_method1("key", (9,))?, shape))?.mul(0.1)?;
    params.set_item(name, w)?;
    Ok(params)
}

#[test]
fn vmap_equals_a_loop_over_the_batch() {
    with_py(|py| {
        let g = afro_models::dit::block_graph(32, 4, 3).unwrap();
        let model = Model::lower(py, g, Some(&["y"]), LowerOptions::default()).unwrap();
        let params = dit_with_random_params(py, &model)?;
        let jax = py.import("jax")?;
        let random = py.import("jax.random")?;
        let key = random.call_method1("key", (1,))?;
        let (n, b) = (5, 2);
        let x = random.call_method1("normal", (random.call_method1("fold_in", (&key, 1))?, (n, b, 3, 32)))?;
        let c = random.call_method1("normal", (random.call_method1("fold_in", (&key, 2))?, (n, b, 32)))?;
        let inputs = PyDict::new(py);
        inputs.set_item("x", &x)?;
        inputs.set_item("c", &c)?;
        let kw = PyDict::new(py);
        kw.set_item("in_axes", (py.None(), 0))?;
        let vmapped = jax.getattr("vmap")?.call((model.apply_fn.bind(py),), Some(&kw))?;
        let batched = vmapped.call1((&params, &inputs))?.get_item("y")?;
        assert_eq!(batched.getattr("shape")?.extract::<Vec<usize>>()?, vec![n, b, 3, 32]);
        for i in 0..n {
            let one = PyDict::new(py);
            one.set_item("x", x.get_item(i)?)?;
            one.set_item("c", c.get_item(i)?)?;
            let yi = model.apply(py, params.as_any(), one.as_any(), None, false)?.get_item("y")?.unwrap();
            let d = max_abs(py, &yi, &batched.get_item(i)?)?;
            assert!(d < 1e-5, "sample {i}: vmap and loop differ by {d}");
        }
        // The block is not the identity with these weights (the comparison above is not vacuous).
        let y0 = batched.get_item(0)?;
        assert!(max_abs(py, &y0, &x.get_item(0)?)? > 1e-3);
        Ok(())
    })
}

#[test]
fn dit_block_is_identity_at_init() {
    with_py(|py| {
        let model =
            Model::lower(py, afro_models::dit::block_graph(32, 4, 3).unwrap(), Some(&["y"]), LowerOptions::default())
                .unwrap();
        let params = model.init(py, 0)?;
        let inputs = example_inputs(py, &model, &dims(2), 4)?;
        let y = model.apply(py, params.as_any(), inputs.as_any(), None, false)?.get_item("y")?.unwrap();
        assert_eq!(max_abs(py, &y, &inputs.get_item("x")?.unwrap())?, 0.0, "AdaLN-Zero gates are zero at init");
        Ok(())
    })
}

#[test]
fn toml_and_rust_models_lower_to_the_same_jaxpr() {
    with_py(|py| {
        let from_toml = load_model_file(&repo_file("configs/models/mlp.toml")).unwrap().graph;
        let text = |g: Graph| -> String {
            let m = Model::lower(py, g, None, LowerOptions::default()).unwrap();
            match emit(py, &m, Emit::Jaxpr, &dims(8)).unwrap() {
                Emitted::Text(t) => t,
                Emitted::Bytes { .. } => unreachable!(),
            }
        };
        let (a, b) = (text(from_toml), text(samples::mlp().unwrap()));
        assert!(a.contains("dot_general"), "{a}");
        assert_eq!(a, b);
        Ok(())
    })
}

#[test]
fn train_step_lowers_the_loss_and_ema_follows_the_formula() {
    with_py(|py| {
        let g = samples::mlp().unwrap();
        let opt = OptimizerSpec { lr: 1e-2, schedule: Schedule::Constant, ..OptimizerSpec::afro_default(100, 5) };
        let step = TrainStep::new(py, g.clone(), "loss", &opt, LowerOptions::default()).unwrap();
        let model = Model::lower(py, g, Some(&["loss"]), LowerOptions::default()).unwrap();
        let batch = example_inputs(py, &model, &dims(64), 5)?;
        let mut params = model.init(py, 0)?.into_any();
        let mut state = step.init_state(py, &params)?;
        let rng = py.import("jax.random")?.call_method1("key", (0,))?;
        let mut losses = vec![];
        for _ in 0..60 {
            let (p, s, m) = step.step(py, params, state, batch.as_any(), &rng)?;
            losses.push(m.get_item("loss")?.unwrap().extract::<f64>()?);
            assert!(m.get_item("grad_norm")?.unwrap().extract::<f64>()? >= 0.0);
            (params, state) = (p, s);
        }
        assert!(losses[59] < 0.5 * losses[0], "loss {} -> {}", losses[0], losses[59]);

        let ema = ema_update(py)?;
        let jnp = py.import("jax.numpy")?;
        let target = PyDict::new(py);
        target.set_item("w", jnp.call_method1("full", ((3,), 2.0))?)?;
        let online = PyDict::new(py);
        online.set_item("w", jnp.call_method1("full", ((3,), 4.0))?)?;
        let out = ema.bind(py).call1((target, online, 0.75))?;
        let w: Vec<f64> = out.get_item("w")?.call_method0("tolist")?.extract()?;
        assert_eq!(w, vec![0.75 * 2.0 + 0.25 * 4.0; 3]);
        Ok(())
    })
}

#[test]
fn bf16_compute_returns_f32_close_to_f32() {
    with_py(|py| {
        let g = afro_models::dit::block_graph(32, 4, 3).unwrap();
        let f32m = Model::lower(py, g.clone(), Some(&["y"]), LowerOptions::default()).unwrap();
        let bf16 = Model::lower(py, g, Some(&["y"]), LowerOptions { compute: afro_dsl::DType::Bf16 }).unwrap();
        let params = dit_with_random_params(py, &f32m)?;
        let inputs = example_inputs(py, &f32m, &dims(4), 6)?;
        let a = f32m.apply(py, params.as_any(), inputs.as_any(), None, false)?.get_item("y")?.unwrap();
        let b = bf16.apply(py, params.as_any(), inputs.as_any(), None, false)?.get_item("y")?.unwrap();
        assert_eq!(b.getattr("dtype")?.str()?.to_string(), "float32");
        let scale: f64 = py.import("jax.numpy")?.call_method1("max", (a.call_method0("__abs__")?,))?.extract()?;
        let d = max_abs(py, &a, &b)?;
        assert!(d / scale < 3e-2 && d > 0.0, "bf16 vs f32 relative difference {}", d / scale);
        Ok(())
    })
}

#[test]
fn call_time_errors_name_the_cause() {
    with_py(|py| {
        let mut b = ModelBuilder::new("two_inputs");
        let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("feat", 3)]).unwrap();
        let y = b.input_f32("y", vec![Dim::sym("batch", "B"), Dim::new("feat", 3)]).unwrap();
        let s = b.add(&x, &y).unwrap();
        let n = b.random_normal(vec![Dim::new("feat", 3)], afro_dsl::DType::F32).unwrap();
        let z = b.add(&s, &n).unwrap();
        b.output("z", &z).unwrap();
        let model = Model::lower(py, b.finish().unwrap(), None, LowerOptions::default()).unwrap();
        let params = model.init(py, 0)?;
        let jnp = py.import("jax.numpy")?;
        let err = |inputs: &Bound<'_, PyDict>, rng: bool| -> String {
            let key = py.import("jax.random").unwrap().call_method1("key", (0,)).unwrap();
            let r = model.apply(py, params.as_any(), inputs.as_any(), rng.then_some(&key), false);
            afro_lowering::error::describe(py, &r.expect_err("must fail"))
        };
        let inputs = PyDict::new(py);
        inputs.set_item("x", jnp.call_method1("ones", ((2, 3),))?)?;
        assert!(err(&inputs, true).contains("needs input `y`"));
        inputs.set_item("y", jnp.call_method1("ones", ((5, 3),))?)?;
        let e = err(&inputs, true);
        assert!(e.contains("symbol B is 2 from an earlier input but 5 here"), "{e}");
        inputs.set_item("y", jnp.call_method1("ones", ((2, 4),))?)?;
        let e = err(&inputs, true);
        assert!(e.contains("input `y`: expected [batch=B, feat=3] f32, got shape [2, 4]"), "{e}");
        inputs.set_item("y", jnp.call_method1("ones", ((2, 3),))?)?;
        let e = err(&inputs, false);
        assert!(e.contains("draws random numbers: pass an rng key"), "{e}");
        let ok = model.apply(
            py,
            params.as_any(),
            inputs.as_any(),
            Some(&py.import("jax.random")?.call_method1("key", (0,))?),
            false,
        );
        assert!(ok.is_ok());
        // A non-scalar loss is refused before tracing.
        let e = afro_lowering::loss_fn(py, samples::mlp().unwrap(), "pred", LowerOptions::default()).err().unwrap();
        assert!(e.to_string().contains("loss output `pred` must be a float scalar"), "{e}");
        Ok(())
    })
}

#[test]
fn frozen_parameters_get_no_update_and_shared_parameters_one_gradient() {
    with_py(|py| {
        // y = (x @ W) @ W (W shared by two uses) + t, where t is frozen; loss = mean(y^2).
        let mut b = ModelBuilder::new("tied");
        let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("f", 4)]).unwrap();
        let w = b
            .param(
                "w",
                vec![Dim::new("f", 4), Dim::new("f", 4)],
                afro_dsl::DType::F32,
                afro_dsl::Init::Normal { std: 0.5 },
            )
            .unwrap();
        let h = b.matmul(&x, &w).unwrap();
        let w2 = b
            .reuse(|b| {
                b.param("w", vec![Dim::new("f", 4), Dim::new("f", 4)], afro_dsl::DType::F32, afro_dsl::Init::Zeros)
            })
            .unwrap();
        let h2 = b.matmul(&h, &w2).unwrap();
        let t = b.frozen(|b| b.param("t", vec![Dim::new("f", 4)], afro_dsl::DType::F32, afro_dsl::Init::Ones)).unwrap();
        let y = b.add(&h2, &t).unwrap();
        let sq = b.square(&y).unwrap();
        let loss = b.mean_all(&sq).unwrap();
        b.output("loss", &loss).unwrap();
        let g = b.finish().unwrap();
        assert_eq!(g.params.len(), 2, "the reused weight is one parameter");
        assert_eq!(g.trainable_params(), vec!["w"]);
        let opt = OptimizerSpec { lr: 1e-2, schedule: Schedule::Constant, ..OptimizerSpec::afro_default(100, 5) };
        let step = TrainStep::new(py, g.clone(), "loss", &opt, LowerOptions::default()).unwrap();
        let model = Model::lower(py, g, None, LowerOptions::default()).unwrap();
        let params = model.init(py, 0)?;
        let batch = example_inputs(py, &model, &dims(8), 1)?;
        let state = step.init_state(py, params.as_any())?;
        // Adam's state holds moments for `w` only.
        let leaves = py.import("jax.tree_util")?.call_method1("tree_leaves", (&state,))?;
        let sizes: Vec<usize> = leaves.try_iter()?.map(|l| l?.getattr("size")?.extract()).collect::<PyResult<_>>()?;
        assert_eq!(sizes.iter().filter(|&&s| s == 16).count(), 2, "mu and nu of w: {sizes:?}");
        assert!(!sizes.contains(&4), "no state for the frozen t: {sizes:?}");
        let w0: Vec<f64> = params.get_item("w")?.unwrap().call_method0("ravel")?.call_method0("tolist")?.extract()?;
        let rng = py.import("jax.random")?.call_method1("key", (0,))?;
        let (p, _, _) = step.step(py, params.copy()?.into_any(), state, batch.as_any(), &rng)?;
        let t1: Vec<f64> = p.get_item("t")?.call_method0("tolist")?.extract()?;
        let w1: Vec<f64> = p.get_item("w")?.call_method0("ravel")?.call_method0("tolist")?.extract()?;
        assert_eq!(t1, vec![1.0; 4], "frozen parameter unchanged");
        assert!(w0.iter().zip(&w1).all(|(a, b)| a != b), "every entry of w moved");
        Ok(())
    })
}

#[test]
fn parameter_groups_train_at_their_own_learning_rate() {
    with_py(|py| {
        let mut b = ModelBuilder::new("groups");
        let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("f", 4)]).unwrap();
        let h = b.linear("enc", &x, Dim::new("h", 8), afro_dsl::LinearInit::Torch, true).unwrap();
        let y = b.linear("head", &h, Dim::new("o", 2), afro_dsl::LinearInit::Torch, true).unwrap();
        let sq = b.square(&y).unwrap();
        let loss = b.mean_all(&sq).unwrap();
        b.output("loss", &loss).unwrap();
        let g = b.finish().unwrap();
        let opt = OptimizerSpec {
            lr: 1e-2,
            weight_decay: 0.0,
            schedule: Schedule::Constant,
            groups: vec![afro_dsl::ParamGroup { prefix: "enc.".into(), lr: 1e-8 }],
            ..OptimizerSpec::afro_default(100, 5)
        };
        let step = TrainStep::new(py, g.clone(), "loss", &opt, LowerOptions::default()).unwrap();
        let model = Model::lower(py, g, None, LowerOptions::default()).unwrap();
        let params = model.init(py, 0)?;
        let flat = |p: &Bound<'_, PyAny>, n: &str| -> PyResult<Vec<f64>> {
            p.get_item(n)?.call_method0("ravel")?.call_method0("tolist")?.extract()
        };
        let (enc0, head0) = (flat(params.as_any(), "enc.weight")?, flat(params.as_any(), "head.weight")?);
        let batch = example_inputs(py, &model, &dims(16), 1)?;
        let state = step.init_state(py, params.as_any())?;
        let rng = py.import("jax.random")?.call_method1("key", (0,))?;
        let (p, _, _) = step.step(py, params.copy()?.into_any(), state, batch.as_any(), &rng)?;
        // Adam's first step moves each entry by about lr.
        let moved = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).collect::<Vec<f64>>();
        let enc = moved(&enc0, &flat(&p, "enc.weight")?);
        let head = moved(&head0, &flat(&p, "head.weight")?);
        assert!(enc.iter().all(|d| *d < 1e-7), "encoder group moved {enc:?}");
        assert!(head.iter().all(|d| *d > 1e-3), "head moved {head:?}");
        Ok(())
    })
}

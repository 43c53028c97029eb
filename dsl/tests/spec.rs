//! Spec building and checking: TOML/Rust parity, shape errors with path and shapes, bad files.

use afro_dsl::*;
use std::path::PathBuf;

fn repo_file(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

#[test]
fn toml_mlp_equals_rust_mlp() {
    let from_toml = load_model_file(&repo_file("configs/models/mlp.toml")).unwrap();
    let from_rust = samples::mlp().unwrap();
    assert_eq!(from_toml.graph, from_rust);
    // 3*64+64 + 64*64+64 + 64*10+10, written out from the layer widths.
    assert_eq!(from_rust.param_count(), Some(3 * 64 + 64 + 64 * 64 + 64 + 64 * 10 + 10));
    let names: Vec<&str> = from_rust.params.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias", "net.4.weight", "net.4.bias"]);
    assert!(from_toml.optimizer.is_some());
}

#[test]
fn linear_shape_mismatch_names_path_and_both_shapes() {
    let mut b = ModelBuilder::new("bad");
    let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("feat", 3)]).unwrap();
    let w = b
        .scoped("encoder", |b| b.param("w", vec![Dim::new("feat", 4), Dim::new("out", 2)], DType::F32, Init::Zeros))
        .unwrap();
    let err = b.scoped("encoder", |b| b.scoped("fc2", |b| b.matmul(&x, &w))).unwrap_err().to_string();
    assert!(err.contains("`encoder.fc2`"), "{err}");
    assert!(err.contains("(mat_mul)"), "{err}");
    assert!(err.contains("[batch=B, feat=3] f32"), "{err}");
    assert!(err.contains("[feat=4, out=2] f32"), "{err}");
}

#[test]
fn broadcast_requires_matching_names() {
    let mut b = ModelBuilder::new("bad");
    let x = b.input_f32("x", vec![Dim::new("a", 4), Dim::new("b", 3)]).unwrap();
    let y = b.input_f32("y", vec![Dim::new("c", 3)]).unwrap();
    let err = b.add(&x, &y).unwrap_err().to_string();
    assert!(err.contains("cannot broadcast dimension b=3 against c=3"), "{err}");
    // A size-1 dimension broadcasts whatever its name.
    let one = b.input_f32("one", vec![Dim::new("a", 4), Dim::new("z", 1)]).unwrap();
    assert_eq!(b.add(&x, &one).unwrap().ty, x.ty);
}

#[test]
fn op_rules_reject_bad_specs() {
    let mut b = ModelBuilder::new("bad");
    let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("ch", 6), Dim::new("len", 16)]).unwrap();
    let msg = |r: Result<Tensor>| r.unwrap_err().to_string();
    assert!(msg(b.group_norm("gn", &x, 4, 1e-5)).contains("4 groups do not divide 6 channels"));
    assert!(msg(b.reduce(ReduceKind::Max, &x, &["points"])).contains("no dimension named `points`"));
    assert!(msg(b.slice(&x, "len", 10, 8)).contains("slice [10, 18) is outside `len` of size 16"));
    assert!(msg(b.reshape(&x, vec![Dim::sym("batch", "B"), Dim::new("flat", 95)])).contains("element counts differ"));
    assert!(msg(b.top_k(&x, "len", 17, true, "nn")).contains("k = 17 must be in 1..=16"));
    let q = b.input_f32("q", vec![Dim::new("t", 5), Dim::new("e", 10)]).unwrap();
    assert!(msg(b.attention(&q, &q, &q, 4, false)).contains("4 heads do not divide 10 features"));
    let i = b.input("i", DType::F32, vec![Dim::new("m", 2)]).unwrap();
    assert!(msg(b.gather(&q, &i, "t")).contains("indices must be i32"));
    // conv output length: (16 + 2*1 - 5)/2 + 1 = 7
    let y = b.conv1d("conv", &x, Dim::new("out", 8), 5, 2, 1, "len2").unwrap();
    assert_eq!(y.ty.dims[2], Dim::new("len2", 7));
    // conv-transpose output length: (16 - 1)*2 - 2*1 + (4 - 1) + 0 + 1 = 32
    let z = b.conv_transpose1d("up", &x, Dim::new("out", 3), 4, 2, 1, 0, "len2").unwrap();
    assert_eq!(z.ty.dims[2], Dim::new("len2", 32));
    // parameter names are unique per scope
    assert!(msg(b.conv1d("conv", &x, Dim::new("out", 8), 5, 2, 1, "len2")).contains("`conv.weight` is defined twice"));
}

#[test]
fn farthest_point_sample_rules() {
    let mut b = ModelBuilder::new("fps");
    let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("pts", 10), Dim::new("xyz", 3)]).unwrap();
    let msg = |r: Result<Tensor>| r.unwrap_err().to_string();
    let y = b.farthest_point_sample(&x, "pts", 4, "sel").unwrap();
    assert_eq!(y.ty, TensorType::new(DType::I32, vec![Dim::sym("batch", "B"), Dim::new("sel", 4)]));
    // k = n is allowed (a permutation), one more is not; neither is k = 0.
    assert!(b.farthest_point_sample(&x, "pts", 10, "sel").is_ok());
    let e = msg(b.farthest_point_sample(&x, "pts", 11, "sel"));
    assert!(e.contains("(farthest_point_sample)") && e.contains("k = 11 must be in 1..=10 (size of `pts`)"), "{e}");
    assert!(msg(b.farthest_point_sample(&x, "pts", 0, "sel")).contains("k = 0 must be in 1..=10"));
    let e = msg(b.farthest_point_sample(&x, "batch", 2, "sel"));
    assert!(e.contains("`batch` must be the second-to-last dimension") && e.contains("is `pts`"), "{e}");
    let e = msg(b.farthest_point_sample(&x, "xyz", 2, "sel"));
    assert!(e.contains("`xyz` must be the second-to-last dimension"), "{e}");
    let i = b.input("i", DType::I32, vec![Dim::new("pts", 10), Dim::new("xyz", 3)]).unwrap();
    let e = msg(b.farthest_point_sample(&i, "pts", 2, "sel"));
    assert!(e.contains("needs a floating-point tensor") && e.contains("[pts=10, xyz=3] i32"), "{e}");
    let flat = b.input_f32("flat", vec![Dim::new("pts", 10)]).unwrap();
    assert!(msg(b.farthest_point_sample(&flat, "pts", 2, "sel")).contains("needs points and coordinates"));
    assert!(msg(b.farthest_point_sample(&x, "pts", 2, "batch")).contains("dimension name `batch` appears twice"));
}

#[test]
fn toml_errors_name_the_cause() {
    let base = |layer: &str| {
        format!(
            "[model]\nname = \"m\"\n[[input]]\nname = \"x\"\nshape = [\"batch:B\", \"feat:3\"]\n{layer}\n[outputs]\ny = \"l\"\n"
        )
    };
    let err = |s: String| parse_model(&s).unwrap_err().to_string();
    let e = err(base("[[layer]]\nname = \"l\"\nop = \"linear\"\ninput = \"x\"\nout = \"h:4\"\nsise = 3"));
    assert!(e.contains("layer `l`") && e.contains("unknown field `sise`"), "{e}");
    let e = err(base("[[layer]]\nname = \"l\"\nop = \"lineer\"\ninput = \"x\""));
    assert!(e.contains("layer `l`") && e.contains("lineer"), "{e}");
    let e = err(base("[[layer]]\nname = \"l\"\nop = \"gelu\"\ninput = \"y\""));
    assert!(e.contains("unknown value `y`"), "{e}");
    let e = err(base("[[layer]]\nname = \"l\"\nop = \"linear\"\ninput = \"x\"\nout = \"h:0\""));
    assert!(e.contains("size 0"), "{e}");
    let e = err(base("[[layer]]\nname = \"l\"\nop = \"layer_norm\"\ninput = \"x\"\ndim = \"hidden\""));
    assert!(e.contains("`l` (layer_norm)") && e.contains("no dimension named `hidden`"), "{e}");
    let e = err(base("[[layer]]\nname = \"l\"\nop = \"gelu\"\ninput = \"x\"").replace("[model]", "[modle]"));
    assert!(e.contains("modle"), "{e}");
    let e = err(base("[[layer]]\nname = \"l\"\nop = \"gelu\"\ninput = \"x\"\n[optimizer]\nlr = -1.0"));
    assert!(e.contains("lr must be positive"), "{e}");
    let missing = load_model_file(std::path::Path::new("/nonexistent/model.toml")).unwrap_err().to_string();
    assert!(missing.contains("cannot read model file /nonexistent/model.toml"), "{missing}");
}

#[test]
fn reuse_shares_parameters_and_checks_their_type() {
    let mut b = ModelBuilder::new("tied");
    let x = b.input_f32("x", vec![Dim::sym("batch", "B"), Dim::new("f", 4)]).unwrap();
    let h = b.linear("fc", &x, Dim::new("f", 4), LinearInit::Torch, true).unwrap();
    let h2 = b.reuse(|b| b.linear("fc", &h, Dim::new("f", 4), LinearInit::Torch, true)).unwrap();
    assert_eq!(h2.ty, h.ty);
    let e = b.linear("fc", &h, Dim::new("f", 4), LinearInit::Torch, true).unwrap_err().to_string();
    assert!(e.contains("`fc.weight` is defined twice"), "{e}");
    let e = b.reuse(|b| b.linear("fc", &h, Dim::new("g", 5), LinearInit::Torch, true)).unwrap_err().to_string();
    assert!(e.contains("shared parameter is [f=4, f=4] f32, this use needs [f=4, g=5] f32"), "{e}");
    let e = b.reuse(|b| b.linear("other", &h, Dim::new("f", 4), LinearInit::Torch, true)).unwrap_err().to_string();
    assert!(e.contains("`reuse` of parameter `other.weight`, which was never defined"), "{e}");
    let t = b.frozen(|b| b.linear("teacher", &x, Dim::new("f", 4), LinearInit::Torch, true)).unwrap();
    b.output("y", &t).unwrap();
    let g = b.finish().unwrap();
    assert_eq!(g.trainable_params(), vec!["fc.weight", "fc.bias"]);
    assert_eq!(g.params.len(), 4);
}

//! A human-readable summary of a graph: inputs, outputs, parameters and op counts.

use crate::graph::Graph;
use std::collections::BTreeMap;
use std::fmt::Write;

pub fn summary(g: &Graph) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "model `{}`: {} nodes, {} parameters", g.name, g.nodes.len(), g.params.len());
    let _ = writeln!(s, "\ninputs");
    for (name, id) in &g.inputs {
        let _ = writeln!(s, "  {name:<24} {}", g.node(*id).ty);
    }
    let _ = writeln!(s, "\noutputs");
    for (name, id) in &g.outputs {
        let _ = writeln!(s, "  {name:<24} {}", g.node(*id).ty);
    }
    let width = g.params.iter().map(|p| p.name.len()).max().unwrap_or(4).max(4);
    let _ = writeln!(s, "\nparameters");
    let _ = writeln!(s, "  {:<width$}  {:<28} {:>10}  init", "name", "shape", "count");
    for p in &g.params {
        let shape = p.ty.to_string();
        let count = p.count().map(|c| c.to_string()).unwrap_or_else(|| "?".into());
        let _ = writeln!(s, "  {:<width$}  {:<28} {:>10}  {:?}", p.name, shape, count, p.init);
    }
    let total = g.param_count().map(|c| c.to_string()).unwrap_or_else(|| "?".into());
    let _ = writeln!(s, "  total parameters: {total}");
    let mut ops: BTreeMap<String, usize> = BTreeMap::new();
    for n in &g.nodes {
        *ops.entry(n.op.kind()).or_default() += 1;
    }
    let _ = writeln!(s, "\nops");
    for (k, n) in ops {
        let _ = writeln!(s, "  {k:<24} {n}");
    }
    if !g.example_dims.is_empty() {
        let dims: Vec<String> = g.example_dims.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let _ = writeln!(s, "\nexample dims: {}", dims.join(", "));
    }
    s
}

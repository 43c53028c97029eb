//! Encoder features of demo frames: [`FrameEncoder`] runs one encoder architecture over demo frames with any
//! parameter set (a checkpoint's, or a fresh random init), and [`write`] stores the features of a policy
//! checkpoint's encoder (the frozen pretrained one for AFRO, the co-trained one for DP3) on evenly spaced frames,
//! with the raw `agent_pos`, for the report's linear probe and t-SNE.

use crate::checkpoint::{self, Checkpoint};
use crate::dataset::Demos;
use crate::normalize::Normalizer;
use afro_dsl::{Dim, ModelBuilder};
use afro_lowering::{LowerOptions, Model};
use afro_models::encoder::{encode, EncoderConfig};
use anyhow::Context;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::Path;

/// Frames encoded per call (the last chunk is padded, so one compilation serves all).
const CHUNK: usize = 256;

/// One encoder architecture, lowered once, under the parameter prefix `encoder`.
pub struct FrameEncoder {
    model: Model,
    dim: usize,
    points: usize,
}

impl FrameEncoder {
    pub fn new(py: Python<'_>, encoder: &EncoderConfig, points: usize) -> anyhow::Result<FrameEncoder> {
        let mut b = ModelBuilder::new("encoder_features");
        b.example_dim("B", CHUNK);
        let pc = b.input_f32("points", vec![Dim::sym("batch", "B"), Dim::new("points", points), Dim::new("xyz", 3)])?;
        let z = encode(&mut b, "encoder", &pc, encoder)?;
        b.output("z", &z)?;
        let model = Model::lower(py, b.finish()?, None, LowerOptions::default())?;
        Ok(FrameEncoder { model, dim: encoder.out(), points })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The `encoder.*` parameters of a checkpoint (pretraining or policy).
    pub fn checkpoint_params<'py>(
        &self,
        py: Python<'py>,
        ck: &Checkpoint,
        path: &Path,
    ) -> anyhow::Result<Bound<'py, PyDict>> {
        let describe = afro_lowering::error::py_error(py);
        let params = PyDict::new(py);
        for p in &self.model.graph().params {
            let t = ck.params.get(&p.name).with_context(|| format!("{} has no `{}`", path.display(), p.name))?;
            params.set_item(&p.name, checkpoint::tensor_to_py(py, t).map_err(describe)?)?;
        }
        Ok(params)
    }

    /// This architecture's parameters taken from another model's parameters of the same names (a policy's).
    pub fn params_from<'py>(&self, py: Python<'py>, from: &Bound<'py, PyDict>) -> anyhow::Result<Bound<'py, PyDict>> {
        let params = PyDict::new(py);
        for p in &self.model.graph().params {
            let v = from.get_item(&p.name)?.with_context(|| format!("the policy has no `{}`", p.name))?;
            params.set_item(&p.name, v)?;
        }
        Ok(params)
    }

    /// The architecture's parameters at random initialisation with `seed`.
    pub fn random_params<'py>(&self, py: Python<'py>, seed: u64) -> anyhow::Result<Bound<'py, PyDict>> {
        self.model.init(py, seed).map_err(afro_lowering::error::py_error(py))
    }

    /// Features `[picks.len(), dim]` (row-major) of the frames `picks` (episode, step), normalised by `norm`.
    pub fn encode(
        &self,
        py: Python<'_>,
        params: &Bound<'_, PyDict>,
        demos: &Demos,
        norm: &Normalizer,
        picks: &[(usize, usize)],
    ) -> anyhow::Result<Vec<f32>> {
        let describe = afro_lowering::error::py_error(py);
        let n_points = self.points;
        anyhow::ensure!(
            demos.shape.points == n_points,
            "the encoder was built for {n_points} points, the demos hold {}",
            demos.shape.points
        );
        let mut features = Vec::with_capacity(picks.len() * self.dim);
        for chunk in picks.chunks(CHUNK) {
            let mut pts = vec![0f32; CHUNK * n_points * 3];
            for (i, &(e, t)) in chunk.iter().enumerate() {
                let dst = &mut pts[i * n_points * 3..(i + 1) * n_points * 3];
                dst.copy_from_slice(demos.episodes[e].points_at(t));
                norm.normalize_points(dst)?;
            }
            let inputs = PyDict::new(py);
            inputs.set_item("points", crate::stage::device_array(py, &pts, &[CHUNK, n_points, 3])?)?;
            let out = self.model.apply(py, params.as_any(), inputs.as_any(), None, false).map_err(describe)?;
            let z = checkpoint::tensor_from_py(&out.get_item("z")?.context("encoder output")?).map_err(describe)?;
            let z = z.to_f32().context("f32 features")?;
            features.extend_from_slice(&z[..chunk.len() * self.dim]);
        }
        Ok(features)
    }
}

/// Frames [`standardize_output`] measures the spread on: evenly spaced over the demos, at most this many.
const STANDARDIZE_FRAMES: usize = 4096;

/// The parameters of the last LayerNorm of DP3's PointNet, whose scale and shift [`standardize_output`] sets.
const FINAL_NORM: [&str; 2] = ["encoder.final_projection.1.weight", "encoder.final_projection.1.bias"];

/// The mean over the encoder's output dimensions of each one's standard deviation over the measured frames,
/// before and after [`standardize_output`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OutputSpread {
    pub before: f64,
    pub after: f64,
}

/// `policy.feature_init = "standardize"`: a data-dependent initialisation (beyond the paper) of the policy's
/// encoder, in `params` in place. With the per-dimension mean m and standard deviation s of the encoder's output
/// over the demos' frames (as the policy sees them, normalised by `norm`), the final LayerNorm's scale g and
/// shift b become g / s and (b - m) / s, so each output dimension starts at zero mean and unit spread. A
/// frozen encoder keeps these; a trained one starts from them. Only DP3's PointNet with its final LayerNorm
/// has that affine last step; another encoder is refused.
pub fn standardize_output(
    py: Python<'_>,
    params: &Bound<'_, PyDict>,
    encoder: &EncoderConfig,
    demos: &Demos,
    norm: &Normalizer,
) -> anyhow::Result<OutputSpread> {
    crate::config::FeatureInit::check_encoder(encoder)?;
    let describe = afro_lowering::error::py_error(py);
    let frames = FrameEncoder::new(py, encoder, demos.shape.points)?;
    let picks = evenly_spaced_frames(demos, STANDARDIZE_FRAMES);
    anyhow::ensure!(picks.len() >= 2, "policy.feature_init = \"standardize\" needs at least 2 demo frames");
    let measure = |p: &Bound<'_, PyDict>| -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
        let z = frames.encode(py, &frames.params_from(py, p)?, demos, norm, &picks)?;
        Ok(column_mean_std(&z, frames.dim()))
    };
    let (mean, std) = measure(params)?;
    let before = std.iter().sum::<f64>() / std.len() as f64;
    let [w_name, b_name] = FINAL_NORM;
    let read = |name: &str| -> anyhow::Result<Vec<f32>> {
        let v = params.get_item(name)?.with_context(|| format!("the policy has no `{name}`"))?;
        checkpoint::tensor_from_py(&v).map_err(&describe)?.to_f32().with_context(|| format!("`{name}` is not f32"))
    };
    let (w, b) = (read(w_name)?, read(b_name)?);
    let mut w2 = Vec::with_capacity(w.len());
    let mut b2 = Vec::with_capacity(b.len());
    for d in 0..w.len() {
        // A dimension that does not move at all (a dead unit) keeps its scale: nothing to standardise.
        let s = if std[d] > 1e-12 { std[d] } else { 1.0 };
        w2.push((w[d] as f64 / s) as f32);
        b2.push(((b[d] as f64 - mean[d]) / s) as f32);
    }
    for (name, values) in [(w_name, w2), (b_name, b2)] {
        let t = checkpoint::HostTensor::f32(vec![values.len()], &values);
        params.set_item(name, checkpoint::tensor_to_py(py, &t).map_err(&describe)?)?;
    }
    let (_, std_after) = measure(params)?;
    Ok(OutputSpread { before, after: std_after.iter().sum::<f64>() / std_after.len() as f64 })
}

/// Per column of a row-major `[n, dim]` matrix: mean and (population) standard deviation.
pub(crate) fn column_mean_std(z: &[f32], dim: usize) -> (Vec<f64>, Vec<f64>) {
    let n = (z.len() / dim) as f64;
    let mut mean = vec![0f64; dim];
    for row in z.chunks_exact(dim) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += v as f64 / n;
        }
    }
    let mut var = vec![0f64; dim];
    for row in z.chunks_exact(dim) {
        for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
            *s += (v as f64 - m).powi(2) / n;
        }
    }
    (mean, var.into_iter().map(f64::sqrt).collect())
}

/// Every (episode, step) of the demos, in order.
pub fn all_frames(demos: &Demos) -> Vec<(usize, usize)> {
    demos.episodes.iter().enumerate().flat_map(|(e, ep)| (0..ep.len()).map(move |t| (e, t))).collect()
}

/// At most `max_frames` (episode, step) picks, evenly spaced over all the demos' frames.
pub fn evenly_spaced_frames(demos: &Demos, max_frames: usize) -> Vec<(usize, usize)> {
    let all = all_frames(demos);
    let stride = all.len().div_ceil(max_frames.max(1)).max(1);
    all.into_iter().step_by(stride).collect()
}

/// The normaliser a checkpoint was trained with.
pub fn checkpoint_normalizer(ck: &Checkpoint) -> anyhow::Result<Normalizer> {
    serde_json::from_str(&ck.meta.normalizer).context("the checkpoint's normaliser")
}

pub fn write(
    py: Python<'_>,
    encoder: &EncoderConfig,
    demos: &Demos,
    policy_checkpoint: &Path,
    max_frames: usize,
    out: &Path,
) -> anyhow::Result<()> {
    let ck = Checkpoint::load(policy_checkpoint)?;
    let norm = checkpoint_normalizer(&ck)?;
    let frames = FrameEncoder::new(py, encoder, demos.shape.points)?;
    let params = frames.checkpoint_params(py, &ck, policy_checkpoint)?;
    let picks = evenly_spaced_frames(demos, max_frames);
    let features = frames.encode(py, &params, demos, &norm, &picks)?;
    let s_dim = demos.shape.agent_pos_dim;
    let mut state = Vec::with_capacity(picks.len() * s_dim);
    for &(e, t) in &picks {
        state.extend_from_slice(&demos.episodes[e].agent_pos[t * s_dim..(t + 1) * s_dim]);
    }
    let task_id = vec![0; picks.len()];
    let f = afro_report::features::Features {
        n: picks.len(),
        dim: frames.dim(),
        features,
        state_dim: s_dim,
        state,
        task_id,
        tasks: vec![demos.info.task.clone()],
    };
    f.save(out).map_err(|e| anyhow::anyhow!("{e}"))
}

#[cfg(test)]
mod tests {
    use super::column_mean_std;

    #[test]
    fn column_statistics_are_per_column_population_moments() {
        // Columns (1, 3) and (2, 2, ...): means 2 and 2, population stds 1 and 0.
        let (mean, std) = column_mean_std(&[1.0, 2.0, 3.0, 2.0], 2);
        assert_eq!(mean, vec![2.0, 2.0]);
        assert_eq!(std, vec![1.0, 0.0]);
    }
}

//! Does an encoder know more than a random one? Linear probes from frozen features of demo frames, scored on
//! held-out episodes, for an encoder under test and for the same architecture at several random inits:
//! - `agent_pos`: the proprioceptive state at the frame, from z_t;
//! - `action_chunk`: the next `chunk` actions (what the policy executes from this frame), from z_t;
//! - `state_change`: agent_pos_{t+k} - agent_pos_t, from z_{t+k} - z_t (what AFRO's inverse model reads).
//!
//! Each score is the mean test R² over the target's dimensions (ridge on standardised features). `spread` is
//! the mean over feature dimensions of the std over all frames, the collapse monitor the pretraining logs.
//! Whole episodes are held out (every 5th, or the last when there are fewer than 5): neighbouring frames are
//! near copies, and an interleaved split would let any injective feature map interpolate.

use crate::checkpoint::Checkpoint;
use crate::dataset::Demos;
use crate::features::{checkpoint_normalizer, FrameEncoder};
use crate::normalize::Normalizer;
use afro_models::encoder::EncoderConfig;
use afro_report::probe::linear_probe_split;
pub use afro_report::probes::{EncoderScores, ProbeReport, ProbeSpec, Spread};
use anyhow::Context;
use pyo3::prelude::*;
use std::path::Path;

/// Held-out episodes: every 5th (4, 9, ...), or the last one when there are fewer than 5.
pub fn is_test_episode(e: usize, episodes: usize) -> bool {
    if episodes >= 5 {
        e % 5 == 4
    } else {
        e + 1 == episodes
    }
}

/// Scores of one encoder from its features of every frame (`features` [frames, dim], episodes in order).
pub fn score(features: &[f32], dim: usize, demos: &Demos, spec: &ProbeSpec) -> anyhow::Result<EncoderScores> {
    let n_eps = demos.episodes.len();
    anyhow::ensure!(n_eps >= 2, "a probe needs at least 2 episodes (one is held out), the demos have {n_eps}");
    let s_dim = demos.shape.agent_pos_dim;
    let a_dim = demos.shape.action_dim;
    let offsets: Vec<usize> = demos
        .episodes
        .iter()
        .scan(0, |acc, ep| {
            let at = *acc;
            *acc += ep.len();
            Some(at)
        })
        .collect();
    let z = |e: usize, t: usize| &features[(offsets[e] + t) * dim..(offsets[e] + t + 1) * dim];
    let mut sets: [(Vec<f32>, Vec<f32>, Vec<bool>); 3] = Default::default();
    for (e, ep) in demos.episodes.iter().enumerate() {
        let test = is_test_episode(e, n_eps);
        let pos = |t: usize| &ep.agent_pos[t * s_dim..(t + 1) * s_dim];
        for t in 0..ep.len() {
            let (x, y, split) = &mut sets[0];
            x.extend_from_slice(z(e, t));
            y.extend_from_slice(pos(t));
            split.push(test);
            if t + spec.chunk <= ep.len() {
                let (x, y, split) = &mut sets[1];
                x.extend_from_slice(z(e, t));
                y.extend_from_slice(&ep.action[t * a_dim..(t + spec.chunk) * a_dim]);
                split.push(test);
            }
            if t + spec.interval < ep.len() {
                let (x, y, split) = &mut sets[2];
                x.extend(z(e, t + spec.interval).iter().zip(z(e, t)).map(|(a, b)| a - b));
                y.extend(pos(t + spec.interval).iter().zip(pos(t)).map(|(a, b)| a - b));
                split.push(test);
            }
        }
    }
    let widths = [s_dim, spec.chunk * a_dim, s_dim];
    let mut r2 = [None; 3];
    for (i, (x, y, split)) in sets.iter().enumerate() {
        r2[i] = linear_probe_split(x, dim, y, widths[i], spec.lambda, |row| split[row]).ok().and_then(|p| p.mean_r2());
    }
    Ok(EncoderScores { spread: spread(features, dim), agent_pos: r2[0], action_chunk: r2[1], state_change: r2[2] })
}

/// Mean over feature dimensions of the (biased) std over rows.
pub fn spread(features: &[f32], dim: usize) -> f64 {
    let n = features.len() / dim.max(1);
    if n == 0 {
        return 0.0;
    }
    let mut total = 0.0;
    for j in 0..dim {
        let col = (0..n).map(|i| features[i * dim + j] as f64);
        let mean = col.clone().sum::<f64>() / n as f64;
        let var = col.map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        total += var.sqrt();
    }
    total / dim as f64
}

/// Every (episode, step) of the demos, in order.
pub fn all_frames(demos: &Demos) -> Vec<(usize, usize)> {
    demos.episodes.iter().enumerate().flat_map(|(e, ep)| (0..ep.len()).map(move |t| (e, t))).collect()
}

/// Probes the encoders of `checkpoints` (label, path; pretraining or policy checkpoints with `encoder.*`), each
/// under its own normaliser, and `random_seeds` random inits of `encoder` under `norm` (default: the first
/// checkpoint's).
#[allow(clippy::too_many_arguments)]
pub fn probe(
    py: Python<'_>,
    encoder: &EncoderConfig,
    demos: &Demos,
    checkpoints: &[(String, &Path)],
    norm: Option<Normalizer>,
    random_seeds: &[u64],
    spec: &ProbeSpec,
) -> anyhow::Result<ProbeReport> {
    let frames = FrameEncoder::new(py, encoder, demos.shape.points)?;
    let picks = all_frames(demos);
    let loaded: Vec<(String, Checkpoint, &Path)> = checkpoints
        .iter()
        .map(|(label, path)| Ok((label.clone(), Checkpoint::load(path)?, *path)))
        .collect::<anyhow::Result<_>>()?;
    let norm = match (norm, loaded.first()) {
        (Some(n), _) => n,
        (None, Some((_, ck, _))) => checkpoint_normalizer(ck)?,
        (None, None) => anyhow::bail!("probes need a checkpoint or a normaliser"),
    };
    let mut encoders = Vec::new();
    for (label, ck, path) in &loaded {
        // Each trained encoder sees its frames as it was trained on them.
        let own = checkpoint_normalizer(ck)?;
        let params = frames.checkpoint_params(py, ck, path)?;
        let f = frames.encode(py, &params, demos, &own, &picks)?;
        encoders.push((label.clone(), score(&f, frames.dim(), demos, spec).with_context(|| label.clone())?));
    }
    let mut random = Vec::new();
    for &seed in random_seeds {
        let params = frames.random_params(py, seed)?;
        let f = frames.encode(py, &params, demos, &norm, &picks)?;
        random.push(score(&f, frames.dim(), demos, spec)?);
    }
    let n = demos.episodes.len();
    Ok(ProbeReport {
        task: demos.info.task.clone(),
        spec: spec.clone(),
        episodes: n,
        test_episodes: (0..n).filter(|&e| is_test_episode(e, n)).count(),
        frames: picks.len(),
        encoders,
        random_seeds: random_seeds.to_vec(),
        random,
    })
}

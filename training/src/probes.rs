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
use crate::config::RunConfig;
use crate::dataset::Demos;
use crate::features::{all_frames, checkpoint_normalizer, column_mean_std, FrameEncoder};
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
    if dim == 0 {
        return f64::NAN; // the mean over no dimensions
    }
    let (_, std) = column_mean_std(features, dim);
    std.iter().sum::<f64>() / dim as f64
}

/// The probes a run config implies: the state change over its pretraining interval, its executed action chunk.
pub fn spec_of(cfg: &RunConfig) -> ProbeSpec {
    ProbeSpec { interval: cfg.pretrain.model.interval, chunk: cfg.policy.action_steps, ..Default::default() }
}

/// The seeds of `n` random inits (1000, 1001, ...: apart from the seeds training uses).
pub fn random_seeds(n: u64) -> Vec<u64> {
    (0..n).map(|i| 1000 + i).collect()
}

/// Probes the encoders of `checkpoints` (label, path; pretraining or policy checkpoints with `encoder.*`), each
/// under its own normaliser, and `random_seeds` random inits of `encoder` under the first checkpoint's.
pub fn probe(
    py: Python<'_>,
    encoder: &EncoderConfig,
    demos: &Demos,
    checkpoints: &[(String, &Path)],
    random_seeds: &[u64],
    spec: &ProbeSpec,
) -> anyhow::Result<ProbeReport> {
    let frames = FrameEncoder::new(py, encoder, demos.shape.points)?;
    let picks = all_frames(demos);
    let loaded: Vec<(String, Checkpoint, &Path)> = checkpoints
        .iter()
        .map(|(label, path)| Ok((label.clone(), Checkpoint::load(path)?, *path)))
        .collect::<anyhow::Result<_>>()?;
    let Some((_, first, _)) = loaded.first() else { anyhow::bail!("probes need at least one checkpoint") };
    let norm = checkpoint_normalizer(first)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use afro_data::{DatasetInfo, Episode, EpisodeMeta, Shape};

    /// 6 episodes of 30 frames: agent_pos (2-d) a smooth per-episode path, actions its next steps.
    fn demos() -> Demos {
        let shape = Shape { points: 1, agent_pos_dim: 2, action_dim: 2 };
        let episodes: Vec<Episode> = (0..6)
            .map(|e| {
                let len = 30;
                let pos = |t: usize| {
                    let (e, t) = (e as f32, t as f32);
                    [(0.3 * t + e).sin() + 0.1 * e, (0.2 * t * (1.0 + 0.1 * e)).cos()]
                };
                let agent_pos: Vec<f32> = (0..len).flat_map(pos).collect();
                let action: Vec<f32> = (0..len).flat_map(|t| pos(t + 1)).collect();
                Episode {
                    meta: EpisodeMeta {
                        index: e,
                        length: len,
                        seed: e as u64,
                        success: true,
                        tries: 1,
                        extra: Default::default(),
                    },
                    shape,
                    point_cloud: vec![0.0; len * 3],
                    agent_pos,
                    action,
                    reward: vec![0.0; len],
                    success: vec![false; len],
                }
            })
            .collect();
        Demos {
            info: DatasetInfo::new("dial-turn", 0, "test", 0.0125),
            shape,
            episode_file: vec![0; episodes.len()],
            episodes,
            files: vec![],
        }
    }

    #[test]
    fn features_that_hold_the_state_score_one_and_noise_scores_nothing() {
        let d = demos();
        let spec = ProbeSpec { interval: 3, chunk: 2, lambda: 1e-6 };
        // Features = [agent_pos, 0]: agent_pos and its change are exact linear reads (R² 1).
        let exact: Vec<f32> =
            d.episodes.iter().flat_map(|ep| ep.agent_pos.chunks(2).flat_map(|p| [p[0], p[1], 0.0])).collect();
        let s = score(&exact, 3, &d, &spec).unwrap();
        assert!(s.agent_pos.unwrap() > 0.999 && s.state_change.unwrap() > 0.999, "{s:?}");
        // The action chunk here is the next 2 positions: partly readable from the current one, not exactly.
        let chunk = s.action_chunk.unwrap();
        assert!(chunk > 0.0 && chunk < 0.999, "{chunk}");
        // Per-frame noise carries nothing that generalises to held-out episodes.
        let mut x = 12345u64;
        let noise: Vec<f32> = (0..exact.len())
            .map(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
            })
            .collect();
        let n = score(&noise, 3, &d, &ProbeSpec { lambda: 1.0, ..spec }).unwrap();
        assert!(n.agent_pos.unwrap() < 0.1 && n.state_change.unwrap() < 0.1, "{n:?}");
        // Spread: the mean over dims of the population std; the zero column counts as 0.
        let col_std = |j: usize| {
            let v: Vec<f64> = exact.chunks(3).map(|r| r[j] as f64).collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        assert!((s.spread - (col_std(0) + col_std(1)) / 3.0).abs() < 1e-6);
    }

    #[test]
    fn whole_episodes_are_held_out() {
        assert_eq!((0..10).filter(|&e| is_test_episode(e, 10)).collect::<Vec<_>>(), vec![4, 9]);
        assert_eq!((0..3).filter(|&e| is_test_episode(e, 3)).collect::<Vec<_>>(), vec![2]);
        let one = Demos { episodes: demos().episodes[..1].to_vec(), ..demos() };
        let e = score(&vec![0.0; 30 * 3], 3, &one, &ProbeSpec::default()).unwrap_err().to_string();
        assert!(e.contains("at least 2 episodes"), "{e}");
    }
}

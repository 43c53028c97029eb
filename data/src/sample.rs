//! A small deterministic dataset (`afro data write-sample OUT`), for tests of other readers (the Python test
//! reads it with the official `mcap` package). Every value is a small multiple of a power of two, so it is exact
//! in f32 and a test can compute it independently:
//!
//! - 3 episodes, episode `e` has `T_e = 3 + 2e` steps (3, 5, 7); 8 points per cloud; agent_pos dim 3; action dim 2;
//! - point `j` of step `t` of episode `e`: `[100e + t, 0.5j, -0.25(j + t)]`;
//! - `agent_pos[k] = e + 0.5t + 0.125k`, `action[k] = 0.25(t - k)`, `reward = 0.5t`;
//! - `success` is true only at the last step of episodes 0 and 2 (episode 1 fails);
//! - dataset: task `sample`, seed 7, dt 0.05 s, generator `afro-data sample <version>`, camera
//!   `{fovy: 45, height: 64, position: "0 0 1.5", width: 64}`, extra `{note: deterministic sample}`;
//! - episode `e`: seed `1000 + e`, tries `1 + e`, success from its steps.

use crate::{DatasetInfo, DatasetWriter, EpisodeInfo, Result, Step};
use std::path::Path;

pub const EPISODES: usize = 3;
pub const POINTS: usize = 8;
pub const AGENT_POS_DIM: usize = 3;
pub const ACTION_DIM: usize = 2;

/// Steps of sample episode `e`.
pub fn length(e: usize) -> usize {
    3 + 2 * e
}

/// The sample's dataset record.
pub fn info() -> DatasetInfo {
    let mut info = DatasetInfo::new("sample", 7, format!("afro-data sample {}", env!("CARGO_PKG_VERSION")), 0.05);
    for (k, v) in [("fovy", "45"), ("height", "64"), ("position", "0 0 1.5"), ("width", "64")] {
        info.camera.insert(k.into(), v.into());
    }
    info.extra.insert("note".into(), "deterministic sample".into());
    info
}

/// Writes the sample dataset to `path` (atomically).
pub fn write_sample(path: &Path) -> Result<()> {
    let mut w = DatasetWriter::create(path, info())?;
    for e in 0..EPISODES {
        w.begin_episode(EpisodeInfo { seed: 1000 + e as u64, tries: 1 + e as u32, ..Default::default() })?;
        let len = length(e);
        for t in 0..len {
            let (ef, tf) = (e as f32, t as f32);
            let points: Vec<[f32; 3]> =
                (0..POINTS).map(|j| [100.0 * ef + tf, 0.5 * j as f32, -0.25 * (j as f32 + tf)]).collect();
            let agent_pos: Vec<f32> = (0..AGENT_POS_DIM).map(|k| ef + 0.5 * tf + 0.125 * k as f32).collect();
            let action: Vec<f32> = (0..ACTION_DIM).map(|k| 0.25 * (tf - k as f32)).collect();
            w.write_step(&Step {
                point_cloud: &points,
                agent_pos: &agent_pos,
                action: &action,
                reward: 0.5 * tf,
                success: e != 1 && t == len - 1,
            })?;
        }
        w.end_episode()?;
    }
    w.finish()
}

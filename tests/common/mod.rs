//! What the binary's integration tests share: running `afro`, its output as one string, scratch directories.

use std::path::PathBuf;
use std::process::{Command, Output};

/// The `afro` binary under test, run from the repository root.
pub fn afro() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_afro"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// stdout then stderr.
pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// An empty directory of its own for one test (`suite` keeps test binaries running in parallel apart).
pub fn scratch(suite: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("afro-{suite}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// One step of a synthetic demo, which needs no reward or success.
#[allow(dead_code)] // not every test binary writes demos
pub fn write_step(w: &mut afro_data::DatasetWriter, points: &[[f32; 3]], agent_pos: &[f32], action: &[f32]) {
    let step = afro_data::Step { point_cloud: points, agent_pos, action, reward: 0.0, success: false };
    w.write_step(&step).unwrap();
}

/// Synthetic demos of boxes sliding along x: point j of frame t of episode e sits at a fixed offset plus
/// (0.02 t, 0.01 e, 0); agent_pos and actions move smoothly with t; `(pos_dim, action_dim)` are the task's sizes.
#[allow(dead_code)] // not every test binary writes demos
pub fn write_sliding_boxes(
    path: &std::path::Path,
    task: &str,
    (pos_dim, action_dim): (usize, usize),
    episodes: usize,
    frames: usize,
    points: usize,
) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let info = afro_data::DatasetInfo::new(task, 0, "test", 0.0125);
    let mut w = afro_data::DatasetWriter::create(path, info).unwrap();
    for e in 0..episodes {
        w.begin_episode(afro_data::EpisodeInfo { seed: e as u64, tries: 1, ..Default::default() }).unwrap();
        for t in 0..frames {
            let (ef, tf) = (e as f32, t as f32);
            let cloud: Vec<[f32; 3]> = (0..points)
                .map(|j| {
                    let j = j as f32;
                    [0.02 * tf + 0.1 * (j * 0.7).sin(), 0.01 * ef + 0.1 * (j * 1.3).cos(), 0.05 * (j * 0.4).sin()]
                })
                .collect();
            let agent_pos: Vec<f32> = (0..pos_dim).map(|k| 0.02 * tf + 0.1 * k as f32 + 0.01 * ef).collect();
            let action: Vec<f32> = (0..action_dim).map(|k| 0.1 * (tf * 0.3 + k as f32).sin()).collect();
            write_step(&mut w, &cloud, &agent_pos, &action);
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
}

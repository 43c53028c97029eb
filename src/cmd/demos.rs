//! `afro demos`: scripted-expert demonstrations with point clouds from batched MJX rollouts, written as one MCAP
//! dataset per task. An episode is kept when it succeeded and success held on at least `--min-success-steps`
//! steps (the reference filter); rejected episodes are replaced by the next candidates and the tries recorded.

use crate::cmd::{py_error, with_python};
use afro_data::{DatasetInfo, DatasetWriter, EpisodeInfo, Step};
use afro_envs::registry;
use afro_envs::rollout::{ExpertCollector, RolloutBatch};
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Task name (the paper's MetaWorld split; `afro demos --task list` prints them).
    #[arg(long)]
    pub task: String,
    /// Episodes to keep.
    #[arg(long, default_value_t = 25)]
    pub episodes: usize,
    /// Output directory; the file is `<out>/<task>.mcap`.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environments rolled out together.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Points per cloud (0: no rendering).
    #[arg(long, default_value_t = 512)]
    pub points: usize,
    /// Steps per episode (default: the task's cap, 200).
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long, default_value_t = 5)]
    pub min_success_steps: usize,
    /// Give up after this many candidates per kept episode.
    #[arg(long, default_value_t = 10)]
    pub max_tries_per_episode: usize,
}

/// Whether episode `ep` of the batch passes the filter, and its success-step count.
fn accepted(b: &RolloutBatch, ep: usize, min_steps: usize) -> (bool, usize) {
    let n = (0..b.steps).filter(|&t| b.success[ep * b.steps + t] > 0.5).count();
    (n >= min_steps.max(1), n)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.task == "list" {
        for t in registry::TASKS {
            println!("{:<18} {:?}", t.name, t.difficulty);
        }
        return Ok(());
    }
    let task = registry::find(&a.task)?;
    anyhow::ensure!(a.episodes > 0 && a.batch > 0, "--episodes and --batch must be at least 1");
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let path = a.out.join(format!("{}.mcap", task.name));
    with_python(|py| {
        let started = std::time::Instant::now();
        let collector = ExpertCollector::new(py, task.name, a.batch, a.points, a.steps)
            .map_err(py_error(py))
            .with_context(|| format!("building the MJX environment of `{}`", task.name))?;
        let mut info =
            DatasetInfo::new(task.name, a.seed, format!("afro demos {}", env!("CARGO_PKG_VERSION")), collector.dt);
        for (k, v) in collector.camera_info(py)? {
            info.camera.insert(k, v);
        }
        info.extra.insert("difficulty".into(), format!("{:?}", task.difficulty));
        info.extra.insert("expert".into(), "afro_envs.experts (JAX port of metaworld's policy)".into());
        info.extra.insert("min_success_steps".into(), a.min_success_steps.to_string());
        info.extra.insert("backend".into(), "mjx-warp".into());
        let mut writer = DatasetWriter::create(&path, info)?;
        let bar = ProgressBar::new(a.episodes as u64);
        bar.set_style(
            ProgressStyle::with_template("demos {msg} [{bar:30}] {pos}/{len} episodes, {elapsed} ({eta} left)")
                .unwrap()
                .progress_chars("=> "),
        );
        bar.set_message(task.name.to_string());
        let (mut kept, mut candidates, mut tries_since) = (0usize, 0usize, 0u32);
        let max_candidates = a.episodes * a.max_tries_per_episode;
        let mut points = vec![[0f32; 3]; a.points];
        while kept < a.episodes {
            anyhow::ensure!(
                candidates < max_candidates,
                "only {kept} of {} episodes passed the filter after {candidates} candidates (success held on \
                 >= {} steps); the expert or the environment is off for `{}`",
                a.episodes,
                a.min_success_steps,
                task.name
            );
            let batch = collector.collect(py, a.seed, candidates).map_err(py_error(py))?;
            for ep in 0..batch.episodes {
                let index = candidates + ep;
                tries_since += 1;
                let (ok, n) = accepted(&batch, ep, a.min_success_steps);
                if !ok || kept >= a.episodes {
                    continue;
                }
                let mut extra = std::collections::BTreeMap::new();
                extra.insert("success_steps".to_string(), n.to_string());
                writer.begin_episode(EpisodeInfo {
                    seed: index as u64,
                    tries: tries_since,
                    success: Some(true),
                    extra,
                })?;
                for t in 0..batch.steps {
                    if a.points > 0 {
                        let row = batch.row(&batch.point_cloud, a.points * 3, ep, t);
                        for (p, c) in points.iter_mut().zip(row.chunks_exact(3)) {
                            *p = [c[0], c[1], c[2]];
                        }
                    }
                    writer.write_step(&Step {
                        point_cloud: &points,
                        agent_pos: batch.row(&batch.agent_pos, batch.agent_pos_dim(), ep, t),
                        action: batch.row(&batch.action, batch.action_dim(), ep, t),
                        reward: batch.reward[ep * batch.steps + t],
                        success: batch.success[ep * batch.steps + t] > 0.5,
                    })?;
                }
                writer.end_episode()?;
                kept += 1;
                tries_since = 0;
                bar.inc(1);
            }
            candidates += batch.episodes;
        }
        writer.finish()?;
        bar.finish();
        println!(
            "wrote {} ({} episodes of {} candidates, {:.0} s)",
            path.display(),
            kept,
            candidates,
            started.elapsed().as_secs_f64()
        );
        Ok(())
    })
}

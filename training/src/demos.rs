//! Expert demonstrations: batched MJX rollouts filtered by the reference rule (the task's success signal held on
//! at least `min_success_steps` steps: MetaWorld's success, default 5; Adroit's goal_achieved, default 10) and
//! written as one MCAP dataset. MetaWorld tasks use their scripted experts, Adroit tasks a trained expert from
//! a file. Rejected episodes are replaced by the next candidates and the tries recorded; the file appears only
//! when complete (the writer renames at the end).

use afro_data::{DatasetInfo, DatasetWriter, EpisodeInfo, Step};
use afro_envs::rollout::{ExpertCollector, ExpertSource, RolloutBatch};
use afro_envs::SimTask;
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use pyo3::Python;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub struct DemoSettings {
    pub episodes: usize,
    pub seed: u64,
    pub batch: usize,
    /// Points per cloud (0: no rendering).
    pub points: usize,
    /// The frame the points are stored in.
    pub frame: afro_envs::PointFrame,
    /// The scene the demos are made in and what they observe (see `DemosConfig::retaining_wall`, `render_sites`,
    /// `table_in_cloud`, `object_in_state`).
    pub scene: afro_envs::Scene,
    /// Steps per episode (None: the task's cap).
    pub steps: Option<usize>,
    /// Keep an episode if success held on at least this many steps (None: the task family's default, see
    /// [`SimTask::default_min_success_steps`]).
    pub min_success_steps: Option<usize>,
    /// Give up after this many candidates per kept episode.
    pub max_tries_per_episode: usize,
    /// The trained expert's file (required for Adroit tasks, refused for MetaWorld's scripted ones).
    pub expert: Option<PathBuf>,
    /// Record the scripted expert's actions clipped to [-1, 1] (see `DemosConfig::clip_actions`).
    pub clip_actions: bool,
}

/// The dataset metadata key that records whether the MetaWorld scene kept its retaining wall (absent in files
/// from before the option: they kept it).
pub const RETAINING_WALL_KEY: &str = "retaining_wall";
/// The key that records whether the clouds saw MetaWorld's sites (absent in earlier files: they did not).
pub const RENDER_SITES_KEY: &str = "render_sites";
/// The key that records whether the clouds kept the table top (absent in earlier files: they did).
pub const TABLE_IN_CLOUD_KEY: &str = "table_in_cloud";
/// The key that records whether agent_pos ends with the object's position (absent in earlier files: it does not).
pub const OBJECT_IN_STATE_KEY: &str = "object_in_state";
/// The key that records whether the actions are the expert's clipped to [-1, 1] (absent in earlier files:
/// they are).
pub const CLIP_ACTIONS_KEY: &str = "clip_actions";

/// Where a demo set's episodes started: its task, its seed and each kept episode's index among the candidates
/// (`afro demos` records it as the episode's seed), so an evaluation can replay a policy from the starts it was
/// trained on (`afro eval --starts-of`).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoStarts {
    pub task: String,
    pub seed: u64,
    pub indices: Vec<u64>,
}

impl DemoStarts {
    /// Reads the starts of a demo set `afro demos` made; refuses other files (imported or ingested episodes
    /// have no simulator start to replay).
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let reader = afro_data::DatasetReader::open(path)?;
        let info = reader.info();
        anyhow::ensure!(
            info.generator.starts_with("afro demos"),
            "{}: written by `{}`, not `afro demos`, so its episodes have no simulator starts to replay",
            path.display(),
            info.generator
        );
        anyhow::ensure!(reader.num_episodes() > 0, "{}: no episodes", path.display());
        let indices = reader.episodes().iter().map(|e| e.seed).collect();
        Ok(DemoStarts { task: info.task.clone(), seed: info.seed, indices })
    }
}

/// How making a demo set went; `afro run` keeps it beside the file (`TASK.json`) for runs that reuse the demos.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct DemoSummary {
    pub kept: usize,
    pub candidates: usize,
    pub seconds: f64,
}

/// An expert file exactly where the task needs one (checked before any environment is built).
pub fn check_expert(task: SimTask, expert: Option<&Path>) -> anyhow::Result<()> {
    match (task.needs_expert(), expert) {
        (true, None) => anyhow::bail!(
            "`{}` is an Adroit task and has no scripted expert: pass --expert PATH (a trained expert)",
            task.name()
        ),
        (false, Some(p)) => anyhow::bail!(
            "`{}` uses its scripted MetaWorld expert; --expert ({}) is only for Adroit tasks",
            task.name(),
            p.display()
        ),
        (true, Some(p)) if !p.is_file() => anyhow::bail!(
            "the expert of `{}` ({}) does not exist: train it with `afro expert train --task {}` (or name another \
             file: --expert for `afro demos`, demos.experts.{} in a run config)",
            task.name(),
            p.display(),
            task.name(),
            task.name()
        ),
        _ => Ok(()),
    }
}

/// Whether episode `ep` of the batch passes the filter, and its success-step count.
fn accepted(b: &RolloutBatch, ep: usize, min_steps: usize) -> (bool, usize) {
    let n = (0..b.steps).filter(|&t| b.success[ep * b.steps + t] > 0.5).count();
    (n >= min_steps.max(1), n)
}

pub fn collect(py: Python<'_>, task: SimTask, a: &DemoSettings, path: &Path) -> anyhow::Result<DemoSummary> {
    collect_on(py, task, a, path, &afro_lowering::Parallel::single())
}

/// [`collect`] with each batch's environments split over the rollout mesh of `parallel`.
pub fn collect_on(
    py: Python<'_>,
    task: SimTask,
    a: &DemoSettings,
    path: &Path,
    parallel: &afro_lowering::Parallel,
) -> anyhow::Result<DemoSummary> {
    anyhow::ensure!(a.episodes > 0 && a.batch > 0, "demos: episodes and batch must be at least 1");
    check_expert(task, a.expert.as_deref())?;
    anyhow::ensure!(
        a.scene == afro_envs::Scene::default() || matches!(task, SimTask::MetaWorld(_)),
        "`{}` is an Adroit task: demos.retaining_wall = false, demos.render_sites = true, \
         demos.table_in_cloud = false and demos.object_in_state = true (--no-retaining-wall, --render-sites, \
         --no-table-in-cloud, --object-in-state) change MetaWorld tasks only",
        task.name()
    );
    anyhow::ensure!(
        a.clip_actions || matches!(task, SimTask::MetaWorld(_)),
        "`{}` is an Adroit task: demos.clip_actions = false (--raw-actions) records MetaWorld's scripted experts' \
         actions before their clip; a trained expert acts inside [-1, 1]",
        task.name()
    );
    let min_success_steps = a.min_success_steps.unwrap_or_else(|| task.default_min_success_steps());
    let describe = afro_lowering::error::py_error(py);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let started = std::time::Instant::now();
    let mesh = parallel.rollout_mesh(py);
    let clouds = afro_envs::rollout::Clouds { points: a.points, frame: a.frame, scene: a.scene };
    let expert = ExpertSource { file: a.expert.as_deref(), clip_actions: a.clip_actions };
    let collector = ExpertCollector::sharded(py, task.name(), a.batch, clouds, a.steps, mesh.as_ref(), expert)
        .map_err(describe)
        .with_context(|| format!("building the MJX environment of `{}`", task.name()))?;
    let mut info =
        DatasetInfo::new(task.name(), a.seed, format!("afro demos {}", env!("CARGO_PKG_VERSION")), collector.dt);
    for (k, v) in collector.camera_info(py).map_err(describe)? {
        info.camera.insert(k, v);
    }
    info.extra.insert("difficulty".into(), task.difficulty().label().to_string());
    let expert = match &a.expert {
        Some(p) => format!("trained expert {}", p.display()),
        None => "afro_envs.experts (JAX port of metaworld's policy)".into(),
    };
    info.extra.insert("expert".into(), expert);
    info.extra.insert("min_success_steps".into(), min_success_steps.to_string());
    info.extra.insert(RETAINING_WALL_KEY.into(), a.scene.retaining_wall.to_string());
    info.extra.insert(RENDER_SITES_KEY.into(), a.scene.render_sites.to_string());
    info.extra.insert(TABLE_IN_CLOUD_KEY.into(), a.scene.table_in_cloud.to_string());
    info.extra.insert(OBJECT_IN_STATE_KEY.into(), a.scene.object_in_state.to_string());
    info.extra.insert(CLIP_ACTIONS_KEY.into(), a.clip_actions.to_string());
    info.extra.insert("backend".into(), "mjx-warp".into());
    let mut writer = DatasetWriter::create(path, info)?;
    let bar = ProgressBar::new(a.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("demos {msg} [{bar:30}] {pos}/{len} episodes, {elapsed} ({eta} left)")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message(task.name().to_string());
    let (mut kept, mut candidates, mut tries_since) = (0usize, 0usize, 0u32);
    let max_candidates = a.episodes * a.max_tries_per_episode;
    while kept < a.episodes {
        anyhow::ensure!(
            candidates < max_candidates,
            "only {kept} of {} episodes passed the filter after {candidates} candidates (success held on >= {} \
             steps); the expert or the environment is off for `{}`",
            a.episodes,
            min_success_steps,
            task.name()
        );
        let batch = collector.collect(py, a.seed, candidates).map_err(describe)?;
        for ep in 0..batch.episodes {
            let index = candidates + ep;
            tries_since += 1;
            let (ok, n) = accepted(&batch, ep, min_success_steps);
            if !ok || kept >= a.episodes {
                continue;
            }
            let mut extra = std::collections::BTreeMap::new();
            extra.insert("success_steps".to_string(), n.to_string());
            writer.begin_episode(EpisodeInfo { seed: index as u64, tries: tries_since, success: Some(true), extra })?;
            for t in 0..batch.steps {
                writer.write_step(&Step {
                    point_cloud: afro_data::as_points(batch.row(&batch.point_cloud, a.points * 3, ep, t)),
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
    Ok(DemoSummary { kept, candidates, seconds: started.elapsed().as_secs_f64() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_starts_are_the_kept_episodes_candidate_indices_of_the_sets_seed() {
        let dir = std::env::temp_dir().join(format!("afro-demo-starts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("sweep.mcap");
        let mut w = DatasetWriter::create(&path, DatasetInfo::new("sweep", 3, "afro demos 0.1.0", 0.0125)).unwrap();
        // Candidates 1, 4 and 5 kept (0, 2, 3 failed the filter).
        for index in [1u64, 4, 5] {
            w.begin_episode(EpisodeInfo { seed: index, tries: 1, success: Some(true), ..Default::default() }).unwrap();
            w.write_step(&Step {
                point_cloud: &[[0.0; 3]],
                agent_pos: &[0.0],
                action: &[0.0],
                reward: 0.0,
                success: true,
            })
            .unwrap();
            w.end_episode().unwrap();
        }
        w.finish().unwrap();
        let starts = DemoStarts::read(&path).unwrap();
        assert_eq!(starts, DemoStarts { task: "sweep".into(), seed: 3, indices: vec![1, 4, 5] });
        // The sample file's generator is another tool: refused, naming it.
        let other = dir.join("sample.mcap");
        afro_data::sample::write_sample(&other).unwrap();
        let e = DemoStarts::read(&other).unwrap_err().to_string();
        assert!(e.contains("afro-data sample") && e.contains("not `afro demos`"), "{e}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn adroit_needs_an_expert_file_and_metaworld_refuses_one() {
        let door = afro_envs::registry::find_simulated("adroit-door").unwrap();
        let push = afro_envs::registry::find_simulated("push").unwrap();
        let e = check_expert(door, None).unwrap_err().to_string();
        assert_eq!(
            e,
            "`adroit-door` is an Adroit task and has no scripted expert: pass --expert PATH (a trained expert)"
        );
        let e = check_expert(door, Some(Path::new("/nonexistent/door.ckpt"))).unwrap_err().to_string();
        assert!(
            e.starts_with(
                "the expert of `adroit-door` (/nonexistent/door.ckpt) does not exist: train it with \
             `afro expert train --task adroit-door`"
            ),
            "{e}"
        );
        let here = Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml");
        check_expert(door, Some(&here)).unwrap();
        check_expert(push, None).unwrap();
        assert!(check_expert(push, Some(&here)).unwrap_err().to_string().contains("only for Adroit tasks"));
    }

    #[test]
    fn the_filter_counts_success_steps() {
        // Two episodes of 4 steps: success on steps 1, 2, 3 and on step 3 only.
        let b = RolloutBatch {
            episodes: 2,
            steps: 4,
            success: vec![0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        assert_eq!(accepted(&b, 0, 3), (true, 3));
        assert_eq!(accepted(&b, 0, 4), (false, 3));
        assert_eq!(accepted(&b, 1, 1), (true, 1));
        assert_eq!(accepted(&b, 1, 0), (true, 1), "0 means at least one");
    }
}

//! `afro run CONFIG`: demos -> pretraining -> policy -> evaluation for every task x method x seed of the
//! config, then the report. Each stage resumes from its own checkpoint, and a finished stage is skipped, so
//! rerunning the same command after a kill picks up where it stopped.
//!
//! Layout under `out`:
//! - `demos/TASK.mcap` (shared by every method and seed) and `demos/TASK.json` (how many were kept, how long it took),
//! - `TASK/pretrain-KIND/seedN/` (`afro`, `dynamo3d`, `point_mae` or `pointdif`; shared by every method with that pretraining),
//! - `TASK/METHOD/seedN/` with `summary.json`, `policy/` and a `pretrain` link to the shared pretraining.

use crate::config::{Pretraining, RunConfig, StopAfter};
use crate::dataset::Demos;
use crate::demos::DemoSettings;
use afro_models::policy::EncoderMode;
use anyhow::{bail, Context};
use pyo3::Python;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Demos of `task`: made once, then reused.
pub fn ensure_demos(py: Python<'_>, cfg: &RunConfig, task: &str) -> anyhow::Result<(PathBuf, f64)> {
    let path = cfg.demos_path(task);
    if cfg.datasets.contains_key(task) {
        if !path.is_file() {
            bail!("datasets.{task}: {} does not exist", path.display());
        }
        return Ok((path, 0.0));
    }
    if path.exists() {
        let seconds = recorded_demo_seconds(&path);
        return Ok((path, seconds));
    }
    let t = afro_envs::registry::find_simulated(task)?;
    let d = &cfg.demos;
    let expert = match t {
        afro_envs::SimTask::MetaWorld(_) => None,
        afro_envs::SimTask::Adroit(_) => Some(cfg.demos.expert_path(task)),
    };
    let settings = DemoSettings {
        episodes: d.episodes,
        seed: d.seed,
        batch: d.batch.min(d.episodes),
        points: d.points,
        frame: d.point_frame,
        scene: d.scene(),
        steps: d.steps,
        min_success_steps: d.min_success_steps,
        max_tries_per_episode: 10,
        expert,
        clip_actions: d.clip_actions,
    };
    let parallel = crate::stage::parallel(py, cfg)?;
    crate::stage::check_split(&parallel, "demos.batch (at most demos.episodes)", settings.batch)?;
    let s = crate::demos::collect_on(py, t, &settings, &path, &parallel)?;
    eprintln!("demos: {} ({} of {} candidates kept, {:.0} s)", path.display(), s.kept, s.candidates, s.seconds);
    afro_data::write_atomic(&demo_record_path(&path), serde_json::to_string(&s)?.as_bytes())?;
    Ok((path, s.seconds))
}

/// Beside `demos/TASK.mcap`, how making it went (`TASK.json`): a later run that reuses the demos (a resume, the
/// campaign's report run) reports the time they took instead of 0.
fn demo_record_path(demos: &Path) -> PathBuf {
    demos.with_extension("json")
}

/// The seconds recorded when the demos were made; 0 where no record is (demos from elsewhere).
fn recorded_demo_seconds(demos: &Path) -> f64 {
    let record = std::fs::read_to_string(demo_record_path(demos)).ok();
    record.and_then(|r| serde_json::from_str::<crate::demos::DemoSummary>(&r).ok()).map_or(0.0, |s| s.seconds)
}

/// A task's demos as the stages use them.
pub struct TaskDemos {
    pub task: String,
    pub path: PathBuf,
    pub demos: Demos,
    /// Seconds spent making them (recorded when this config's `out` made them; 0 for demos from elsewhere).
    pub seconds: f64,
}

impl TaskDemos {
    pub fn load(task: &str, path: PathBuf, seconds: f64) -> anyhow::Result<TaskDemos> {
        let demos = Demos::load(&path)?;
        Ok(TaskDemos { task: task.to_string(), path, demos, seconds })
    }
}

/// Pretraining of the task for `seed` (None for methods without pretraining). With `limit` it stops at the first
/// epoch end past that much of this call (`afro pretrain --max-seconds`: a machine held for a while saves where
/// it got, and the next one resumes there); the outcome says whether the stage finished.
pub fn ensure_pretrain(
    py: Python<'_>,
    cfg: &RunConfig,
    data: &TaskDemos,
    kind: Pretraining,
    seed: u64,
    quiet: bool,
    limit: Option<std::time::Duration>,
) -> anyhow::Result<Option<crate::pretrain::Outcome>> {
    let (task, demos, demos_path) = (data.task.as_str(), &data.demos, data.path.as_path());
    match kind {
        Pretraining::None => Ok(None),
        _ => {
            let dir = cfg.pretrain_dir(task, kind, seed);
            let out = crate::pretrain::run(py, cfg, kind, demos, demos_path, seed, &dir, quiet, limit)
                .with_context(|| format!("pretraining {task} (seed {seed}) in {}", dir.display()))?;
            Ok(Some(out))
        }
    }
}

/// Random inits the run's encoder is compared with.
const PROBE_RANDOM_INITS: u64 = 3;

/// One (task, method, seed): pretraining if the method has one, the policy with its evaluations, summary.json.
pub fn run_one(
    py: Python<'_>,
    cfg: &RunConfig,
    data: &TaskDemos,
    method: &str,
    seed: u64,
    quiet: bool,
) -> anyhow::Result<PathBuf> {
    let (task, demos, demos_path) = (data.task.as_str(), &data.demos, data.path.as_path());
    let m = cfg.method_config(method)?;
    let run_dir = cfg.run_dir(task, method, seed);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let pre = ensure_pretrain(py, cfg, data, m.pretrain, seed, quiet, None)?.map(|o| (o.checkpoint, o.seconds));
    let mut stages = BTreeMap::new();
    stages.insert("demos", data.seconds);
    if let Some((ck, secs)) = &pre {
        stages.insert("pretrain", *secs);
        link_pretrain(&run_dir, ck.parent().expect("checkpoint in a directory"))?;
    }
    let features = run_dir.join("features.safetensors");
    // A task of the user's own dataset has no simulator, hence no difficulty of the benchmarks.
    let difficulty = afro_envs::registry::find_simulated(task).map(|t| t.difficulty().label()).unwrap_or("Dataset");
    let mut summary = json!({
        "task": task,
        "difficulty": difficulty,
        "method": method,
        "seed": seed,
        "pretraining": (m.pretrain != Pretraining::None).then(|| m.pretrain.name()),
        "stages": stages,
        "evaluations": [],
    });
    // The encoder the report's probe and t-SNE look at: the policy's, or the pretrained one when the chain stops
    // after pretraining.
    let encoder_checkpoint = if cfg.stop_after == StopAfter::Pretrain {
        let (ck, _) = pre.as_ref().expect("validated: stop_after = pretrain needs a pretraining method");
        ck.clone()
    } else {
        let policy = crate::policy::run(
            py,
            cfg,
            task,
            &m,
            demos,
            demos_path,
            pre.as_ref().map(|(p, _)| p.as_path()),
            seed,
            &run_dir.join("policy"),
            quiet,
        )
        .with_context(|| format!("policy {task} / {method} (seed {seed})"))?;
        summary["stages"]["policy"] = json!(policy.seconds);
        summary["evaluations"] = json!(policy.evaluations);
        policy.checkpoint
    };
    if afro_report::features::Features::load(&features).is_err() {
        crate::features::write(py, cfg.encoder(), demos, &encoder_checkpoint, 1000, &features)
            .with_context(|| format!("encoder features for {}", features.display()))?;
    }
    // The encoder against random inits of its architecture (the report's "did pretraining help" table).
    let probes = run_dir.join(afro_report::probes::FILE);
    if afro_report::probes::ProbeReport::load(&probes).is_err() && demos.episodes.len() >= 2 {
        let what = match (m.pretrain, m.encoder) {
            (Pretraining::None, EncoderMode::Frozen) => "random init",
            (Pretraining::None, _) => "trained",
            _ => "encoder",
        };
        let label = format!("{method} ({what})");
        let report = crate::probes::probe(
            py,
            cfg.encoder(),
            demos,
            &[(label, encoder_checkpoint.as_path())],
            &crate::probes::random_seeds(PROBE_RANDOM_INITS),
            &crate::probes::spec_of(cfg),
        )
        .with_context(|| format!("encoder probes for {}", probes.display()))?;
        report.save(&probes).with_context(|| format!("writing {}", probes.display()))?;
    }
    write_summary(&run_dir, &summary)?;
    Ok(run_dir)
}

fn write_summary(run_dir: &Path, summary: &serde_json::Value) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(summary)?;
    afro_data::write_atomic(&run_dir.join("summary.json"), text.as_bytes())
        .with_context(|| format!("writing {}", run_dir.join("summary.json").display()))
}

/// `RUN_DIR/pretrain` -> the shared pretraining directory (relative, so the tree can be moved).
fn link_pretrain(run_dir: &Path, pretrain_dir: &Path) -> anyhow::Result<()> {
    let link = run_dir.join("pretrain");
    let target = Path::new("..").join("..").join(
        pretrain_dir
            .strip_prefix(run_dir.parent().and_then(Path::parent).unwrap_or(Path::new("")))
            .unwrap_or(pretrain_dir),
    );
    if std::fs::symlink_metadata(&link).is_ok() {
        return Ok(());
    }
    #[cfg(unix)]
    std::os::unix::fs::symlink(&target, &link).with_context(|| format!("linking {}", link.display()))?;
    Ok(())
}

/// Existing demos are reused only if they are what the config asks for.
fn check_demos(cfg: &RunConfig, data: &TaskDemos) -> anyhow::Result<()> {
    let d = &cfg.demos;
    let have = (data.demos.episodes.len(), data.demos.shape.points);
    let mismatch = |what: String| {
        anyhow::anyhow!("{} holds {what}; delete it to make new demos, or choose another `out`", data.path.display())
    };
    if have.0 != d.episodes {
        return Err(mismatch(format!("{} episodes but demos.episodes = {}", have.0, d.episodes)));
    }
    if have.1 != d.points {
        return Err(mismatch(format!("{}-point clouds but demos.points = {}", have.1, d.points)));
    }
    if let Some(steps) = d.steps {
        if let Some(e) = data.demos.episodes.iter().find(|e| e.len() != steps) {
            return Err(mismatch(format!("episodes of {} steps but demos.steps = {steps}", e.len())));
        }
    }
    let info = &data.demos.info;
    // Clouds only: demos without points record no camera.
    if let Some(frame) = info.camera.get("frame").filter(|f| f.as_str() != d.point_frame.as_str()) {
        return Err(mismatch(format!(
            "points in the `{frame}` frame but demos.point_frame = \"{}\"",
            d.point_frame.as_str()
        )));
    }
    // Files from before the options were made in the default scene, with clipped actions.
    let before = afro_envs::Scene::default();
    for (key, before, want) in [
        (crate::demos::RETAINING_WALL_KEY, before.retaining_wall, d.retaining_wall),
        (crate::demos::RENDER_SITES_KEY, before.render_sites, d.render_sites),
        (crate::demos::TABLE_IN_CLOUD_KEY, before.table_in_cloud, d.table_in_cloud),
        (crate::demos::OBJECT_IN_STATE_KEY, before.object_in_state, d.object_in_state),
        (crate::demos::CLIP_ACTIONS_KEY, true, d.clip_actions),
    ] {
        let have = info.extra.get(key).map_or_else(|| before.to_string(), String::clone);
        if have != want.to_string() {
            return Err(mismatch(format!("demos made with {key} = {have} but demos.{key} = {want}")));
        }
    }
    Ok(())
}

/// The whole sweep; returns the run directories.
pub fn run_all(py: Python<'_>, cfg: &RunConfig, quiet: bool) -> anyhow::Result<Vec<PathBuf>> {
    let mut dirs = vec![];
    let total = cfg.tasks.len() * cfg.methods.len() * cfg.seeds.len();
    for task in &cfg.tasks {
        let (path, seconds) = ensure_demos(py, cfg, task)?;
        let data = TaskDemos::load(task, path, seconds)?;
        if !cfg.datasets.contains_key(task) {
            check_demos(cfg, &data)?;
        }
        for seed in &cfg.seeds {
            for method in &cfg.methods {
                eprintln!("run {}/{total}: {task} / {method} / seed {seed}", dirs.len() + 1);
                dirs.push(run_one(py, cfg, &data, method, *seed, quiet)?);
            }
        }
    }
    Ok(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reused_demos_report_the_seconds_recorded_when_they_were_made() {
        let dir = std::env::temp_dir().join(format!("afro-demo-record-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let demos = dir.join("dial-turn.mcap");
        std::fs::write(&demos, b"demos").unwrap();
        // Demos from elsewhere carry no record.
        assert_eq!(recorded_demo_seconds(&demos), 0.0);
        std::fs::write(dir.join("dial-turn.json"), r#"{"kept": 25, "candidates": 25, "seconds": 16.25}"#).unwrap();
        assert_eq!(recorded_demo_seconds(&demos), 16.25);
        // A record that is not one reads as none.
        std::fs::write(dir.join("dial-turn.json"), "not json").unwrap();
        assert_eq!(recorded_demo_seconds(&demos), 0.0);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn reused_demos_must_come_from_the_configured_scene_and_frame() {
        let dir = std::env::temp_dir().join(format!("afro-demo-scene-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("sample.mcap");
        afro_data::sample::write_sample(&path).unwrap();
        let mut data = TaskDemos::load("sample", path, 0.0).unwrap();
        let mut cfg = RunConfig::default();
        cfg.demos.episodes = afro_data::sample::EPISODES;
        cfg.demos.points = afro_data::sample::POINTS;
        // The sample records neither key: made before the options, so with the wall, in the world frame.
        check_demos(&cfg, &data).unwrap();
        // A switch set away from what the file records (absent: the earlier default) is refused, naming both,
        // until the file records it too.
        fn refused_until_recorded(
            cfg: &mut RunConfig,
            data: &mut TaskDemos,
            key: &str,
            recorded: bool,
            set: fn(&mut crate::config::DemosConfig),
        ) {
            set(&mut cfg.demos);
            let err = check_demos(cfg, data).unwrap_err().to_string();
            assert!(err.contains(&format!("{key} = {recorded} but demos.{key} = {}", !recorded)), "{err}");
            data.demos.info.extra.insert(key.into(), (!recorded).to_string());
            check_demos(cfg, data).unwrap();
        }
        use crate::demos::{
            CLIP_ACTIONS_KEY, OBJECT_IN_STATE_KEY, RENDER_SITES_KEY, RETAINING_WALL_KEY, TABLE_IN_CLOUD_KEY,
        };
        refused_until_recorded(&mut cfg, &mut data, RETAINING_WALL_KEY, true, |d| d.retaining_wall = false);
        refused_until_recorded(&mut cfg, &mut data, RENDER_SITES_KEY, false, |d| d.render_sites = true);
        // Files without the key kept the table in their clouds.
        refused_until_recorded(&mut cfg, &mut data, TABLE_IN_CLOUD_KEY, true, |d| d.table_in_cloud = false);
        // Files without the key observed the reference's agent_pos.
        refused_until_recorded(&mut cfg, &mut data, OBJECT_IN_STATE_KEY, false, |d| d.object_in_state = true);
        // Files without the key hold clipped actions.
        refused_until_recorded(&mut cfg, &mut data, CLIP_ACTIONS_KEY, true, |d| d.clip_actions = false);
        data.demos.info.camera.insert("frame".into(), "crop".into());
        let err = check_demos(&cfg, &data).unwrap_err().to_string();
        assert!(err.contains("`crop` frame but demos.point_frame = \"world\""), "{err}");
        cfg.demos.point_frame = afro_envs::PointFrame::Crop;
        check_demos(&cfg, &data).unwrap();
        let _ = std::fs::remove_dir_all(dir);
    }
}

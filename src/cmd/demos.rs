//! `afro demos`: expert demonstrations with point clouds from batched MJX rollouts, written as one MCAP dataset
//! per task. MetaWorld tasks use their scripted experts; Adroit tasks need `--expert PATH` (a trained expert).
//! An episode is kept when the task's success signal held on at least `--min-success-steps` steps (the
//! reference filter; default 5 for MetaWorld, 10 for Adroit); rejected episodes are replaced by the next
//! candidates and the tries recorded.

use crate::cmd::with_python;
use afro_envs::registry;
use afro_training::demos::DemoSettings;
use anyhow::Context;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Task name (the paper's MetaWorld split and its Adroit tasks; `afro demos --task list` prints them).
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
    /// Frame of the stored points: `world`, or `crop` (the camera-relative crop frame the reference stores)
    #[arg(long, value_parser = parse_frame, default_value = "world")]
    pub frame: afro_envs::PointFrame,
    /// Leave out the wall round MetaWorld's table top, as the reference code's bundled MetaWorld does
    /// (metaworld 3.1.1's scene has it). Evaluation then runs in the same scene.
    #[arg(long)]
    pub no_retaining_wall: bool,
    /// Draw MetaWorld's visible sites (the target marker among them) into the clouds, as the reference's OpenGL
    /// renderer does.
    #[arg(long)]
    pub render_sites: bool,
    /// Crop MetaWorld's clouds just above the table top, which the reference's crop keeps (beyond the paper);
    /// evaluation then crops alike.
    #[arg(long)]
    pub no_table_in_cloud: bool,
    /// End each step's agent_pos with the object's position (metaworld's obs[4:7]): privileged state beyond
    /// the paper, a diagnostic; evaluation then observes alike.
    #[arg(long)]
    pub object_in_state: bool,
    /// Record the scripted expert's actions as metaworld's `get_action` returns them, before the clip to [-1, 1]
    /// the env applies anyway (what the reference records).
    #[arg(long)]
    pub raw_actions: bool,
    /// Steps per episode (default: the task's cap, 200 for MetaWorld, 300 for Adroit).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Keep an episode if success held on at least this many steps (default: 5 for MetaWorld; 10 for Adroit,
    /// the reference's goal-achieved filter).
    #[arg(long)]
    pub min_success_steps: Option<usize>,
    /// The trained expert (required for Adroit tasks, which have no scripted one).
    #[arg(long)]
    pub expert: Option<PathBuf>,
    /// Give up after this many candidates per kept episode.
    #[arg(long, default_value_t = 10)]
    pub max_tries_per_episode: usize,
}

/// `--frame` by the config's own spelling of `demos.point_frame` (its serde names).
fn parse_frame(s: &str) -> Result<afro_envs::PointFrame, String> {
    use serde::de::IntoDeserializer;
    serde::Deserialize::deserialize(s.into_deserializer()).map_err(|e: serde::de::value::Error| e.to_string())
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.task == "list" {
        for t in registry::TASKS {
            println!("{:<18} {:?}", t.name, t.difficulty);
        }
        for t in registry::ADROIT_TASKS {
            println!("{:<18} {:?} (needs --expert)", t.name, t.difficulty);
        }
        return Ok(());
    }
    let task = registry::find_simulated(&a.task)?;
    anyhow::ensure!(a.episodes > 0 && a.batch > 0, "--episodes and --batch must be at least 1");
    afro_training::demos::check_expert(task, a.expert.as_deref())?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let path = a.out.join(format!("{}.mcap", task.name()));
    let settings = DemoSettings {
        episodes: a.episodes,
        seed: a.seed,
        batch: a.batch,
        points: a.points,
        frame: a.frame,
        scene: afro_envs::Scene {
            retaining_wall: !a.no_retaining_wall,
            render_sites: a.render_sites,
            table_in_cloud: !a.no_table_in_cloud,
            object_in_state: a.object_in_state,
        },
        steps: a.steps,
        min_success_steps: a.min_success_steps,
        max_tries_per_episode: a.max_tries_per_episode,
        expert: a.expert,
        clip_actions: !a.raw_actions,
    };
    with_python(|py| {
        let s = afro_training::demos::collect(py, task, &settings, &path)?;
        println!("wrote {} ({} episodes of {} candidates, {:.0} s)", path.display(), s.kept, s.candidates, s.seconds);
        Ok(())
    })
}

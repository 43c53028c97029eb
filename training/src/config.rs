//! The run config: one TOML file for the whole chain (demos -> pretraining -> policy -> evaluation -> report),
//! with `-s key.path=value` overrides and a sweep over tasks x methods x seeds. Every table rejects unknown
//! keys, so a misspelt key fails with its name.

use crate::policy_ema::PolicyEma;
use afro_models::afro::AfroConfig;
use afro_models::dynamo::DynamoConfig;
use afro_models::encoder::{EncoderConfig, EncoderKind};
use afro_models::point_mae::PointMaeConfig;
use afro_models::pointdif::PointDifConfig;
use afro_models::policy::{EncoderMode, PolicyConfig};
use anyhow::{bail, ensure, Context};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Where runs go: OUT/demos/TASK.mcap, OUT/TASK/METHOD/seedN/, OUT/report/.
    pub out: PathBuf,
    pub tasks: Vec<String>,
    pub methods: Vec<String>,
    pub seeds: Vec<u64>,
    /// Compute dtype of the networks: "f32" or "bf16" (parameters stay f32).
    pub compute: Compute,
    pub demos: DemosConfig,
    pub pretrain: PretrainConfig,
    pub policy: PolicyStageConfig,
    /// Methods beyond the built-in ones (`afro`, `afro-finetune`, `dp3`, `random-frozen`, `dynamo3d`,
    /// `point-mae`, `pointdif`), or
    /// redefinitions of them.
    pub method: BTreeMap<String, MethodConfig>,
    /// Tasks whose episodes come from an existing MCAP file (`afro ingest depth`, `afro import dp3`) instead of
    /// the scripted experts: task name -> file. Such a task needs no simulator unless a policy is trained.
    pub datasets: BTreeMap<String, PathBuf>,
    /// The last stage of the chain: "pretrain" (encoders only, e.g. on real-world data) or "policy" (all).
    pub stop_after: StopAfter,
    pub parallel: ParallelConfig,
}

/// Where `afro run` stops.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopAfter {
    Pretrain,
    #[default]
    Policy,
}

/// Data parallelism (`afro_lowering::mesh`). Not part of any stage's identity: a run resumed on another device
/// count continues (its numbers then differ within float rounding).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParallelConfig {
    /// Devices of the mesh: 1 (no mesh), N (the first N), 0 (every visible device). Training batches, demo and
    /// evaluation batches must split evenly over them.
    pub devices: usize,
}

impl Default for ParallelConfig {
    fn default() -> Self {
        ParallelConfig { devices: 1 }
    }
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            out: PathBuf::from("runs/afro"),
            tasks: vec!["dial-turn".into()],
            methods: vec!["afro".into(), "dp3".into()],
            seeds: vec![0],
            compute: Compute::F32,
            demos: DemosConfig::default(),
            pretrain: PretrainConfig::default(),
            policy: PolicyStageConfig::default(),
            method: BTreeMap::new(),
            datasets: BTreeMap::new(),
            stop_after: StopAfter::Policy,
            parallel: ParallelConfig::default(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemosConfig {
    pub episodes: usize,
    /// Environments rolled out at once.
    pub batch: usize,
    pub points: usize,
    /// The frame the demos' points are stored in, and so the frame policies see in evaluation: `world`, or `crop`
    /// (the camera-relative crop frame the reference stores its clouds in).
    pub point_frame: afro_envs::PointFrame,
    /// MetaWorld scenes keep the 12 cm wall round the table top that metaworld 3.1.1's scene has (`true`), or
    /// leave it out as the MetaWorld bundled with the reference code does (`false`). Demos and evaluation share
    /// it; Adroit scenes have no such wall (only `true` is accepted there).
    pub retaining_wall: bool,
    /// Clouds see MetaWorld's visible sites (the small spheres on the robot and objects, and the target marker
    /// metaworld moves to each episode's goal), as the reference's OpenGL renderer draws them (`true`); our
    /// renderer otherwise draws geoms only (`false`). Physics is the same either way. MetaWorld only.
    pub render_sites: bool,
    /// Clouds keep MetaWorld's table top (`true`: the reference's crop, whose floor z >= -0.795 in its frame lies
    /// at the table's lowest point) or are cropped just above it (`false`, beyond the paper: the points go to the
    /// robot and what stands on the table). Physics is the same either way. MetaWorld only.
    pub table_in_cloud: bool,
    /// agent_pos ends with the first observed object's position (`true`, beyond the paper: metaworld's
    /// obs[4:7], privileged state, so a policy need not find the object in the cloud; a diagnostic) or is the
    /// reference's nine values (`false`). MetaWorld only.
    pub object_in_state: bool,
    /// Record MetaWorld's scripted experts' actions clipped to [-1, 1], as the env executes them (`true`), or as
    /// metaworld's `get_action` returns them (`false`: what the reference records, with gains of 10-25 often
    /// several times past 1; the env clips before acting, so the episodes are the same). What the policy
    /// learns to predict, and so its normaliser's range. MetaWorld only.
    pub clip_actions: bool,
    /// Keep an episode when success held on at least this many steps (default: the task family's reference
    /// filter, 5 for MetaWorld, 10 for Adroit).
    pub min_success_steps: Option<usize>,
    pub seed: u64,
    /// Steps per demo episode (default: the task's cap, 200 for MetaWorld, 300 for Adroit).
    pub steps: Option<usize>,
    /// The trained expert of a task without a scripted one (Adroit), by task; default
    /// `experts/<task>/expert.safetensors`, where `afro expert train` writes it.
    pub experts: BTreeMap<String, PathBuf>,
}

impl DemosConfig {
    /// The scene demos and evaluation are built in.
    pub fn scene(&self) -> afro_envs::Scene {
        afro_envs::Scene {
            retaining_wall: self.retaining_wall,
            render_sites: self.render_sites,
            table_in_cloud: self.table_in_cloud,
            object_in_state: self.object_in_state,
        }
    }

    pub fn expert_path(&self, task: &str) -> PathBuf {
        self.experts.get(task).cloned().unwrap_or_else(|| PathBuf::from(format!("experts/{task}/expert.safetensors")))
    }
}

impl Default for DemosConfig {
    fn default() -> Self {
        DemosConfig {
            episodes: 25,
            batch: 25,
            points: 512,
            point_frame: afro_envs::PointFrame::World,
            retaining_wall: afro_envs::Scene::default().retaining_wall,
            render_sites: afro_envs::Scene::default().render_sites,
            table_in_cloud: afro_envs::Scene::default().table_in_cloud,
            object_in_state: afro_envs::Scene::default().object_in_state,
            clip_actions: true,
            min_success_steps: None,
            seed: 0,
            steps: None,
            experts: BTreeMap::new(),
        }
    }
}

/// Optimiser settings shared by both stages (AdamW with warm-up + cosine decay over the stage).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    pub b1: f64,
    pub b2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub warmup_steps: u64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig { lr: 1e-4, b1: 0.95, b2: 0.999, eps: 1e-8, weight_decay: 1e-6, warmup_steps: 5 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainConfig {
    pub epochs: u64,
    /// Windows per batch; each window gives (window - 1) / interval frame pairs.
    pub batch: usize,
    /// Frames per window (reference 33).
    pub window: usize,
    pub pad_before: usize,
    pub pad_after: usize,
    /// The last this many episodes are left out of pretraining (the reference holds out 1 of 25 as a validation
    /// split it never uses; 0 trains on all).
    pub holdout_episodes: usize,
    /// Encode each frame of a window once and build its pairs from those features (the reference code's way,
    /// half the encoder passes); `false` encodes both frames of every pair. The loss is the same either way.
    pub share_frames: bool,
    /// Normalise point clouds with the dataset's limits too (the reference does).
    pub normalize_points: bool,
    pub optim: OptimConfig,
    /// Log metrics every this many steps.
    pub log_every: u64,
    /// Write `last.safetensors` every this many epochs (and at the end).
    pub checkpoint_every: u64,
    /// The AFRO objective (networks, VICReg, EMA schedule, interval k, ablation switches). Its `encoder` is the
    /// encoder of every method.
    pub model: AfroConfig,
    /// The DynaMo-3D objective (`pretrain = "dynamo3d"`): windows of `frames` consecutive frames with this
    /// stage's padding, batch and optimiser; its encoder is `model.encoder`.
    pub dynamo3d: DynamoConfig,
    /// The static baselines (`pretrain = "point_mae"`, `"pointdif"`): every frame of a window of `frames`
    /// consecutive ones is a sample, with this stage's padding, batch and optimiser; their encoder is
    /// `model.encoder`.
    pub point_mae: PointMaeConfig,
    pub pointdif: PointDifConfig,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            epochs: 300,
            batch: 192,
            window: 33,
            pad_before: 1,
            pad_after: 7,
            holdout_episodes: 0,
            share_frames: true,
            normalize_points: true,
            optim: OptimConfig::default(),
            log_every: 10,
            checkpoint_every: 10,
            model: AfroConfig::default(),
            dynamo3d: DynamoConfig::default(),
            point_mae: PointMaeConfig::default(),
            pointdif: PointDifConfig::default(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyStageConfig {
    pub epochs: u64,
    pub batch: usize,
    /// Actions executed per policy call (reference 8).
    pub action_steps: usize,
    pub optim: OptimConfig,
    /// Peak learning rate of a fine-tuned encoder (default: the policy's).
    pub encoder_lr: Option<f64>,
    pub log_every: u64,
    /// Evaluate (and checkpoint) every this many epochs, and after the last.
    pub eval_every: u64,
    pub eval_episodes: usize,
    /// Environments per evaluation batch.
    pub eval_batch: usize,
    /// Seed of the evaluation episodes (distinct from the demos' seed).
    pub eval_seed: u64,
    /// Fresh initial states and sampling noise at every evaluation (the reference): the evaluation after epoch
    /// e uses seed `eval_seed + e`. `false` runs the same episodes every time, so curves differ only by training.
    pub eval_fresh: bool,
    /// Which steps' success counts: `any` step or the `chunk_tail` (the last obs_steps of each executed chunk,
    /// as the reference's runner counts).
    pub success_steps: afro_envs::evaluate::SuccessSteps,
    /// Cut evaluation episodes at this many env steps (default: the task's cap, 200 for MetaWorld).
    pub eval_max_steps: Option<usize>,
    /// Points per cloud the evaluation renders (default: the demos' `points`). The reference trains on 1024 and
    /// evaluates on 512; the encoder max-pools over points, so one policy takes either.
    pub eval_points: Option<usize>,
    /// The parameters' moving average, evaluated and saved in their place (off: the AFRO protocol; DP3's own
    /// protocol has it). Left out of the run identity while off.
    #[serde(skip_serializing_if = "PolicyEma::is_off")]
    pub ema: PolicyEma,
    /// How the encoder's output starts: as its parameters give it (`none`, the paper) or rescaled per dimension to
    /// zero mean and unit spread over the demos' frames (`standardize`, beyond the paper; see
    /// `features::standardize_output`). Left out of the run identity while `none`.
    #[serde(skip_serializing_if = "FeatureInit::is_none")]
    pub feature_init: FeatureInit,
    /// The policy network; its `encoder` and `encoder_mode` come from the method and the pretraining config.
    pub model: PolicyConfig,
}

impl Default for PolicyStageConfig {
    fn default() -> Self {
        PolicyStageConfig {
            epochs: 100,
            batch: 128,
            action_steps: 8,
            optim: OptimConfig { warmup_steps: 0, ..OptimConfig::default() },
            encoder_lr: None,
            log_every: 10,
            eval_every: 10,
            eval_episodes: 50,
            eval_batch: 50,
            eval_seed: 1_000_000,
            eval_fresh: false,
            success_steps: afro_envs::evaluate::SuccessSteps::Any,
            eval_max_steps: None,
            eval_points: None,
            ema: PolicyEma::default(),
            feature_init: FeatureInit::None,
            model: PolicyConfig::default(),
        }
    }
}

/// How the policy's encoder output is initialised (`policy.feature_init`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureInit {
    /// As the encoder's parameters give it (the paper's).
    #[default]
    None,
    /// Data-dependent: the final LayerNorm's scale and shift set so that each output dimension has zero mean
    /// and unit standard deviation over the demos' frames, before training. DP3's PointNet max-pools over
    /// mostly static scene points, so its output barely moves between frames (per-dimension spread about
    /// 0.03, and far less where only the object differs), while the state enters the condition spread over
    /// [-1, 1].
    Standardize,
}

impl FeatureInit {
    pub fn is_none(&self) -> bool {
        *self == FeatureInit::None
    }

    /// `standardize` rescales the encoder's final LayerNorm, which only DP3's PointNet with `final_norm` has.
    pub fn check_encoder(encoder: &EncoderConfig) -> anyhow::Result<()> {
        ensure!(
            encoder.kind == EncoderKind::Pointnet && encoder.pointnet.final_norm,
            "policy.feature_init = \"standardize\" rescales the encoder's final LayerNorm, which only the PointNet \
             encoder with final_norm = true has (this config: kind = {:?}, final_norm = {})",
            encoder.kind,
            encoder.pointnet.final_norm
        );
        Ok(())
    }
}

/// The networks' compute dtype (parameters and optimiser state stay f32).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Compute {
    #[default]
    F32,
    Bf16,
}

impl Compute {
    pub fn options(self) -> afro_lowering::LowerOptions {
        let compute = match self {
            Compute::F32 => afro_dsl::DType::F32,
            Compute::Bf16 => afro_dsl::DType::Bf16,
        };
        afro_lowering::LowerOptions { compute }
    }
}

/// What pretrains the encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pretraining {
    None,
    Afro,
    /// DynaMo-3D (the paper's 3D extension of DynaMo), a dynamics-aware baseline.
    Dynamo3d,
    /// Point-MAE (masked patch reconstruction), a static baseline.
    PointMae,
    /// PointDif (point-to-point diffusion), a static baseline.
    Pointdif,
}

impl Pretraining {
    pub fn name(self) -> &'static str {
        match self {
            Pretraining::None => "none",
            Pretraining::Afro => "afro",
            Pretraining::Dynamo3d => "dynamo3d",
            Pretraining::PointMae => "point_mae",
            Pretraining::Pointdif => "pointdif",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodConfig {
    pub pretrain: Pretraining,
    pub encoder: EncoderMode,
}

impl RunConfig {
    /// Reads `path` and applies `key.path=value` overrides before checking the config.
    pub fn load(path: &Path, overrides: &[String]) -> anyhow::Result<RunConfig> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
        Self::parse(&text, overrides).with_context(|| format!("config {}", path.display()))
    }

    pub fn parse(text: &str, overrides: &[String]) -> anyhow::Result<RunConfig> {
        let cfg: RunConfig = parse_with_overrides(text, overrides)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        if self.tasks.is_empty() || self.methods.is_empty() || self.seeds.is_empty() {
            bail!("`tasks`, `methods` and `seeds` must each name at least one entry");
        }
        for t in &self.tasks {
            let simulated = afro_envs::registry::find_simulated(t);
            match (simulated, self.datasets.contains_key(t), self.stop_after) {
                (Err(e), false, _) => bail!("tasks: {e}; a task of your own needs its file in [datasets]"),
                (Err(_), true, StopAfter::Policy) => bail!(
                    "task `{t}` has no simulator to train and evaluate a policy in; set stop_after = \"pretrain\" \
                     to pretrain encoders on its dataset"
                ),
                _ => {}
            }
        }
        for t in self.demos.experts.keys() {
            ensure!(
                self.tasks.contains(t) && afro_envs::registry::find_adroit(t).is_ok(),
                "demos.experts.{t}: experts are for the config's Adroit tasks (MetaWorld tasks use scripted ones)"
            );
        }
        if let Some(t) = self.datasets.keys().find(|t| !self.tasks.contains(t)) {
            bail!("datasets.{t}: `{t}` is not one of `tasks`");
        }
        for m in &self.methods {
            let c = self.method_config(m)?;
            if self.stop_after == StopAfter::Pretrain && c.pretrain == Pretraining::None {
                bail!("method `{m}` has no pretraining, so with stop_after = \"pretrain\" it would do nothing");
            }
            match (c.pretrain, c.encoder) {
                // (pretrain = "none" with a frozen encoder is the random-init control, `random-frozen`.)
                (Pretraining::None, EncoderMode::Finetune) => bail!(
                    "method `{m}`: encoder = \"finetune\" needs a pretrained encoder, but pretrain = \"none\" (a \
                     trained encoder from its random init is encoder = \"scratch\")"
                ),
                (kind, EncoderMode::Scratch) if kind != Pretraining::None => bail!(
                    "method `{m}`: encoder = \"scratch\" trains the encoder from its initialisation, so pretrain = \
                     \"{}\" would be unused; use pretrain = \"none\" (or encoder = \"finetune\")",
                    kind.name()
                ),
                _ => {}
            }
        }
        if self.policy.eval_max_steps == Some(0) {
            bail!("policy.eval_max_steps must be at least 1 (leave it out for the task's cap)");
        }
        self.policy.ema.validate()?;
        if self.policy.feature_init == FeatureInit::Standardize {
            FeatureInit::check_encoder(self.encoder())?;
        }
        if self.policy.eval_points == Some(0) {
            bail!("policy.eval_points must be at least 1 (leave it out for the demos' point count)");
        }
        let positive = [
            ("demos.episodes", self.demos.episodes as u64),
            ("demos.batch", self.demos.batch as u64),
            ("demos.points", self.demos.points as u64),
            ("pretrain.epochs", self.pretrain.epochs),
            ("pretrain.batch", self.pretrain.batch as u64),
            ("pretrain.log_every", self.pretrain.log_every),
            ("pretrain.checkpoint_every", self.pretrain.checkpoint_every),
            ("policy.epochs", self.policy.epochs),
            ("policy.batch", self.policy.batch as u64),
            ("policy.action_steps", self.policy.action_steps as u64),
            ("policy.log_every", self.policy.log_every),
            ("policy.eval_every", self.policy.eval_every),
            ("policy.eval_episodes", self.policy.eval_episodes as u64),
            ("policy.eval_batch", self.policy.eval_batch as u64),
        ];
        for (key, v) in positive {
            if v == 0 {
                bail!("{key} must be at least 1");
            }
        }
        let k = self.pretrain.model.interval;
        if k == 0 || self.pretrain.window < k + 1 || !(self.pretrain.window - 1).is_multiple_of(k) {
            bail!(
                "pretrain.window = {} with pretrain.model.interval = {k}: window - 1 must be a positive multiple of \
                 the interval",
                self.pretrain.window
            );
        }
        let dynamo = &self.pretrain.dynamo3d;
        if dynamo.frames < 2 {
            bail!("pretrain.dynamo3d.frames must be at least 2 (one transition), got {}", dynamo.frames);
        }
        let (mae, dif) = (&self.pretrain.point_mae, &self.pretrain.pointdif);
        for (key, encoder) in [("dynamo3d", &dynamo.encoder), ("point_mae", &mae.encoder), ("pointdif", &dif.encoder)] {
            if *encoder != EncoderConfig::default() && *encoder != self.pretrain.model.encoder {
                bail!(
                    "pretrain.{key}.encoder: every method uses one encoder, set in pretrain.model.encoder; leave \
                     pretrain.{key}.encoder out"
                );
            }
        }
        for (key, frames) in [("point_mae", mae.frames), ("pointdif", dif.frames)] {
            if frames < 2 {
                bail!("pretrain.{key}.frames must be at least 2 (the window sampler's shortest window), got {frames}");
            }
        }
        // The static baselines' graphs are cheap to build: a bad mask ratio or schedule fails here, not after
        // the demos (at the demos' point count; a dataset with another count is checked again at its stage).
        for m in &self.methods {
            let kind = self.method_config(m)?.pretrain;
            if let Some(built) = self.static_objective(kind, self.demos.points) {
                built.map_err(|e| anyhow::anyhow!("method `{m}`: pretrain.{}: {e}", kind.name()))?;
            }
        }
        let p = &self.policy.model;
        if p.obs_steps == 0 || p.obs_steps - 1 + self.policy.action_steps > p.horizon {
            bail!(
                "policy: obs_steps - 1 + action_steps ({} - 1 + {}) must fit in the horizon {}",
                p.obs_steps,
                self.policy.action_steps,
                p.horizon
            );
        }
        for (key, o) in [("pretrain.optim", &self.pretrain.optim), ("policy.optim", &self.policy.optim)] {
            if !(o.lr > 0.0 && o.lr.is_finite()) {
                bail!("{key}.lr must be positive, got {}", o.lr);
            }
        }
        Ok(())
    }

    /// A method by name: the config's own `[method.NAME]` or a built-in.
    pub fn method_config(&self, name: &str) -> anyhow::Result<MethodConfig> {
        if let Some(m) = self.method.get(name) {
            return Ok(m.clone());
        }
        Ok(match name {
            "afro" => MethodConfig { pretrain: Pretraining::Afro, encoder: EncoderMode::Frozen },
            "afro-finetune" => MethodConfig { pretrain: Pretraining::Afro, encoder: EncoderMode::Finetune },
            "dp3" => MethodConfig { pretrain: Pretraining::None, encoder: EncoderMode::Scratch },
            // AFRO's control: the same frozen-encoder policy on an encoder left at its random init.
            "random-frozen" => MethodConfig { pretrain: Pretraining::None, encoder: EncoderMode::Frozen },
            // The paper's dynamics-aware baseline: DynaMo-3D pretraining, then the same frozen-encoder policy.
            "dynamo3d" => MethodConfig { pretrain: Pretraining::Dynamo3d, encoder: EncoderMode::Frozen },
            // The paper's static 3D pretraining baselines, each followed by the same frozen-encoder policy.
            "point-mae" => MethodConfig { pretrain: Pretraining::PointMae, encoder: EncoderMode::Frozen },
            "pointdif" => MethodConfig { pretrain: Pretraining::Pointdif, encoder: EncoderMode::Frozen },
            other => bail!(
                "method `{other}` is neither built in (afro, afro-finetune, dp3, random-frozen, dynamo3d, \
                 point-mae, pointdif) nor defined in a [method.{other}] table"
            ),
        })
    }

    /// The graph of a static (single-frame) pretraining kind on clouds of `points`, None for the others.
    pub fn static_objective(&self, kind: Pretraining, points: usize) -> Option<afro_dsl::Result<afro_dsl::Graph>> {
        match kind {
            Pretraining::PointMae => Some(afro_models::point_mae::point_mae_objective(&self.point_mae_config(points))),
            Pretraining::Pointdif => Some(afro_models::pointdif::pointdif_objective(&self.pointdif_config(points))),
            _ => None,
        }
    }

    /// The Point-MAE objective as the pipeline runs it on clouds of `points`.
    pub fn point_mae_config(&self, points: usize) -> PointMaeConfig {
        PointMaeConfig { points, encoder: self.encoder().clone(), ..self.pretrain.point_mae.clone() }
    }

    /// The PointDif objective as the pipeline runs it on clouds of `points`.
    pub fn pointdif_config(&self, points: usize) -> PointDifConfig {
        PointDifConfig { points, encoder: self.encoder().clone(), ..self.pretrain.pointdif.clone() }
    }

    /// The encoder both stages use (the pretraining model's).
    pub fn encoder(&self) -> &EncoderConfig {
        &self.pretrain.model.encoder
    }

    /// The task's episodes: its `[datasets]` file, else the demos `afro run` makes in `OUT/demos/`.
    pub fn demos_path(&self, task: &str) -> PathBuf {
        match self.datasets.get(task) {
            Some(file) => file.clone(),
            None => self.out.join("demos").join(format!("{task}.mcap")),
        }
    }

    pub fn run_dir(&self, task: &str, method: &str, seed: u64) -> PathBuf {
        self.out.join(task).join(method).join(format!("seed{seed}"))
    }

    /// The pretrained encoder is shared by every method with the same pretraining on a task and seed.
    pub fn pretrain_dir(&self, task: &str, pretraining: Pretraining, seed: u64) -> PathBuf {
        self.out.join(task).join(format!("pretrain-{}", pretraining.name())).join(format!("seed{seed}"))
    }
}

/// `a.b.c=value`: value parsed as TOML (number, bool, array, quoted string), else taken as a bare string.
/// A TOML document with `key.path=value` overrides applied, deserialised into `T` (unchecked).
pub fn parse_with_overrides<T: serde::de::DeserializeOwned>(text: &str, overrides: &[String]) -> anyhow::Result<T> {
    let mut doc: toml::Table = toml::from_str(text).map_err(|e| anyhow::anyhow!("{}", e.message()))?;
    for o in overrides {
        apply_override(&mut doc, o)?;
    }
    // serde's message names an unknown key but not where a bad value sits: prefix the key path to it.
    serde_path_to_error::deserialize(toml::Value::Table(doc)).map_err(|e| {
        let path = e.path().to_string();
        let message = e.into_inner().message().to_string();
        if path == "." {
            anyhow::anyhow!("{message}")
        } else {
            anyhow::anyhow!("{path}: {message}")
        }
    })
}

fn apply_override(doc: &mut toml::Table, spec: &str) -> anyhow::Result<()> {
    let (path, raw) = spec.split_once('=').with_context(|| format!("-s `{spec}`: expected key.path=value"))?;
    let raw = raw.trim();
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let keys: Vec<&str> = path.trim().split('.').collect();
    if keys.iter().any(|k| k.is_empty()) {
        bail!("-s `{spec}`: empty key in `{path}`");
    }
    let mut table = doc;
    for k in &keys[..keys.len() - 1] {
        let entry = table.entry(k.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry.as_table_mut().with_context(|| format!("-s `{spec}`: `{k}` is not a table"))?;
    }
    table.insert(keys[keys.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_reach_nested_tables_and_parse_values() {
        let cfg = RunConfig::parse(
            "tasks = [\"push\"]\n[pretrain]\nepochs = 3\n",
            &["pretrain.model.fdm.hidden=32".into(), "policy.eval_episodes=7".into(), "methods=[\"dp3\"]".into()],
        )
        .unwrap();
        assert_eq!(cfg.pretrain.epochs, 3);
        assert_eq!(cfg.pretrain.model.fdm.hidden, 32);
        assert_eq!(cfg.policy.eval_episodes, 7);
        assert_eq!(cfg.methods, vec!["dp3".to_string()]);
        assert_eq!(cfg.tasks, vec!["push".to_string()]);
    }

    #[test]
    fn bad_keys_and_values_name_the_cause() {
        let e = RunConfig::parse("[pretrain]\nepochz = 3\n", &[]).unwrap_err().to_string();
        assert!(e.contains("epochz"), "{e}");
        let e = RunConfig::parse("tasks = [\"push-it\"]\n", &[]).unwrap_err().to_string();
        assert!(e.contains("push-it"), "{e}");
        let e = RunConfig::parse("methods = [\"mae\"]\n", &[]).unwrap_err().to_string();
        assert!(e.contains("mae") && e.contains("[method.mae]"), "{e}");
        let e = RunConfig::parse("[pretrain]\nwindow = 10\n", &[]).unwrap_err().to_string();
        assert!(e.contains("window"), "{e}");
        let e = RunConfig::parse("", &["policy.batch=0".into()]).unwrap_err().to_string();
        assert!(e.contains("policy.batch"), "{e}");
        let e = RunConfig::parse("", &["nonsense".into()]).unwrap_err().to_string();
        assert!(e.contains("key.path=value"), "{e}");
        let e = RunConfig::parse("[policy]\nepochs = \"ten\"\n", &[]).unwrap_err().to_string();
        assert!(e.contains("invalid type") || e.contains("expected"), "{e}");
    }

    #[test]
    fn methods_resolve_builtin_and_custom() {
        let cfg = RunConfig::parse(
            "methods = [\"afro\", \"mine\"]\n[method.mine]\npretrain = \"afro\"\nencoder = \"finetune\"\n",
            &[],
        )
        .unwrap();
        assert_eq!(cfg.method_config("afro").unwrap().encoder, EncoderMode::Frozen);
        assert_eq!(cfg.method_config("mine").unwrap().encoder, EncoderMode::Finetune);
        assert_eq!(cfg.method_config("dp3").unwrap().pretrain, Pretraining::None);
        let control = cfg.method_config("random-frozen").unwrap();
        assert_eq!((control.pretrain, control.encoder), (Pretraining::None, EncoderMode::Frozen));
        assert!(RunConfig::parse("methods = [\"random-frozen\"]\n", &[]).is_ok());
        let e = RunConfig::parse("methods = [\"m\"]\n[method.m]\npretrain = \"none\"\nencoder = \"finetune\"\n", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs a pretrained encoder"), "{e}");
        let dynamo = cfg.method_config("dynamo3d").unwrap();
        assert_eq!((dynamo.pretrain, dynamo.encoder), (Pretraining::Dynamo3d, EncoderMode::Frozen));
        assert!(cfg.pretrain_dir("push", Pretraining::Dynamo3d, 2).ends_with("push/pretrain-dynamo3d/seed2"));
        let e = RunConfig::parse("methods = [\"m\"]\n[method.m]\npretrain = \"mae\"\nencoder = \"frozen\"\n", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("mae") && e.contains("none") && e.contains("afro") && e.contains("dynamo3d"), "{e}");
        assert!(e.contains("point_mae") && e.contains("pointdif"), "the unknown kind's message lists every kind: {e}");
        for (method, kind) in [("point-mae", Pretraining::PointMae), ("pointdif", Pretraining::Pointdif)] {
            let m = cfg.method_config(method).unwrap();
            assert_eq!((m.pretrain, m.encoder), (kind, EncoderMode::Frozen));
        }
        assert!(cfg.pretrain_dir("push", Pretraining::PointMae, 0).ends_with("push/pretrain-point_mae/seed0"));
        // A static baseline's bad settings are refused when the config is read, with the key and the reason.
        let e = RunConfig::parse("methods = [\"point-mae\"]\n", &["pretrain.point_mae.mask_ratio=0.01".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("point-mae") && e.contains("mask_ratio 0.01"), "{e}");
        let e = RunConfig::parse("methods = [\"pointdif\"]\n", &["pretrain.pointdif.intervals=3".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("pretrain.pointdif") && e.contains("3 intervals must split 2000 timesteps"), "{e}");
        // Unused, the same settings do not stop a run of other methods.
        assert!(RunConfig::parse("", &["pretrain.pointdif.intervals=3".into()]).is_ok());
        let e = RunConfig::parse("", &["pretrain.point_mae.encoder.kind=\"point_transformer\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("pretrain.point_mae.encoder") && e.contains("pretrain.model.encoder"), "{e}");
        let e = RunConfig::parse("methods = [\"dynamo3d\"]\n", &["pretrain.dynamo3d.frames=1".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("pretrain.dynamo3d.frames"), "{e}");
        let e = RunConfig::parse("", &["pretrain.dynamo3d.encoder.kind=\"point_transformer\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("pretrain.model.encoder"), "{e}");
    }

    #[test]
    fn the_reference_config_selects_the_authors_code_values() {
        use afro_envs::evaluate::SuccessSteps;
        use afro_models::afro::{EmaTiming, TeacherInit};
        use afro_models::diffusion::DdimUpdate;
        use afro_models::dit::TimestepInit;
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/reference.toml");
        let r = RunConfig::load(&path, &[]).unwrap();
        let paper = RunConfig::load(&path.with_file_name("paper.toml"), &[]).unwrap();
        let m = &r.pretrain.model;
        assert_eq!((m.interval, r.pretrain.pad_before, r.pretrain.pad_after), (2, 0, 7));
        assert_eq!(r.pretrain.holdout_episodes, 1);
        assert_eq!(m.teacher_init, TeacherInit::Independent);
        assert_eq!(m.ema.timing, EmaTiming::BeforeStep);
        assert!(!m.fdm.zero_init_output);
        assert_eq!(m.fdm.timestep_init, TimestepInit::Xavier);
        assert!(r.policy.eval_fresh);
        assert_eq!(r.policy.success_steps, SuccessSteps::ChunkTail);
        assert_eq!(r.policy.encoder_lr, Some(1e-5));
        assert_eq!(r.policy.model.sampler.ddim_update, DdimUpdate::Diffusers011);
        assert_eq!((r.demos.points, r.policy.eval_points), (1024, Some(512)));
        assert_eq!(r.demos.point_frame, afro_envs::PointFrame::Crop);
        assert!(!r.demos.retaining_wall && r.demos.render_sites, "the bundled MetaWorld's scene and renderer");
        assert!(!r.demos.clip_actions, "the reference records metaworld's get_action unclipped");
        assert_eq!(r.pretrain.model.target_norm, afro_models::afro::TargetNorm::None);
        // The rest is the paper protocol's.
        assert_eq!((r.tasks.clone(), r.demos.episodes, r.pretrain.epochs), (paper.tasks, 25, paper.pretrain.epochs));
        assert_eq!((r.policy.epochs, r.policy.eval_episodes), (paper.policy.epochs, paper.policy.eval_episodes));
    }

    #[test]
    fn the_object_visible_config_is_the_paper_protocol_with_its_two_switches() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/object-visible.toml");
        let r = RunConfig::load(&path, &[]).unwrap();
        let paper = RunConfig::load(&path.with_file_name("paper.toml"), &[]).unwrap();
        assert!(!r.demos.table_in_cloud && paper.demos.table_in_cloud);
        assert_eq!((r.policy.feature_init, paper.policy.feature_init), (FeatureInit::Standardize, FeatureInit::None));
        assert_eq!(r.methods, ["afro", "dp3", "random-frozen"]);
        // Everything else is the paper protocol's: with the two switches set back, the configs agree.
        let back = RunConfig::load(
            &path,
            &["demos.table_in_cloud=true".into(), "policy.feature_init=\"none\"".into(), "out=\"runs/paper\"".into()],
        )
        .unwrap();
        assert_eq!(toml::to_string(&back.demos).unwrap(), toml::to_string(&paper.demos).unwrap());
        assert_eq!(toml::to_string(&back.pretrain).unwrap(), toml::to_string(&paper.pretrain).unwrap());
        assert_eq!(toml::to_string(&back.policy).unwrap(), toml::to_string(&paper.policy).unwrap());
        assert_eq!((back.tasks, back.seeds, back.out), (paper.tasks, paper.seeds, paper.out));
    }

    #[test]
    fn the_policy_average_is_off_unless_asked_and_checked_when_on() {
        let off = RunConfig::parse("", &[]).unwrap();
        assert!(!off.policy.ema.enabled);
        // Off, it is not part of the policy's identity, so runs from before it existed still resume.
        assert!(!toml::to_string(&off.policy).unwrap().contains("ema"));
        let on = RunConfig::parse("", &["policy.ema.enabled=true".into(), "policy.ema.power=0.5".into()]).unwrap();
        assert!(on.policy.ema.enabled && on.policy.ema.power == 0.5 && on.policy.ema.max == 0.9999);
        assert!(toml::to_string(&on.policy).unwrap().contains("[ema]"));
        let e = format!(
            "{:#}",
            RunConfig::parse("", &["policy.ema.enabled=true".into(), "policy.ema.max=1.0".into()]).unwrap_err()
        );
        assert!(e.contains("policy.ema") && e.contains("max = 1"), "{e}");
        let e = format!("{:#}", RunConfig::parse("", &["policy.ema.decay=0.99".into()]).unwrap_err());
        assert!(e.contains("decay"), "{e}");
    }

    #[test]
    fn the_reference_scene_is_two_demos_switches_off_by_default() {
        let d = RunConfig::parse("", &[]).unwrap().demos;
        assert!(d.retaining_wall && !d.render_sites, "metaworld's own scene by default");
        let r = RunConfig::parse("", &["demos.retaining_wall=false".into(), "demos.render_sites=true".into()]).unwrap();
        assert!(!r.demos.retaining_wall && r.demos.render_sites);
    }

    #[test]
    fn clouds_keep_the_table_unless_told_otherwise() {
        assert!(RunConfig::parse("", &[]).unwrap().demos.table_in_cloud, "the reference's crop keeps it");
        let r = RunConfig::parse("", &["demos.table_in_cloud=false".into()]).unwrap();
        assert!(!r.demos.table_in_cloud && !r.demos.scene().table_in_cloud);
    }

    #[test]
    fn the_state_leaves_out_the_object_unless_told_otherwise() {
        assert!(!RunConfig::parse("", &[]).unwrap().demos.object_in_state, "the reference's agent_pos");
        let r = RunConfig::parse("", &["demos.object_in_state=true".into()]).unwrap();
        assert!(r.demos.object_in_state && r.demos.scene().object_in_state);
    }

    #[test]
    fn demos_record_clipped_expert_actions_unless_told_otherwise() {
        assert!(RunConfig::parse("", &[]).unwrap().demos.clip_actions);
        assert!(!RunConfig::parse("", &["demos.clip_actions=false".into()]).unwrap().demos.clip_actions);
    }

    #[test]
    fn compute_selects_the_lowering_dtype() {
        let cfg = RunConfig::parse("compute = \"bf16\"\n", &[]).unwrap();
        assert_eq!(cfg.compute.options().compute, afro_dsl::DType::Bf16);
        assert_eq!(RunConfig::parse("", &[]).unwrap().compute.options().compute, afro_dsl::DType::F32);
    }

    #[test]
    fn unknown_switch_values_are_refused_with_the_key_named() {
        for (key, value) in [
            ("pretrain.model.ema.timing", "\"during\""),
            ("pretrain.model.fdm.timestep_init", "\"kaiming\""),
            ("pretrain.model.teacher_init", "\"twin\""),
            ("policy.success_steps", "\"last\""),
            ("policy.model.sampler.ddim_update", "\"diffusers_0_30\""),
            ("compute", "\"f16\""),
            ("demos.point_frame", "\"camera\""),
            ("demos.retaining_wall", "\"no\""),
            ("demos.render_sites", "1"),
            ("demos.clip_actions", "\"raw\""),
            ("demos.table_in_cloud", "0"),
            ("demos.object_in_state", "\"yes\""),
        ] {
            let e = format!("{:#}", RunConfig::parse("", &[format!("{key}={value}")]).unwrap_err());
            let leaf = key.rsplit('.').next().unwrap();
            assert!(e.contains(leaf), "{key}: {e}");
        }
    }
}

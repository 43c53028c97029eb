//! Optimiser specs: declarative descriptions that the lowering maps onto optax (never a hand-written optimiser).

use crate::error::{Result, SpecError};
use serde::{Deserialize, Serialize};

/// Learning-rate schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
pub enum Schedule {
    Constant,
    /// optax.warmup_cosine_decay_schedule from 0 to `lr` over `warmup_steps`, then cosine to `end_value`
    /// at `decay_steps` (total steps, warm-up included).
    WarmupCosine {
        warmup_steps: u64,
        decay_steps: u64,
        end_value: f64,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerSpec {
    /// Only "adamw" for now; the field exists so files say what they mean.
    #[serde(default = "adamw")]
    pub name: String,
    pub lr: f64,
    #[serde(default = "b1")]
    pub b1: f64,
    #[serde(default = "b2")]
    pub b2: f64,
    #[serde(default = "eps")]
    pub eps: f64,
    #[serde(default = "wd")]
    pub weight_decay: f64,
    #[serde(default = "constant")]
    pub schedule: Schedule,
    /// Clip the global gradient norm to this value before the update.
    #[serde(default)]
    pub clip_grad_norm: Option<f64>,
    /// Parameters whose names start with a group's prefix train at that group's peak learning rate
    /// (same schedule shape), e.g. a fine-tuned encoder at its own rate; the first matching group wins.
    #[serde(default)]
    pub groups: Vec<ParamGroup>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamGroup {
    pub prefix: String,
    pub lr: f64,
}

impl OptimizerSpec {
    /// The group index of a parameter (None: the default group).
    pub fn group_of(&self, name: &str) -> Option<usize> {
        self.groups.iter().position(|g| name.starts_with(&g.prefix))
    }
}

fn adamw() -> String {
    "adamw".into()
}
fn b1() -> f64 {
    0.95
}
fn b2() -> f64 {
    0.999
}
fn eps() -> f64 {
    1e-8
}
fn wd() -> f64 {
    1e-6
}
fn constant() -> Schedule {
    Schedule::Constant
}

impl OptimizerSpec {
    /// The reference AFRO/DP3 optimiser: AdamW 1e-4, betas (0.95, 0.999), eps 1e-8, weight decay 1e-6.
    pub fn afro_default(total_steps: u64, warmup_steps: u64) -> OptimizerSpec {
        OptimizerSpec {
            name: adamw(),
            lr: 1e-4,
            b1: b1(),
            b2: b2(),
            eps: eps(),
            weight_decay: wd(),
            schedule: Schedule::WarmupCosine { warmup_steps, decay_steps: total_steps, end_value: 0.0 },
            clip_grad_norm: None,
            groups: vec![],
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(SpecError::Spec(format!("optimizer: {m}")));
        if self.name != "adamw" {
            return bad(format!("unknown optimizer `{}` (supported: adamw)", self.name));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("lr must be positive, got {}", self.lr));
        }
        for (n, v) in [("b1", self.b1), ("b2", self.b2)] {
            if !(0.0..1.0).contains(&v) {
                return bad(format!("{n} must be in [0, 1), got {v}"));
            }
        }
        if self.eps <= 0.0 || self.weight_decay < 0.0 {
            return bad("eps must be positive and weight_decay non-negative".into());
        }
        for g in &self.groups {
            if g.prefix.is_empty() || !(g.lr > 0.0 && g.lr.is_finite()) {
                return bad(format!("group `{}` needs a non-empty prefix and a positive lr, got {}", g.prefix, g.lr));
            }
        }
        if let Some(c) = self.clip_grad_norm {
            if c <= 0.0 {
                return bad(format!("clip_grad_norm must be positive, got {c}"));
            }
        }
        if let Schedule::WarmupCosine { warmup_steps, decay_steps, .. } = self.schedule {
            if decay_steps <= warmup_steps {
                return bad(format!("decay_steps ({decay_steps}) must exceed warmup_steps ({warmup_steps})"));
            }
        }
        Ok(())
    }
}

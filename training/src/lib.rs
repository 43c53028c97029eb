//! The pipelines from demonstrations to evaluated policies.
//!
//! Pure Rust: [`config`] (the run TOML), [`dataset`] (MCAP demos in memory), [`normalize`] (per-channel limits),
//! [`windows`] (AFRO frame pairs and policy sequences with the reference's edge padding), [`prefetch`] (batches
//! built on a background thread), [`checkpoint`] (safetensors, atomic), [`metrics`] (JSONL).
//! With Python: [`demos`], [`pretrain`], [`policy`] (with [`policy_ema`], the
//! parameters' moving average it may act with) drive the MJX rollouts and the lowered JAX functions;
//! [`run`] chains the stages over a sweep.

pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod demos;
pub mod eval_parts;
pub mod expert;
pub mod features;
pub mod metrics;
pub mod normalize;
pub mod policy;
pub mod policy_ema;
pub mod prefetch;
pub mod pretrain;
pub mod probes;
pub mod run;
pub mod stage;
pub mod windows;

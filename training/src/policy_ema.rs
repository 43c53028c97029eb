//! The policy's exponential moving average (`[policy.ema]`): the average of the parameters over the steps,
//! which diffusion policies act with (Diffusion Policy's and DP3's EMAModel; off in the AFRO protocol). The
//! average is what is evaluated and what the checkpoints hold under the policy's names, so `afro eval`, the
//! encoder export and the probes read it without knowing; `last.safetensors` also keeps the optimised
//! parameters, under [`ONLINE`], for the resume.

use crate::checkpoint::HostTensor;
use anyhow::bail;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The decay schedule of the reference's EMAModel: no averaging for the first `update_after_step` + 2 updates,
/// then `1 - (1 + s / inv_gamma)^-power` clamped to `[min, max]`, `s` counting the updates after those.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyEma {
    /// Off (the default): the AFRO protocol evaluates the optimised parameters.
    pub enabled: bool,
    pub power: f64,
    pub inv_gamma: f64,
    pub min: f64,
    pub max: f64,
    pub update_after_step: u64,
}

impl Default for PolicyEma {
    /// DP3's settings (power 0.75, at most 0.9999), off.
    fn default() -> Self {
        PolicyEma { enabled: false, power: 0.75, inv_gamma: 1.0, min: 0.0, max: 0.9999, update_after_step: 0 }
    }
}

/// Where `last.safetensors` keeps the optimised parameters beside their average.
pub const ONLINE: &str = "online.";

impl PolicyEma {
    /// Off, whatever the other fields say: the run identity then leaves the table out (so checkpoints from
    /// before it existed still resume).
    pub fn is_off(&self) -> bool {
        !self.enabled
    }

    /// The decay of the average after optimiser step `step` (1 for the first step).
    pub fn decay(&self, step: u64) -> f64 {
        // The reference counts its updates from 0 and takes one more off (`max(0, n - after - 1)`).
        let s = step.saturating_sub(1).saturating_sub(self.update_after_step + 1);
        if s == 0 {
            return 0.0;
        }
        let value = 1.0 - (1.0 + s as f64 / self.inv_gamma).powf(-self.power);
        value.clamp(self.min, self.max)
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        if !self.enabled {
            return Ok(());
        }
        let PolicyEma { power, inv_gamma, min, max, .. } = *self;
        let positive = |v: f64| v > 0.0 && v.is_finite();
        if !(positive(power) && positive(inv_gamma)) {
            bail!("policy.ema: power and inv_gamma must be positive, got {power} and {inv_gamma}");
        }
        if !(0.0 <= min && min <= max && max < 1.0) {
            bail!("policy.ema: need 0 <= min <= max < 1, got min = {min}, max = {max}");
        }
        Ok(())
    }
}

/// The average while a policy trains: the jitted update (donating the old average) and where it stands.
pub struct Average<'py> {
    update: Bound<'py, PyAny>,
    pub params: Bound<'py, PyAny>,
    schedule: PolicyEma,
    step: u64,
}

impl<'py> Average<'py> {
    /// Goes on from the average `params` after `step` steps; it owns their buffers (the update donates them):
    /// a fresh start passes [`copy_tree`] of the parameters.
    pub fn new(schedule: &PolicyEma, params: Bound<'py, PyAny>, step: u64) -> PyResult<Self> {
        let update = afro_lowering::ema_update(params.py())?.into_bound(params.py());
        Ok(Average { update, params, schedule: schedule.clone(), step })
    }

    /// After each optimiser step, with the parameters it returned.
    pub fn step(&mut self, online: &Bound<'py, PyAny>) -> PyResult<()> {
        self.step += 1;
        let decay = self.schedule.decay(self.step);
        self.params = self.update.call1((&self.params, online, decay))?;
        Ok(())
    }
}

/// One dict of the average under the policy's names and the optimised parameters under [`ONLINE`].
pub fn with_online<'py>(average: &Bound<'py, PyAny>, online: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
    let out = average.cast::<PyDict>()?.copy()?;
    for (k, v) in online.cast::<PyDict>()?.iter() {
        out.set_item(format!("{ONLINE}{}", k.extract::<String>()?), v)?;
    }
    Ok(out)
}

/// A checkpoint's parameters split into (the policy's, the optimised ones under [`ONLINE`] without it), moved
/// rather than copied (a policy's tensors are up to a gigabyte).
pub fn split_online(
    params: BTreeMap<String, HostTensor>,
) -> (BTreeMap<String, HostTensor>, BTreeMap<String, HostTensor>) {
    let (mut policy, mut online) = (BTreeMap::new(), BTreeMap::new());
    for (k, t) in params {
        match k.strip_prefix(ONLINE) {
            Some(name) => online.insert(name.to_string(), t),
            None => policy.insert(k, t),
        };
    }
    (policy, online)
}

/// A fresh average: a copy of `params` on their devices (the update donates its average, so it must not be
/// the parameters' own buffers).
pub fn copy_tree<'py>(params: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    let py = params.py();
    let copy = py.import("jax.numpy")?.getattr("copy")?;
    py.import("jax.tree_util")?.call_method1("tree_map", (copy, params))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_decay_follows_the_reference_schedule() {
        let ema = PolicyEma { enabled: true, ..PolicyEma::default() };
        // Updates 0 and 1 of the reference copy the parameters; update n >= 2 decays by 1 - n^-0.75 (n - 1 + 1).
        assert_eq!(ema.decay(1), 0.0);
        assert_eq!(ema.decay(2), 0.0);
        assert!((ema.decay(3) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-15); // 0.4054
        assert!((ema.decay(3) - 0.405_396_442_2).abs() < 1e-9);
        assert!((ema.decay(102) - (1.0 - 101f64.powf(-0.75))).abs() < 1e-15); // 0.969
                                                                              // 1 - (1 + s)^-0.75 reaches 0.9999 at s = 10^(16/3) - 1, about 215,443.
        assert!(ema.decay(215_000) < 0.9999);
        assert_eq!(ema.decay(216_000), 0.9999);
        let later = PolicyEma { update_after_step: 10, min: 0.5, ..ema.clone() };
        assert_eq!(later.decay(12), 0.0);
        assert_eq!(later.decay(13), 0.5); // 1 - 2^-0.75 = 0.405, raised to the floor
        assert!((later.decay(20) - (1.0 - 9f64.powf(-0.75))).abs() < 1e-15);
    }

    #[test]
    fn bad_settings_are_refused_with_their_values() {
        let on = PolicyEma { enabled: true, ..PolicyEma::default() };
        assert!(on.validate().is_ok());
        let e = PolicyEma { max: 1.0, ..on.clone() }.validate().unwrap_err().to_string();
        assert!(e.contains("max < 1") && e.contains("max = 1"), "{e}");
        let e = PolicyEma { power: 0.0, ..on.clone() }.validate().unwrap_err().to_string();
        assert!(e.contains("power"), "{e}");
        // Off, nothing is checked (and nothing used).
        assert!(PolicyEma { max: 2.0, ..PolicyEma::default() }.validate().is_ok());
    }

    #[test]
    fn the_online_parameters_split_off_by_their_prefix() {
        let t = |v: f32| HostTensor::f32(vec![1], &[v]);
        let params: BTreeMap<String, HostTensor> = [
            ("encoder.w".to_string(), t(1.0)),
            ("online.encoder.w".to_string(), t(2.0)),
            ("unet.b".to_string(), t(3.0)),
            ("online.unet.b".to_string(), t(4.0)),
        ]
        .into();
        let (policy, online) = split_online(params);
        assert_eq!(policy.keys().collect::<Vec<_>>(), ["encoder.w", "unet.b"]);
        assert_eq!(online.keys().collect::<Vec<_>>(), ["encoder.w", "unet.b"]);
        assert_eq!(online["unet.b"], t(4.0));
        assert_eq!(policy["encoder.w"], t(1.0));
    }
}

//! Linear probe: how much of the low-dimensional state a ridge regression reads off the features.
//!
//! Every `test_every`-th sample is held out (deterministic, spread over the trajectory). Features are
//! standardised and targets centred with training statistics, so the unpenalised intercept drops out and λ
//! acts on comparable scales.

use faer::linalg::solvers::Solve;
use faer::{Mat, MatRef, Side};

#[derive(Clone, Debug, PartialEq)]
pub struct Probe {
    /// Test R² per state dimension; `None` where the test targets are constant (R² undefined).
    pub r2: Vec<Option<f64>>,
    pub train: usize,
    pub test: usize,
}

impl Probe {
    /// Mean test R² over the dimensions where it is defined.
    pub fn mean_r2(&self) -> Option<f64> {
        let defined: Vec<f64> = self.r2.iter().flatten().copied().collect();
        (!defined.is_empty()).then(|| defined.iter().sum::<f64>() / defined.len() as f64)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProbeError {
    #[error("too few samples for a probe: {0} (needs at least 2 training and 1 test sample)")]
    TooFew(usize),
    #[error("XᵀX + λI is not positive definite (λ = {0}); use a larger λ")]
    NotPositiveDefinite(f64),
}

/// Ridge weights w minimising ‖Xw − Y‖² + λ‖w‖²: the solution of (XᵀX + λI) w = XᵀY, through a Cholesky (LLᵀ)
/// factorisation. No intercept: centre the data first.
pub fn ridge(x: MatRef<'_, f64>, y: MatRef<'_, f64>, lambda: f64) -> Result<Mat<f64>, ProbeError> {
    let mut gram = x.transpose() * x;
    for i in 0..gram.nrows() {
        gram[(i, i)] += lambda;
    }
    let llt = gram.llt(Side::Lower).map_err(|_| ProbeError::NotPositiveDefinite(lambda))?;
    Ok(llt.solve(x.transpose() * y))
}

/// Coefficient of determination of each column: 1 − SS_res / SS_tot, around the test targets' own mean.
pub fn r2(pred: MatRef<'_, f64>, truth: MatRef<'_, f64>) -> Vec<Option<f64>> {
    (0..truth.ncols())
        .map(|j| {
            let n = truth.nrows() as f64;
            let mean = (0..truth.nrows()).map(|i| truth[(i, j)]).sum::<f64>() / n;
            let ss_tot: f64 = (0..truth.nrows()).map(|i| (truth[(i, j)] - mean).powi(2)).sum();
            let ss_res: f64 = (0..truth.nrows()).map(|i| (truth[(i, j)] - pred[(i, j)]).powi(2)).sum();
            // Relative threshold: a constant state dimension has ss_tot at rounding level.
            let scale = (0..truth.nrows()).map(|i| truth[(i, j)].abs()).fold(1e-300, f64::max);
            (ss_tot > 1e-12 * n * scale * scale).then(|| 1.0 - ss_res / ss_tot)
        })
        .collect()
}

/// Fits on the training split of row-major `x` [n, d] → `y` [n, s] and scores R² on the test split.
pub fn linear_probe(
    x: &[f32],
    d: usize,
    y: &[f32],
    s: usize,
    lambda: f64,
    test_every: usize,
) -> Result<Probe, ProbeError> {
    linear_probe_split(x, d, y, s, lambda, |i| test_every > 0 && i % test_every == test_every - 1)
}

/// [`linear_probe`] with the test rows chosen by `is_test` (for example whole episodes, so that no test frame
/// has a near-identical neighbour in the training split).
pub fn linear_probe_split(
    x: &[f32],
    d: usize,
    y: &[f32],
    s: usize,
    lambda: f64,
    is_test: impl Fn(usize) -> bool,
) -> Result<Probe, ProbeError> {
    let n = x.len().checked_div(d).unwrap_or(0);
    let train: Vec<usize> = (0..n).filter(|&i| !is_test(i)).collect();
    let test: Vec<usize> = (0..n).filter(|&i| is_test(i)).collect();
    if train.len() < 2 || test.is_empty() {
        return Err(ProbeError::TooFew(n));
    }
    let gather = |rows: &[usize], data: &[f32], width: usize| {
        Mat::from_fn(rows.len(), width, |i, j| data[rows[i] * width + j] as f64)
    };
    let (mut xtr, mut xte) = (gather(&train, x, d), gather(&test, x, d));
    let (mut ytr, mut yte) = (gather(&train, y, s), gather(&test, y, s));
    for j in 0..d {
        let (mean, std) = column_stats(xtr.as_ref(), j);
        // A constant feature stays a zero column rather than dividing by zero.
        let std = if std > 1e-12 { std } else { 1.0 };
        for m in [&mut xtr, &mut xte] {
            for i in 0..m.nrows() {
                m[(i, j)] = (m[(i, j)] - mean) / std;
            }
        }
    }
    for j in 0..s {
        let (mean, _) = column_stats(ytr.as_ref(), j);
        for m in [&mut ytr, &mut yte] {
            for i in 0..m.nrows() {
                m[(i, j)] -= mean;
            }
        }
    }
    let w = ridge(xtr.as_ref(), ytr.as_ref(), lambda)?;
    let pred = &xte * &w;
    Ok(Probe { r2: r2(pred.as_ref(), yte.as_ref()), train: train.len(), test: test.len() })
}

fn column_stats(m: MatRef<'_, f64>, j: usize) -> (f64, f64) {
    let n = m.nrows() as f64;
    let mean = (0..m.nrows()).map(|i| m[(i, j)]).sum::<f64>() / n;
    let var = (0..m.nrows()).map(|i| (m[(i, j)] - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

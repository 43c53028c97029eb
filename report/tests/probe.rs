//! The ridge solver and the linear probe against cases whose answer is known.

mod common;

use afro_report::probe::{linear_probe, r2, ridge};
use common::Normal;
use faer::Mat;

fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut g = Normal::new(seed);
    (0..n).map(|_| g.sample() as f32).collect()
}

#[test]
fn ridge_matches_the_2x2_closed_form() {
    // X is 3×2, so XᵀX + λI is 2×2 and its inverse is [[d, −b], [−c, a]] / (ad − bc).
    let x = [[1.0, 2.0], [3.0, -1.0], [0.5, 4.0]];
    let y = [1.0, -2.0, 3.0];
    let lambda = 0.7;
    let (mut a, mut b, mut d, mut u, mut v) = (lambda, 0.0, lambda, 0.0, 0.0);
    for (row, t) in x.iter().zip(y) {
        a += row[0] * row[0];
        b += row[0] * row[1];
        d += row[1] * row[1];
        u += row[0] * t;
        v += row[1] * t;
    }
    let det = a * d - b * b;
    let expected = [(d * u - b * v) / det, (a * v - b * u) / det];
    let w =
        ridge(Mat::from_fn(3, 2, |i, j| x[i][j]).as_ref(), Mat::from_fn(3, 1, |i, _| y[i]).as_ref(), lambda).unwrap();
    assert!(
        (w[(0, 0)] - expected[0]).abs() < 1e-12 && (w[(1, 0)] - expected[1]).abs() < 1e-12,
        "{w:?} vs {expected:?}"
    );
}

#[test]
fn exact_linear_state_gives_r2_of_one() {
    let (n, d, s) = (400, 8, 3);
    let x = noise(n * d, 1);
    let weights = noise(d * s, 2);
    // state = x W + offset, exactly (up to f32 rounding).
    let y: Vec<f32> = (0..n)
        .flat_map(|i| {
            let (x, weights) = (&x, &weights);
            (0..s).map(move |k| (0..d).map(|j| x[i * d + j] * weights[j * s + k]).sum::<f32>() + k as f32)
        })
        .collect();
    let p = linear_probe(&x, d, &y, s, 1e-6, 5).unwrap();
    assert_eq!((p.train, p.test), (320, 80));
    assert!(p.r2.iter().all(|r| r.unwrap() > 0.9999), "{:?}", p.r2);
    assert!(p.mean_r2().unwrap() > 0.9999);
}

#[test]
fn noise_gives_r2_near_zero_or_below() {
    let (n, d, s) = (500, 16, 4);
    let p = linear_probe(&noise(n * d, 3), d, &noise(n * s, 4), s, 1.0, 5).unwrap();
    let m = p.mean_r2().unwrap();
    assert!(m < 0.05, "R² {m} on pure noise");
}

#[test]
fn constant_state_dimension_is_skipped() {
    let (n, d) = (50, 3);
    let x = noise(n * d, 5);
    let y: Vec<f32> = (0..n).flat_map(|i| [x[i * d], 2.5]).collect();
    let p = linear_probe(&x, d, &y, 2, 1e-6, 5).unwrap();
    assert!(p.r2[0].unwrap() > 0.999 && p.r2[1].is_none());
    assert!(p.mean_r2().unwrap() > 0.999);
}

#[test]
fn r2_by_hand_and_too_few_samples() {
    let truth = Mat::from_fn(4, 1, |i, _| i as f64); // mean 1.5, SS_tot 5
    let pred = Mat::from_fn(4, 1, |i, _| i as f64 + 0.5); // SS_res 1
    assert!((r2(pred.as_ref(), truth.as_ref())[0].unwrap() - 0.8).abs() < 1e-12);
    assert!(linear_probe(&[1.0, 2.0, 3.0], 1, &[1.0, 2.0, 3.0], 1, 1.0, 5).is_err());
}

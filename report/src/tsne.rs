//! t-SNE of encoder features (the `bhtsne` crate's exact gradient) and a check of how well the 2-D map keeps
//! tasks apart.
//!
//! The crate seeds its embedding from the thread RNG; we pass our own seeded start so a report is reproducible.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TsneOptions {
    pub perplexity: f32,
    pub epochs: usize,
    /// More samples are thinned to this many (exact t-SNE is O(N²) in time and memory).
    pub max_points: usize,
    pub seed: u64,
    /// Worker threads; 1 (the default) gives the same map every time, more are faster but not reproducible
    /// (parallel sums change with the schedule, and t-SNE amplifies the difference). 0: all cores.
    pub threads: usize,
}

impl Default for TsneOptions {
    fn default() -> Self {
        TsneOptions { perplexity: 30.0, epochs: 1000, max_points: 2000, seed: 0, threads: 1 }
    }
}

/// Fewer samples than this give no useful map (and the perplexity search needs some neighbours).
pub const MIN_POINTS: usize = 10;

/// Evenly spaced indices, at most `max` of them, so a thinned set still spans every trajectory.
pub fn subsample(n: usize, max: usize) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    (0..max).map(|i| i * n / max).collect()
}

/// Embeds the rows of `x` ([n, d], row-major) in 2-D; `None` below `MIN_POINTS` rows.
pub fn embed(x: &[f32], d: usize, opts: &TsneOptions) -> Option<Vec<[f32; 2]>> {
    let n = x.len().checked_div(d)?;
    if n < MIN_POINTS {
        return None;
    }
    let rows: Vec<&[f32]> = x.chunks_exact(d).collect();
    // bhtsne rejects a perplexity with 3·⌊perplexity⌋ > n − 1.
    let perplexity = opts.perplexity.min(((n - 1) / 3) as f32).max(1.0);
    let fit = || {
        let mut tsne = bhtsne::tSNE::<f32, &[f32], 2>::new(&rows);
        // The early-exaggeration phase (250 epochs by default) must end early enough for a short run to relax.
        let phase = (opts.epochs / 4).min(250);
        tsne.perplexity(perplexity)
            .epochs(opts.epochs)
            .stop_lying_epoch(phase)
            .momentum_switch_epoch(phase)
            .initial_embedding(initial(n, opts.seed))
            .exact(|a, b| {
                // Squared distances: the exact path puts them straight into the Gaussian kernel.
                a.iter().zip(b.iter()).map(|(p, q)| (p - q) * (p - q)).sum::<f32>()
            });
        tsne.embedding()
    };
    let y = match rayon::ThreadPoolBuilder::new().num_threads(opts.threads).build() {
        Ok(pool) => pool.install(fit),
        // No pool to be had: the global one still gives a map, if not a reproducible one.
        Err(_) => fit(),
    };
    Some(y.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
}

/// The usual t-SNE start: N(0, 1e-4²) per coordinate, from a small seeded generator (SplitMix64 + Box–Muller).
fn initial(n: usize, seed: u64) -> Vec<f32> {
    let mut state = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut uniform = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..2 * n)
        .map(|_| {
            let (u, v) = (uniform().max(f64::MIN_POSITIVE), uniform());
            (1e-4 * (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
        })
        .collect()
}

/// Leave-one-out 1-nearest-neighbour accuracy of `labels` in the embedding: near 1 when tasks form
/// separate clusters, near the largest class share when they are mixed.
pub fn nn_accuracy(points: &[[f32; 2]], labels: &[usize]) -> f64 {
    let dist = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    let correct = (0..points.len())
        .filter(|&i| {
            let nearest = (0..points.len())
                .filter(|&j| j != i)
                .min_by(|&a, &b| dist(points[i], points[a]).total_cmp(&dist(points[i], points[b])));
            nearest.is_some_and(|j| labels[j] == labels[i])
        })
        .count();
    correct as f64 / points.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subsample_is_even_and_bounded() {
        assert_eq!(subsample(5, 10), vec![0, 1, 2, 3, 4]);
        assert_eq!(subsample(10, 4), vec![0, 2, 5, 7]);
    }

    #[test]
    fn initial_is_small_and_seeded() {
        let a = initial(100, 1);
        assert_eq!(a, initial(100, 1));
        assert_ne!(a, initial(100, 2));
        let rms = (a.iter().map(|x| x * x).sum::<f32>() / a.len() as f32).sqrt();
        assert!(rms > 5e-5 && rms < 2e-4, "{rms}");
    }
}

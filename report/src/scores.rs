//! The protocol's numbers for one run: best evaluation, and means of the best 3 and best 5.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scores {
    pub best: f64,
    pub top3: f64,
    pub top5: f64,
    pub evaluations: usize,
}

/// Which of the three numbers a table shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Metric {
    Best,
    Top3,
    Top5,
}

impl Metric {
    pub const ALL: [Metric; 3] = [Metric::Best, Metric::Top3, Metric::Top5];

    /// Evaluations the number is a mean over (fewer means the run is marked).
    pub fn k(self) -> usize {
        match self {
            Metric::Best => 1,
            Metric::Top3 => 3,
            Metric::Top5 => 5,
        }
    }

    pub fn title(self) -> &'static str {
        match self {
            Metric::Best => "best evaluation",
            Metric::Top3 => "mean of the best 3 evaluations",
            Metric::Top5 => "mean of the best 5 evaluations",
        }
    }

    pub fn of(self, s: &Scores) -> f64 {
        match self {
            Metric::Best => s.best,
            Metric::Top3 => s.top3,
            Metric::Top5 => s.top5,
        }
    }
}

impl Scores {
    /// `None` for a run with no evaluation.
    pub fn of(rates: &[f64]) -> Option<Scores> {
        if rates.is_empty() {
            return None;
        }
        let mut sorted = rates.to_vec();
        sorted.sort_by(|a, b| b.total_cmp(a));
        Some(Scores {
            best: sorted[0],
            top3: top_mean(&sorted, 3),
            top5: top_mean(&sorted, 5),
            evaluations: rates.len(),
        })
    }

    /// Whether `metric` had fewer evaluations than it averages over.
    pub fn short_of(&self, metric: Metric) -> bool {
        self.evaluations < metric.k()
    }
}

/// Mean of the first `k` of a descending list, or of all when there are fewer.
fn top_mean(desc: &[f64], k: usize) -> f64 {
    let top = &desc[..k.min(desc.len())];
    top.iter().sum::<f64>() / top.len() as f64
}

/// Mean and sample standard deviation (n − 1; `None` below two values).
pub fn mean_std(xs: &[f64]) -> Option<(f64, Option<f64>)> {
    if xs.is_empty() {
        return None;
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let std = (xs.len() > 1).then(|| (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    Some((mean, std))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_by_hand() {
        let s = Scores::of(&[0.2, 0.9, 0.4, 0.8, 0.6, 0.1]).unwrap();
        assert_eq!(s.best, 0.9);
        assert!((s.top3 - (0.9 + 0.8 + 0.6) / 3.0).abs() < 1e-12);
        assert!((s.top5 - (0.9 + 0.8 + 0.6 + 0.4 + 0.2) / 5.0).abs() < 1e-12);
        let short = Scores::of(&[0.5, 0.7]).unwrap();
        assert!((short.top5 - 0.6).abs() < 1e-12 && short.short_of(Metric::Top3) && !short.short_of(Metric::Best));
        assert!(Scores::of(&[]).is_none());
    }

    #[test]
    fn sample_std() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!((m, s), (2.0, Some(1.0)));
        assert_eq!(mean_std(&[4.0]), Some((4.0, None)));
    }
}

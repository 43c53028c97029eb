//! The figures of a task's runs: success rate against epoch, and training loss against step.

use super::lines::{Lines, Panel, Series};
use crate::run::{MetricRow, Run};
use plotters::chart::SeriesLabelPosition;
use std::collections::BTreeMap;

/// Long loss logs are averaged in buckets down to this many points: the curve's shape survives and the SVG
/// stays small.
const MAX_POINTS: usize = 1000;

/// Method name → colour index, shared by every figure so a method keeps its colour.
pub fn method_colors(methods: &[String]) -> BTreeMap<String, usize> {
    methods.iter().enumerate().map(|(i, m)| (m.clone(), i)).collect()
}

/// One line per method: the mean over seeds at each evaluated epoch; single seeds faint behind it.
pub fn success(task: &str, runs: &[&Run], colors: &BTreeMap<String, usize>) -> Lines {
    let mut series = Vec::new();
    for (method, &c) in colors {
        let mine: Vec<&&Run> = runs.iter().filter(|r| &r.summary.method == method && !r.evals.is_empty()).collect();
        if mine.is_empty() {
            continue;
        }
        let mut by_epoch: BTreeMap<i64, (f64, Vec<f64>)> = BTreeMap::new();
        for r in &mine {
            for e in &r.evals {
                // Epochs are integers in practice; the key only groups equal ones.
                by_epoch
                    .entry((e.epoch * 1000.0).round() as i64)
                    .or_insert((e.epoch, Vec::new()))
                    .1
                    .push(e.success_rate);
            }
            if mine.len() > 1 {
                let points = r.evals.iter().map(|e| (e.epoch, 100.0 * e.success_rate)).collect();
                series.push(Series { label: None, color: c, points, faint: true, markers: false });
            }
        }
        let points = by_epoch.values().map(|(x, v)| (*x, 100.0 * v.iter().sum::<f64>() / v.len() as f64)).collect();
        let label = if mine.len() > 1 { format!("{method} (mean of {} seeds)", mine.len()) } else { method.clone() };
        series.push(Series { label: Some(label), color: c, points, faint: false, markers: true });
    }
    Lines {
        panels: vec![Panel {
            title: format!("{task}: success rate"),
            x_label: "epoch".into(),
            y_label: "success (%)".into(),
            y_range: Some((0.0, 100.0)),
            log_if_ratio: None,
            legend_at: SeriesLabelPosition::LowerRight,
            series,
        }],
    }
}

/// Pretraining and policy loss panels (those with data), one line per run, coloured by method.
pub fn losses(task: &str, runs: &[&Run], colors: &BTreeMap<String, usize>) -> Option<Lines> {
    let stages: [(&str, MetricsOf); 2] = [("pretraining", |r| r.pretrain.as_ref()), ("policy", |r| r.policy.as_ref())];
    let mut panels = Vec::new();
    for (stage, rows_of) in stages {
        let mut series = Vec::new();
        let mut labelled = BTreeMap::new();
        for r in runs {
            let Some(rows) = rows_of(r) else { continue };
            let points: Vec<(f64, f64)> =
                rows.iter().filter_map(|row| row.values.get("loss").map(|&l| (row.step, l))).collect();
            if points.is_empty() {
                continue;
            }
            let method = &r.summary.method;
            // One legend entry per method; its seeds share the colour.
            let label = labelled.insert(method.clone(), ()).is_none().then(|| method.clone());
            let color = colors.get(method).copied().unwrap_or(0);
            series.push(Series {
                label,
                color,
                points: bucket_mean(&points, MAX_POINTS),
                faint: false,
                markers: false,
            });
        }
        if !series.is_empty() {
            panels.push(Panel {
                title: format!("{task}: {stage} loss"),
                x_label: "step".into(),
                y_label: "loss".into(),
                y_range: None,
                log_if_ratio: Some(20.0),
                legend_at: SeriesLabelPosition::UpperRight,
                series,
            });
        }
    }
    (!panels.is_empty()).then_some(Lines { panels })
}

type MetricsOf = fn(&Run) -> Option<&Vec<MetricRow>>;

/// At most `max` points: consecutive points averaged in equal buckets.
pub fn bucket_mean(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max {
        return points.to_vec();
    }
    let per = points.len().div_ceil(max);
    points
        .chunks(per)
        .map(|c| {
            let n = c.len() as f64;
            (c.iter().map(|p| p.0).sum::<f64>() / n, c.iter().map(|p| p.1).sum::<f64>() / n)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_keep_the_mean() {
        let pts: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 2.0 * i as f64)).collect();
        let b = bucket_mean(&pts, 5);
        assert_eq!(b, vec![(0.5, 1.0), (2.5, 5.0), (4.5, 9.0), (6.5, 13.0), (8.5, 17.0)]);
        assert_eq!(bucket_mean(&pts, 20).len(), 10);
    }
}

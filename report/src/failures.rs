//! How the failed episodes ended, from the per-episode outcomes `eval.jsonl` keeps for MetaWorld tasks
//! (`episode_success` and `goal_distance`: the distance the task's success thresholds at the start and at its
//! closest, and the gripper's closest approach to the object it must move). A failure either never reached the
//! object, reached it without bringing it closer to the goal, or brought it closer and missed. Where the lines
//! also keep the two ends of that approach (the gripper's position at it and the object's start), the section says
//! whether the gripper goes where the object is: the slope of the one on the other over the episodes.

use crate::error::{ReportError, Result};
use crate::jsonl::Line;
use crate::markdown::{pct, table};
use serde_json::Value;
use std::path::Path;

/// The gripper within this distance of the object's centre counts as having reached it (metres; metaworld's
/// grasp tests use 2-5 cm).
pub const REACHED: f64 = 0.05;
/// The object at least this much closer to the goal than at the start counts as moved toward it (metres).
pub const MOVED: f64 = 0.01;

/// One evaluation's episodes, in episode order.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcomes {
    pub success: Vec<bool>,
    pub start: Vec<f64>,
    pub closest: Vec<f64>,
    pub hand_closest: Vec<f64>,
    /// World x, y, z of the gripper at its closest approach and of the object after the reset (empty for lines
    /// written before 2026-12-24).
    pub hand_at_closest: Vec<[f64; 3]>,
    pub object_start: Vec<[f64; 3]>,
}

/// The outcomes on one eval.jsonl line; `None` for lines written without them (Adroit, runs before 2026-12-23).
pub fn parse(path: &Path, line: &Line) -> Result<Option<Outcomes>> {
    let Some(goal) = line.object.get("goal_distance") else { return Ok(None) };
    let bad = |msg: String| ReportError::BadLine { path: path.to_path_buf(), line: line.number, msg };
    let numbers = |key: &str| -> Result<Vec<f64>> {
        goal.get(key)
            .and_then(Value::as_array)
            .and_then(|v| v.iter().map(Value::as_f64).collect::<Option<Vec<f64>>>())
            .ok_or_else(|| bad(format!("`goal_distance.{key}` must be an array of numbers")))
    };
    // Optional: absent on the lines written before the evaluator gave them.
    let points = |key: &str| -> Result<Vec<[f64; 3]>> {
        let Some(v) = goal.get(key) else { return Ok(Vec::new()) };
        v.as_array()
            .and_then(|v| {
                v.iter()
                    .map(|p| {
                        let p = p.as_array().filter(|p| p.len() == 3)?;
                        Some([p[0].as_f64()?, p[1].as_f64()?, p[2].as_f64()?])
                    })
                    .collect::<Option<Vec<[f64; 3]>>>()
            })
            .ok_or_else(|| bad(format!("`goal_distance.{key}` must be an array of [x, y, z] points")))
    };
    let success = line
        .object
        .get("episode_success")
        .and_then(Value::as_array)
        .and_then(|v| v.iter().map(Value::as_bool).collect::<Option<Vec<bool>>>())
        .ok_or_else(|| bad("`goal_distance` needs `episode_success`, an array of booleans".into()))?;
    let o = Outcomes {
        start: numbers("start")?,
        closest: numbers("closest")?,
        hand_closest: numbers("hand_closest")?,
        hand_at_closest: points("hand_at_closest")?,
        object_start: points("object_start")?,
        success,
    };
    let n = o.success.len();
    if [o.start.len(), o.closest.len(), o.hand_closest.len()].iter().any(|&len| len != n) {
        return Err(bad(format!("`goal_distance` arrays and `episode_success` ({n} episodes) differ in length")));
    }
    if o.hand_at_closest.len() != o.object_start.len() || !(o.object_start.is_empty() || o.object_start.len() == n) {
        return Err(bad(format!(
            "`goal_distance.hand_at_closest` and `object_start` need one point each for every one of the {n} episodes"
        )));
    }
    Ok(Some(o))
}

/// Failures of a set of evaluations by how they ended.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Breakdown {
    pub episodes: usize,
    pub failed: usize,
    pub not_reached: usize,
    pub not_moved: usize,
    pub missed: usize,
    /// Medians over the failed episodes (metres).
    pub hand_median: f64,
    pub closest_median: f64,
    pub start_median: f64,
    /// Over every episode with positions, per world axis x and y: the least-squares slope of the gripper's
    /// position at its closest approach on the object's start (None for an axis the starts do not vary along).
    pub aim: Option<[Option<f64>; 2]>,
}

/// Starts spread less than this along an axis (metres, standard deviation) leave its slope undefined.
const MIN_SPREAD: f64 = 1e-3;

/// The slope of `y` on `x` by least squares (None when `x` hardly varies).
fn slope(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    (x.len() > 1 && (sxx / n).sqrt() >= MIN_SPREAD).then(|| sxy / sxx)
}

pub fn breakdown<'a>(evals: impl IntoIterator<Item = &'a Outcomes>) -> Option<Breakdown> {
    let mut b = Breakdown::default();
    let (mut hand, mut closest, mut start) = (Vec::new(), Vec::new(), Vec::new());
    let (mut gripper, mut object): (Vec<[f64; 3]>, Vec<[f64; 3]>) = (Vec::new(), Vec::new());
    for o in evals {
        b.episodes += o.success.len();
        gripper.extend(&o.hand_at_closest);
        object.extend(&o.object_start);
        for i in (0..o.success.len()).filter(|&i| !o.success[i]) {
            b.failed += 1;
            if o.hand_closest[i] > REACHED {
                b.not_reached += 1;
            } else if o.start[i] - o.closest[i] < MOVED {
                b.not_moved += 1;
            } else {
                b.missed += 1;
            }
            hand.push(o.hand_closest[i]);
            closest.push(o.closest[i]);
            start.push(o.start[i]);
        }
    }
    if b.episodes == 0 {
        return None;
    }
    b.hand_median = median(hand);
    b.closest_median = median(closest);
    b.start_median = median(start);
    if !object.is_empty() {
        let axis = |p: &[[f64; 3]], k: usize| p.iter().map(|q| q[k]).collect::<Vec<f64>>();
        b.aim = Some([0, 1].map(|k| slope(&axis(&object, k), &axis(&gripper, k))));
    }
    Some(b)
}

/// NaN for no values.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

fn share(part: usize, of: usize) -> String {
    if of == 0 {
        return "—".into();
    }
    pct(part as f64 / of as f64)
}

fn aim(a: Option<[Option<f64>; 2]>) -> String {
    let one = |s: Option<f64>| s.map_or("—".to_string(), |s| format!("{s:.2}"));
    a.map_or("—".to_string(), |[x, y]| format!("{} / {}", one(x), one(y)))
}

fn metres(x: f64) -> String {
    if x.is_nan() {
        "—".into()
    } else {
        format!("{x:.3}")
    }
}

/// The section, one row per labelled run over all of its evaluations' outcomes; empty when no run has any.
pub fn section(runs: &[(String, Vec<&Outcomes>)]) -> String {
    let mut rows = Vec::new();
    for (label, outcomes) in runs {
        let Some(b) = breakdown(outcomes.iter().copied()) else { continue };
        rows.push(vec![
            label.clone(),
            format!("{} of {}", b.failed, b.episodes),
            share(b.not_reached, b.failed),
            share(b.not_moved, b.failed),
            share(b.missed, b.failed),
            metres(b.hand_median),
            metres(b.closest_median),
            metres(b.start_median),
            aim(b.aim),
        ]);
    }
    if rows.is_empty() {
        return String::new();
    }
    let header: Vec<String> = [
        "Run",
        "Failed episodes",
        "Never reached the object (%)",
        "Reached, not moved to the goal (%)",
        "Moved, missed (%)",
        "Gripper's closest (m)",
        "Object's closest to the goal (m)",
        "Object's start (m)",
        "Gripper follows the object (slope x / y)",
    ]
    .map(String::from)
    .to_vec();
    format!(
        "## How the failed episodes ended\n\nOver every evaluation of the run. Reached: the gripper (between the \
         finger pads) within {REACHED} m of the object it must move; moved: the object at least {MOVED} m closer \
         to the goal than at the start, by the distance the task's success thresholds. Distances are medians over \
         the failed episodes. Gripper follows the object: over every episode, the slope of the gripper's position \
         at its closest approach on the object's start position (metaworld's obs[4:7]), along the world's x and y: \
         1 where the gripper goes to that point, 0 where it goes to the same place whatever the start (— for runs \
         without the positions, or an axis the starts do not vary along). A large object, such as handle-press's \
         lever, can be worked away from that point, so read it beside the split.\n\n{}\n",
        table(&header, &rows)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::jsonl;

    fn outcomes(text: &str) -> Result<Option<Outcomes>> {
        let p = Path::new("eval.jsonl");
        let lines = jsonl::parse(p, text)?;
        parse(p, &lines[0])
    }

    #[test]
    fn failures_are_split_by_how_far_they_got() {
        let o = Outcomes {
            //            ok    never reached  not moved  missed  not moved (moved 5 mm)
            success: vec![true, false, false, false, false],
            start: vec![0.5, 0.5, 0.4, 0.6, 0.3],
            closest: vec![0.0, 0.5, 0.4, 0.2, 0.295],
            hand_closest: vec![0.01, 0.2, 0.02, 0.03, 0.05],
            hand_at_closest: Vec::new(),
            object_start: Vec::new(),
        };
        let b = breakdown([&o, &o]).unwrap();
        assert_eq!(b.aim, None);
        assert_eq!((b.episodes, b.failed, b.not_reached, b.not_moved, b.missed), (10, 8, 2, 4, 2));
        // failed hands 0.2, 0.02, 0.03, 0.05 (twice each): median (0.03 + 0.05) / 2
        assert!((b.hand_median - 0.04).abs() < 1e-12);
        assert!((b.closest_median - (0.295 + 0.4) / 2.0).abs() < 1e-12);
        assert!((b.start_median - 0.45).abs() < 1e-12);
        assert_eq!(breakdown(std::iter::empty()), None);
    }

    #[test]
    fn the_gripper_following_the_object_is_the_slope_of_its_aim_on_the_start() {
        // Starts x = 0, 0.1, 0.2, 0.3 (y fixed at 0.6): a gripper at 0.5 x + 0.02 has slope 0.5 on x; y has no
        // spread, so no slope. Over two evaluations the pooled slope is the same.
        let starts: Vec<[f64; 3]> = [0.0, 0.1, 0.2, 0.3].iter().map(|&x| [x, 0.6, 0.02]).collect();
        let aims: Vec<[f64; 3]> = starts.iter().map(|p| [0.5 * p[0] + 0.02, 0.55, 0.05]).collect();
        let o = Outcomes {
            success: vec![false; 4],
            start: vec![0.5; 4],
            closest: vec![0.5; 4],
            hand_closest: vec![0.1; 4],
            hand_at_closest: aims,
            object_start: starts,
        };
        let [x, y] = breakdown([&o, &o]).unwrap().aim.unwrap();
        assert!((x.unwrap() - 0.5).abs() < 1e-12, "{x:?}");
        assert_eq!(y, None);
        // a gripper that goes where the object is: slope 1 on both axes
        let follows = Outcomes {
            hand_at_closest: vec![[0.0, 0.6, 0.0], [0.1, 0.7, 0.0], [0.2, 0.65, 0.0]],
            object_start: vec![[0.0, 0.6, 0.02], [0.1, 0.7, 0.02], [0.2, 0.65, 0.02]],
            ..Outcomes {
                success: vec![true; 3],
                start: vec![0.5; 3],
                closest: vec![0.0; 3],
                hand_closest: vec![0.0; 3],
                ..o.clone()
            }
        };
        let [x, y] = breakdown([&follows]).unwrap().aim.unwrap();
        assert!((x.unwrap() - 1.0).abs() < 1e-12 && (y.unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(aim(Some([x, None])), "1.00 / —");
    }

    #[test]
    fn outcomes_are_read_from_eval_lines_and_bad_ones_named() {
        let good = r#"{"epoch": 10, "success_rate": 0.5, "episode_success": [true, false],
            "goal_distance": {"start": [0.5, 0.4], "closest": [0.01, 0.3], "final": [0.02, 0.3], "hand_closest": [0.0, 0.1]}}"#
            .replace('\n', " ");
        let o = outcomes(&good).unwrap().unwrap();
        assert_eq!(o.success, vec![true, false]);
        assert_eq!((o.start[1], o.closest[1], o.hand_closest[1]), (0.4, 0.3, 0.1));
        assert!(o.object_start.is_empty() && o.hand_at_closest.is_empty());
        let with_points = good.replace(
            r#""hand_closest": [0.0, 0.1]"#,
            r#""hand_closest": [0.0, 0.1], "hand_at_closest": [[0, 0.6, 0.1], [0.1, 0.7, 0.1]], "object_start": [[0, 0.6, 0.02], [0.2, 0.7, 0.02]]"#,
        );
        let o = outcomes(&with_points).unwrap().unwrap();
        assert_eq!((o.hand_at_closest[1], o.object_start[1]), ([0.1, 0.7, 0.1], [0.2, 0.7, 0.02]));
        let e = outcomes(&with_points.replace("[0.2, 0.7, 0.02]", "[0.2, 0.7]")).err().unwrap().to_string();
        assert!(e.contains("goal_distance.object_start"), "{e}");
        let e = outcomes(&with_points.replace(", [0.1, 0.7, 0.1]]", "]")).err().unwrap().to_string();
        assert!(e.contains("one point each"), "{e}");
        assert_eq!(outcomes(r#"{"epoch": 10, "success_rate": 0.5}"#).unwrap(), None);
        let short = good.replace("[0.5, 0.4]", "[0.5]");
        let e = outcomes(&short).err().unwrap().to_string();
        assert!(e.contains("eval.jsonl:1") && e.contains("differ in length"), "{e}");
        let e = outcomes(&good.replace(r#""episode_success": [true, false],"#, "")).err().unwrap().to_string();
        assert!(e.contains("episode_success"), "{e}");
        let e = outcomes(&good.replace("[0.0, 0.1]", r#"["a", 0.1]"#)).err().unwrap().to_string();
        assert!(e.contains("goal_distance.hand_closest"), "{e}");
    }
}

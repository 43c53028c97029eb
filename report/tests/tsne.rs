//! t-SNE keeps two well-separated Gaussian clusters apart.

mod common;

use afro_report::tsne::{embed, nn_accuracy, TsneOptions};
use common::Normal;

#[test]
fn two_gaussian_clusters_stay_separated() {
    let (per, d) = (60, 10);
    let mut g = Normal::new(7);
    let mut x = Vec::new();
    let mut labels = Vec::new();
    for (class, centre) in [(0, -4.0), (1, 4.0)] {
        for _ in 0..per {
            x.extend((0..d).map(|_| (centre + g.sample()) as f32));
            labels.push(class);
        }
    }
    let opts = TsneOptions { perplexity: 15.0, epochs: 300, ..Default::default() };
    let y = embed(&x, d, &opts).unwrap();
    assert_eq!(y.len(), 2 * per);
    assert!(y.iter().all(|p| p[0].is_finite() && p[1].is_finite()));
    let acc = nn_accuracy(&y, &labels);
    assert!(acc > 0.95, "1-NN accuracy {acc}");
    // Same seed, same map (one thread by default); a short run is enough to see it.
    let short = TsneOptions { epochs: 20, ..opts };
    assert_eq!(embed(&x, d, &short).unwrap(), embed(&x, d, &short).unwrap());
    // Too few points give no map.
    assert!(embed(&x[..5 * d], d, &opts).is_none());
}

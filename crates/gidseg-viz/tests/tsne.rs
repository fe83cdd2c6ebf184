//! t-SNE on seeded data: the same seed gives the same embedding, another seed another; separated
//! clusters stay separated; the per-class subsample; the scatter plot and its legend.

use gidseg_io::LabelSchema;
use gidseg_io::schema::IGNORE;
use gidseg_viz::tsne::{TsneParams, embed, scatter, subsample_per_class};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `per` points each of three Gaussian blobs in 12 dimensions, centres 10 apart, sigma 1.
fn blobs(per: usize) -> (Vec<f32>, Vec<u16>) {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut data, mut labels) = (Vec::new(), Vec::new());
    for i in 0..3 * per {
        let class = (i % 3) as u16;
        for d in 0..12 {
            let centre = if d == class as usize { 10.0 } else { 0.0 };
            data.push(centre + rng.random_range(-1.7f32..1.7));
        }
        labels.push(class);
    }
    (data, labels)
}

fn params(seed: u64) -> TsneParams {
    TsneParams { perplexity: 15.0, iterations: 500, theta: 0.5, seed }
}

#[test]
fn the_same_seed_gives_the_same_embedding() {
    let (data, _) = blobs(40);
    let a = embed(&data, 12, &params(3)).unwrap();
    let b = embed(&data, 12, &params(3)).unwrap();
    assert_eq!(a.len(), 120);
    assert_eq!(a, b, "same seed, same embedding (bit for bit)");
    let c = embed(&data, 12, &params(4)).unwrap();
    assert_ne!(a, c);
}

#[test]
fn separated_clusters_stay_separated() {
    let (data, labels) = blobs(40);
    let y = embed(&data, 12, &params(0)).unwrap();
    // Each point's nearest neighbour in the embedding is of its own blob.
    let same = (0..y.len())
        .filter(|&i| {
            let d = |j: usize| (y[i][0] - y[j][0]).powi(2) + (y[i][1] - y[j][1]).powi(2);
            let nn = (0..y.len()).filter(|&j| j != i).min_by(|&a, &b| d(a).total_cmp(&d(b))).unwrap();
            labels[nn] == labels[i]
        })
        .count();
    assert!(same >= 118, "{same} of 120 points have a neighbour of their own blob");
    // The blobs' centres lie farther apart than the blobs are wide.
    let centre = |c: u16| {
        let pts: Vec<&[f32; 2]> = y.iter().zip(&labels).filter(|(_, l)| **l == c).map(|(p, _)| p).collect();
        let n = pts.len() as f32;
        [pts.iter().map(|p| p[0]).sum::<f32>() / n, pts.iter().map(|p| p[1]).sum::<f32>() / n]
    };
    let spread = |c: u16| {
        let m = centre(c);
        let pts: Vec<f32> = y
            .iter()
            .zip(&labels)
            .filter(|(_, l)| **l == c)
            .map(|(p, _)| ((p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2)).sqrt())
            .collect();
        pts.iter().sum::<f32>() / pts.len() as f32
    };
    let (c0, c1) = (centre(0), centre(1));
    let gap = ((c0[0] - c1[0]).powi(2) + (c0[1] - c1[1]).powi(2)).sqrt();
    assert!(gap > 2.0 * (spread(0) + spread(1)), "gap {gap}, spreads {} {}", spread(0), spread(1));
}

#[test]
fn bad_inputs_are_errors() {
    assert!(embed(&[1.0; 10], 3, &params(0)).unwrap_err().to_string().contains("rows of 3"));
    assert!(embed(&[1.0; 12], 2, &params(0)).unwrap_err().to_string().contains("at least 8"));
    let mut data = blobs(4).0;
    data[5] = f32::NAN;
    assert!(embed(&data, 12, &params(0)).unwrap_err().to_string().contains("not finite"));
    // A perplexity too large for the samples is lowered, not a panic.
    let data = blobs(4).0;
    assert_eq!(embed(&data, 12, &TsneParams { perplexity: 50.0, ..params(0) }).unwrap().len(), 12);
}

#[test]
fn the_subsample_takes_up_to_n_of_each_class_by_seed() {
    let mut classes = vec![0u16; 500];
    classes.extend(vec![1u16; 20]);
    classes.extend(vec![IGNORE; 50]);
    classes.extend(vec![3u16; 400]);
    let s = subsample_per_class(&classes, 100, 9);
    let count = |c: u16| s.iter().filter(|&&i| classes[i] == c).count();
    assert_eq!((count(0), count(1), count(3), count(IGNORE)), (100, 20, 100, 0));
    assert!(s.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(s, subsample_per_class(&classes, 100, 9));
    assert_ne!(s, subsample_per_class(&classes, 100, 10));
}

#[test]
fn the_scatter_plot_colours_points_by_class_with_a_legend_of_the_classes_present() {
    let schema = LabelSchema::load("semantic-kitti-6").unwrap();
    // Three far-apart points of ground, vehicle and object (no structure, nature, human).
    let points = [[0.0f32, 0.0], [10.0, 0.0], [5.0, 10.0]];
    let classes = [0u16, 2, 5];
    let s = scatter(&points, &classes, &schema, "t-SNE", 0).unwrap();
    assert_eq!(s.classes, vec![0, 2, 5]);
    let labels: Vec<&str> = s.legend.iter().map(|e| e.label.as_str()).collect();
    assert_eq!(labels, vec!["ground (1)", "vehicle (1)", "object (1)"]);
    for (i, &(x, y)) in s.centres.iter().enumerate() {
        assert_eq!(s.canvas.pixel(x, y), Some(schema.classes()[classes[i] as usize].rgb));
    }
    // Square scaling: the 10 m spans of x and y take the same pixels; x grows right, y up.
    let (a, b, c) = (s.centres[0], s.centres[1], s.centres[2]);
    assert_eq!(b.1, a.1);
    assert!(b.0 > a.0 && c.1 < a.1);
    assert_eq!(b.0 - a.0, a.1 - c.1);
    assert!(s.canvas.width() > s.plot.2 && s.canvas.height() > s.plot.2);
    assert!(scatter(&points, &[0, 2], &schema, "", 0).is_err());
    assert!(scatter(&points, &[0, 2, 6], &schema, "", 0).unwrap_err().to_string().contains("class 6"));
}

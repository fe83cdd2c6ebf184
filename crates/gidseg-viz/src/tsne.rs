//! t-SNE of feature vectors (Barnes-Hut, the `bhtsne` crate) on a seeded per-class subsample, and its
//! scatter plot coloured by class, as the paper's Fig. 7.
//!
//! Deterministic for a seed: the subsample and the initial embedding are drawn from the seed, the
//! nearest neighbours are computed here exactly (ties to the lower index) instead of by bhtsne's
//! randomised vantage-point tree, and the fit runs on a one-thread pool so that its sums always add
//! up in the same order.

use crate::canvas::{Align, Canvas, INK, WHITE};
use crate::error::{Error, Result};
use crate::legend::{self, LegendEntry};
use gidseg_io::LabelSchema;
use gidseg_io::schema::IGNORE;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// t-SNE settings (van der Maaten's defaults but the seed).
#[derive(Debug, Clone, PartialEq)]
pub struct TsneParams {
    /// Effective number of neighbours; lowered to (n - 1) / 3 for small inputs.
    pub perplexity: f32,
    /// Gradient-descent iterations.
    pub iterations: usize,
    /// Barnes-Hut accuracy (0: exact forces; larger: faster, coarser).
    pub theta: f32,
    pub seed: u64,
}

impl Default for TsneParams {
    fn default() -> Self {
        TsneParams { perplexity: 30.0, iterations: 1000, theta: 0.5, seed: 0 }
    }
}

/// Up to `per_class` indices of each class of `classes` (ignored entries never), drawn from `seed`;
/// ascending.
pub fn subsample_per_class(classes: &[u16], per_class: usize, seed: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut by_class: std::collections::BTreeMap<u16, Vec<usize>> = Default::default();
    for (i, &c) in classes.iter().enumerate() {
        if c != IGNORE {
            by_class.entry(c).or_default().push(i);
        }
    }
    let mut out = Vec::new();
    for (_, mut idx) in by_class {
        if idx.len() > per_class {
            idx.shuffle(&mut rng);
            idx.truncate(per_class);
        }
        out.extend(idx);
    }
    out.sort_unstable();
    out
}

/// The `k` nearest other rows of every row of `data` (`n` rows of `dim`), by Euclidean distance,
/// ascending, ties to the lower index.
fn neighbours(data: &[f32], dim: usize, k: usize) -> Vec<Vec<bhtsne::Neighbor<f32>>> {
    let n = data.len() / dim;
    let row = |i: usize| &data[i * dim..(i + 1) * dim];
    (0..n)
        .map(|i| {
            let mut d: Vec<(f32, usize)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (row(i).iter().zip(row(j)).map(|(a, b)| (a - b) * (a - b)).sum::<f32>(), j))
                .collect();
            let cmp = |a: &(f32, usize), b: &(f32, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
            if d.len() > k {
                d.select_nth_unstable_by(k - 1, cmp);
                d.truncate(k);
            }
            d.sort_unstable_by(cmp);
            d.into_iter().map(|(d2, j)| bhtsne::Neighbor { index: j, distance: d2.sqrt() }).collect()
        })
        .collect()
}

/// A 2-D t-SNE embedding of the `n` rows of `features` (`n * dim` values, row-major).
pub fn embed(features: &[f32], dim: usize, params: &TsneParams) -> Result<Vec<[f32; 2]>> {
    if dim == 0 || !features.len().is_multiple_of(dim) {
        return Err(Error::Invalid(format!("{} feature values are not rows of {dim}", features.len())));
    }
    let n = features.len() / dim;
    if n < 8 {
        return Err(Error::Invalid(format!("t-SNE needs at least 8 samples, not {n}")));
    }
    if let Some(i) = features.iter().position(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!("feature {} of sample {} is not finite", i % dim, i / dim)));
    }
    let positive = |v: f32| v.is_finite() && v > 0.0;
    if !positive(params.perplexity) || !positive(params.theta) || params.iterations == 0 {
        return Err(Error::Invalid("t-SNE needs a positive perplexity, theta and number of iterations".into()));
    }
    let perplexity = params.perplexity.min((n - 1) as f32 / 3.0).max(1.0);
    let k = ((3.0 * perplexity) as usize).clamp(1, n - 1);
    let nbrs = neighbours(features, dim, k);
    // van der Maaten's initialisation: N(0, 1e-4^2), here from the seed.
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let init: Vec<f32> = (0..2 * n)
        .map(|_| {
            let u1: f64 = rng.random_range(f64::EPSILON..1.0);
            let u2: f64 = rng.random();
            (1e-4 * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect();
    let samples: Vec<&[f32]> = features.chunks(dim).collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start the t-SNE worker: {e}")))?;
    let y = pool.install(|| {
        let mut tsne: bhtsne::tSNE<f32, &[f32]> = bhtsne::tSNE::new(&samples);
        tsne.embedding_dim(2)
            .perplexity(perplexity)
            .epochs(params.iterations)
            .stop_lying_epoch(params.iterations.min(250))
            .momentum_switch_epoch(params.iterations.min(250))
            .initial_embedding(init)
            .barnes_hut_with_neighbors(params.theta, &nbrs);
        tsne.embedding()
    });
    if y.len() != 2 * n || y.iter().any(|v| !v.is_finite()) {
        return Err(Error::Invalid("t-SNE diverged (a non-finite coordinate)".into()));
    }
    Ok(y.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
}

/// A drawn scatter plot.
#[derive(Debug, Clone)]
pub struct Scatter {
    pub canvas: Canvas,
    /// The classes drawn, in the schema's order: exactly those the legend names.
    pub classes: Vec<u16>,
    pub legend: Vec<LegendEntry>,
    /// The plot square: x, y, side.
    pub plot: (u32, u32, u32),
    /// Where each point's centre was drawn.
    pub centres: Vec<(u32, u32)>,
}

const SIDE: u32 = 760;
const RADIUS: i64 = 3;

/// Draws `points` as dots coloured by `classes[i]` (a class of `schema`), a legend with each class's
/// count, under `title`. Dots are drawn in a seeded shuffled order so that no class hides another
/// everywhere.
pub fn scatter(points: &[[f32; 2]], classes: &[u16], schema: &LabelSchema, title: &str, seed: u64) -> Result<Scatter> {
    if points.len() != classes.len() || points.is_empty() {
        return Err(Error::Invalid(format!("{} points for {} classes", points.len(), classes.len())));
    }
    if let Some(&bad) = classes.iter().find(|&&c| c as usize >= schema.num_classes()) {
        return Err(Error::Invalid(format!(
            "class {bad} is not one of schema {}'s {}",
            schema.name,
            schema.num_classes()
        )));
    }
    let mut count = vec![0usize; schema.num_classes()];
    for &c in classes {
        count[c as usize] += 1;
    }
    let present: Vec<u16> = (0..schema.num_classes() as u16).filter(|&c| count[c as usize] > 0).collect();
    let items: Vec<(String, [u8; 3])> = present
        .iter()
        .map(|&c| {
            let class = &schema.classes()[c as usize];
            (format!("{} ({})", class.name, count[c as usize]), class.rgb)
        })
        .collect();
    let legend_title = "classes (points)";
    let legend_w = legend::width(legend_title, &items, 180)?;
    let (title_w, _) = Canvas::text_size(20.0, title)?;
    let margin = 16;
    let top = margin + 40;
    let width = (margin + SIDE + 20 + legend_w + margin).max(margin + title_w + margin);
    let height = top + SIDE.max(legend::height(legend_title, items.len())) + margin;
    let mut canvas = Canvas::new(width, height, WHITE);
    canvas.text(margin as i32, margin as i32, 20.0, INK, Align::Left, false, title)?;
    let (px, py) = (margin, top);
    canvas.stroke_rect(px as i64, py as i64, SIDE, SIDE, INK);

    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in points {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-6);
    let inner = (SIDE - 2 * 12) as f32;
    let centres: Vec<(u32, u32)> = points
        .iter()
        .map(|p| {
            // Square scale, centred: t-SNE's axes have no units but the same one.
            let x = (p[0] - (lo[0] + hi[0]) / 2.0) / span * inner + SIDE as f32 / 2.0;
            let y = ((lo[1] + hi[1]) / 2.0 - p[1]) / span * inner + SIDE as f32 / 2.0;
            (px + x.round().clamp(0.0, (SIDE - 1) as f32) as u32, py + y.round().clamp(0.0, (SIDE - 1) as f32) as u32)
        })
        .collect();
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    for i in order {
        let (cx, cy) = (centres[i].0 as i64, centres[i].1 as i64);
        let rgb = schema.classes()[classes[i] as usize].rgb;
        for dy in -RADIUS..=RADIUS {
            for dx in -RADIUS..=RADIUS {
                if dx * dx + dy * dy <= RADIUS * RADIUS + 1 {
                    canvas.put(cx + dx, cy + dy, rgb);
                }
            }
        }
    }
    let legend = legend::draw(&mut canvas, px + SIDE + 20, top, legend_title, &items)?;
    Ok(Scatter { canvas, classes: present, legend, plot: (px, py, SIDE), centres })
}

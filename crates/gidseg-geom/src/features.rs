//! Optional input features: the point attributes a file may carry (colour, near infrared, returns),
//! averaged into its voxels and normalised to [0, 1] for the network beside xyz and intensity.

use gidseg_io::PointCloud;
use serde::{Deserialize, Serialize};

/// One optional input feature (`model.features`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Feature {
    /// Mean colour of the voxel's points, R, G, B / 255 (LAS formats 2, 3, 5, 7, 8, 10; PLY; Semantic3D).
    Rgb,
    /// Mean near infrared / 255 (LAS formats 8 and 10; 16-bit values scaled to 8 bits on read).
    Nir,
    /// Two channels of the voxel's returns (LAS): the mean of return number / number of returns
    /// (1 for a pulse's last return), and the share of points from pulses with several returns
    /// (high in vegetation, low on roofs and ground).
    Returns,
}

impl Feature {
    pub const ALL: [Feature; 3] = [Feature::Rgb, Feature::Nir, Feature::Returns];

    pub fn name(self) -> &'static str {
        match self {
            Feature::Rgb => "rgb",
            Feature::Nir => "nir",
            Feature::Returns => "returns",
        }
    }

    /// The name of its tensor in a cache entry.
    pub fn cache_tensor(self) -> &'static str {
        match self {
            Feature::Rgb => "feature_rgb",
            Feature::Nir => "feature_nir",
            Feature::Returns => "feature_returns",
        }
    }

    /// Channels the feature adds to each voxel point.
    pub fn width(self) -> usize {
        match self {
            Feature::Rgb => 3,
            Feature::Nir => 1,
            Feature::Returns => 2,
        }
    }

    /// What a file must carry for it, for errors.
    pub fn carried_as(self) -> &'static str {
        match self {
            Feature::Rgb => "colour (red, green, blue)",
            Feature::Nir => "near infrared (LAS point format 8 or 10)",
            Feature::Returns => "return numbers (LAS)",
        }
    }
}

/// Channels of a list of features.
pub fn width(features: &[Feature]) -> usize {
    features.iter().map(|f| f.width()).sum()
}

/// Per-voxel feature means, each `[voxels * width]`; None where the source lacks the attribute.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VoxelFeatures {
    pub rgb: Option<Vec<f32>>,
    pub nir: Option<Vec<f32>>,
    pub returns: Option<Vec<f32>>,
}

/// Means of `width`-wide point values into `voxels` voxels: `value(i, out)` writes point i's
/// channels; `keep[j]` is the cloud index of the j-th kept point, `point_voxel[j]` its voxel.
fn voxel_means(
    keep: &[u32],
    point_voxel: &[u32],
    voxels: usize,
    width: usize,
    value: impl Fn(usize, &mut [f32]),
) -> Vec<f32> {
    let mut sum = vec![0f64; voxels * width];
    let mut count = vec![0u32; voxels];
    let mut row = vec![0f32; width];
    for (&i, &v) in keep.iter().zip(point_voxel) {
        let v = v as usize;
        if v >= voxels {
            continue;
        }
        value(i as usize, &mut row);
        for (s, &x) in sum[v * width..(v + 1) * width].iter_mut().zip(&row) {
            *s += f64::from(x);
        }
        count[v] += 1;
    }
    sum.iter().enumerate().map(|(k, &s)| (s / f64::from(count[k / width].max(1))) as f32).collect()
}

impl VoxelFeatures {
    /// The features the cloud carries, averaged over each voxel's points: `keep` are the cloud
    /// indices of the points voxelised, `point_voxel` their voxels (of `voxels`).
    pub fn average(cloud: &PointCloud, keep: &[u32], point_voxel: &[u32], voxels: usize) -> Self {
        let rgb = cloud.rgb.as_ref().map(|c| {
            voxel_means(keep, point_voxel, voxels, 3, |i, out| {
                for (o, &v) in out.iter_mut().zip(&c[i]) {
                    *o = f32::from(v) / 255.0;
                }
            })
        });
        let nir = cloud
            .nir
            .as_ref()
            .map(|c| voxel_means(keep, point_voxel, voxels, 1, |i, out| out[0] = f32::from(c[i]) / 255.0));
        let returns = cloud.returns.as_ref().map(|r| {
            voxel_means(keep, point_voxel, voxels, 2, |i, out| {
                let [number, of] = r[i];
                let of = of.max(1);
                out[0] = f32::from(number.clamp(1, of)) / f32::from(of);
                out[1] = if of > 1 { 1.0 } else { 0.0 };
            })
        });
        VoxelFeatures { rgb, nir, returns }
    }

    pub fn get(&self, f: Feature) -> Option<&[f32]> {
        match f {
            Feature::Rgb => self.rgb.as_deref(),
            Feature::Nir => self.nir.as_deref(),
            Feature::Returns => self.returns.as_deref(),
        }
    }

    pub fn set(&mut self, f: Feature, values: Option<Vec<f32>>) {
        match f {
            Feature::Rgb => self.rgb = values,
            Feature::Nir => self.nir = values,
            Feature::Returns => self.returns = values,
        }
    }

    /// The features present.
    pub fn present(&self) -> Vec<Feature> {
        Feature::ALL.into_iter().filter(|&f| self.get(f).is_some()).collect()
    }

    /// The first of `wanted` that is absent.
    pub fn missing(&self, wanted: &[Feature]) -> Option<Feature> {
        wanted.iter().copied().find(|&f| self.get(f).is_none())
    }

    /// Appends voxel `v`'s channels of `wanted` (in that order) to `out`; an absent feature adds
    /// zeros (callers check [`VoxelFeatures::missing`] first and refuse such data).
    pub fn push_row(&self, wanted: &[Feature], v: usize, out: &mut Vec<f32>) {
        for &f in wanted {
            let w = f.width();
            match self.get(f) {
                Some(values) => out.extend_from_slice(&values[v * w..(v + 1) * w]),
                None => out.extend(std::iter::repeat_n(0.0, w)),
            }
        }
    }

    /// Whether every present feature has one row per voxel of `voxels`; the error names the first
    /// that has not.
    pub fn check_len(&self, voxels: usize) -> Result<(), String> {
        for f in self.present() {
            let got = self.get(f).map_or(0, |v| v.len());
            if got != voxels * f.width() {
                return Err(format!(
                    "feature {} has {got} values for {voxels} voxels of width {}",
                    f.name(),
                    f.width()
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_means_of_colour_nir_and_returns() {
        let cloud = PointCloud {
            xyz: vec![[0.0; 3]; 4],
            intensity: vec![0.0; 4],
            rgb: Some(vec![[255, 0, 0], [0, 0, 255], [0, 255, 0], [51, 51, 51]]),
            nir: Some(vec![255, 0, 100, 200]),
            // Pulse of two returns (first, last), a single return, the 2nd of 3.
            returns: Some(vec![[1, 2], [2, 2], [1, 1], [2, 3]]),
            ..Default::default()
        };
        // Points 0 and 1 in voxel 0, point 2 in voxel 1, point 3 was cropped away (not kept).
        let f = VoxelFeatures::average(&cloud, &[0, 1, 2], &[0, 0, 1], 2);
        assert_eq!(f.rgb.as_deref(), Some(&[0.5, 0.0, 0.5, 0.0, 1.0, 0.0][..]));
        assert_eq!(f.nir.as_deref(), Some(&[0.5, 100.0 / 255.0][..]));
        assert_eq!(f.returns.as_deref(), Some(&[0.75, 1.0, 1.0, 0.0][..]));
        assert_eq!(f.present(), Feature::ALL.to_vec());
        let mut row = Vec::new();
        f.push_row(&[Feature::Nir, Feature::Rgb], 1, &mut row);
        assert_eq!(row, vec![100.0 / 255.0, 0.0, 1.0, 0.0]);
        assert_eq!(width(&[Feature::Nir, Feature::Rgb, Feature::Returns]), 6);
        assert!(f.check_len(2).is_ok() && f.check_len(3).is_err());

        let plain = PointCloud { xyz: vec![[0.0; 3]], intensity: vec![0.0], ..Default::default() };
        let none = VoxelFeatures::average(&plain, &[0], &[0], 1);
        assert_eq!(none.missing(&[Feature::Rgb]), Some(Feature::Rgb));
        assert!(none.present().is_empty());
    }
}

//! Read and write rates of the text and PLY formats on a synthetic 2-million-point cloud, and of the
//! LAS/LAZ fixtures (reading, and writing a prediction as a copy or anew).
//!
//! Ignored by default (they take a few seconds and only print): run them with
//! `cargo test -p gidseg-io --release --test timing -- --ignored --nocapture`.

mod common;
use gidseg_io::{LabelSchema, PointCloud, read_cloud, write_cloud, write_prediction, write_prediction_like};
use std::time::Instant;

fn synthetic(n: usize) -> PointCloud {
    // Semantic3D-like values: millimetre coordinates within a few hundred metres.
    let mut s = 0x2545_f491_4f6c_dd1du64;
    let mut next = move |m: u64| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s % m
    };
    let mut cloud = PointCloud::with_capacity(n);
    let mut rgb = Vec::with_capacity(n);
    for _ in 0..n {
        let c = [next(400_000), next(400_000), next(40_000)].map(|v| v as f32 / 1000.0 - 100.0);
        cloud.xyz.push(c);
        cloud.intensity.push(next(4096) as f32 / 4095.0);
        rgb.push([next(256) as u8, next(256) as u8, next(256) as u8]);
    }
    cloud.rgb = Some(rgb);
    cloud.labels = Some((0..n).map(|i| (i % 9) as u32).collect());
    cloud
}

/// CPU time of this thread in seconds (Linux `schedstat`), which other jobs on a shared machine disturb
/// far less than wall time; `None` elsewhere.
fn thread_cpu() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(text.split_whitespace().next()?.parse::<f64>().ok()? / 1e9)
}

fn rate(name: &str, n: usize, f: impl FnOnce()) {
    let (t, c) = (Instant::now(), thread_cpu());
    f();
    let wall = t.elapsed().as_secs_f64();
    let cpu = c.zip(thread_cpu()).map_or(wall, |(a, b)| b - a);
    eprintln!("{name}: wall {wall:.2} s, cpu {cpu:.2} s, {:.2} M points/s of cpu", n as f64 / cpu / 1e6);
}

#[test]
#[ignore = "timing only: run with --ignored --nocapture"]
fn format_rates() {
    let n = 2_000_000;
    let cloud = synthetic(n);
    let dir = tempfile::tempdir().unwrap();
    for name in ["c.txt", "c.ply", "c.las", "c.laz"] {
        let p = dir.path().join(name);
        rate(&format!("write {name}"), n, || write_cloud(&p, &cloud).unwrap());
        let mb = std::fs::metadata(&p).unwrap().len() as f64 / 1e6;
        rate(&format!("read  {name} ({mb:.0} MB)"), n, || assert_eq!(read_cloud(&p).unwrap().len(), n));
    }
}

#[test]
#[ignore = "timing only: run with --ignored --nocapture"]
fn semantic3d_parse_rate() {
    // Lines as the Semantic3D files have them: 3 decimals, integer intensity and colour.
    let n = 2_000_000;
    let cloud = synthetic(n);
    let mut text = String::with_capacity(n * 40);
    for (p, c) in cloud.xyz.iter().zip(cloud.rgb.as_ref().unwrap()) {
        let i = (p[0] * 7.0) as i32 % 2048;
        text += &format!("{:.3} {:.3} {:.3} {i} {} {} {}\n", p[0], p[1], p[2], c[0], c[1], c[2]);
    }
    let path = std::path::Path::new("memory.txt");
    for _ in 0..3 {
        rate("decode_txt, Semantic3D-style lines from memory", n, || {
            gidseg_io::semantic3d::decode_txt(path, text.as_bytes(), n).unwrap();
        });
        // The baseline the hand parser is measured against: `str` lines, `split_ascii_whitespace`, `parse`.
        rate("baseline: str lines + str::parse", n, || {
            let mut sum = 0f32;
            for line in text.lines() {
                let v: Vec<f32> = line.split_ascii_whitespace().map(|t| t.parse().unwrap()).collect();
                sum += v[0] + v[6];
            }
            assert!(sum.is_finite());
        });
    }
}

#[test]
#[ignore = "timing only: run with --ignored --nocapture"]
fn laz_fixture_read_rate() {
    let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"))
        .join("las/las_with_several_extra_byte_bloc.laz");
    if !path.exists() {
        eprintln!("skipped: {} is missing", path.display());
        return;
    }
    let n = 697_721;
    for _ in 0..3 {
        rate("las::Reader::read_all alone (decompression)", n, || {
            assert_eq!(las::Reader::from_path(&path).unwrap().read_all().unwrap().len(), n);
        });
        rate("gidseg_io::read_cloud (decompression + conversion)", n, || {
            assert_eq!(read_cloud(&path).unwrap().len(), n);
        });
    }
}

#[test]
#[ignore = "timing only: run with --ignored --nocapture"]
fn prediction_write_rates() {
    let Some(data) = common::data_dir() else { return };
    let schema = LabelSchema::load("asprs").unwrap();
    let dir = tempfile::tempdir().unwrap();
    for name in [
        "las/ign/test_data_77050_627755_LA93_IGN69.laz",
        "las/las_with_several_extra_byte_bloc.laz",
        "las/sample_c.las",
    ] {
        let path = data.join(name);
        let cloud = read_cloud(&path).unwrap();
        let labels: Vec<u32> = cloud.labels.clone().unwrap().iter().map(|&l| l % 32).collect();
        let out = dir.path().join(path.file_name().unwrap());
        for _ in 0..3 {
            rate(&format!("{name}: write_prediction_like (a copy)"), cloud.len(), || {
                write_prediction_like(&path, &out, &labels).unwrap()
            });
            rate(&format!("{name}: write_prediction (anew)"), cloud.len(), || {
                write_prediction(&out, &cloud, &labels, &schema).unwrap()
            });
        }
    }
}

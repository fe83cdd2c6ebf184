//! Predictions written as copies of their source (`write_prediction_like`) on the real LAS/LAZ fixtures:
//! every byte of header, VLRs and EVLRs and every decoded point record as in the source but the
//! classification, which holds the labels; LAZ stays LAZ with the source's chunking.
//!
//! The checks decode the files on their own (raw bytes and the laz codec) and again through
//! `las::Reader`, as a laspy user would compare them.

mod common;
use common::data_dir;
use gidseg_io::{read_cloud, write_prediction_like};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes(b[at..at + 2].try_into().unwrap())
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}
fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

/// A LAS/LAZ file taken apart from its bytes: what precedes the points, the decoded point records, the
/// EVLRs, and the header fields that locate them.
struct Parts {
    head: Vec<u8>,
    records: Vec<u8>,
    record_len: usize,
    evlrs: Vec<u8>,
    compressed: bool,
    /// Byte offset of the classification in a record, and whether it is the legacy 5-bit one.
    class_at: usize,
    legacy: bool,
    /// Point counts of the LAZ chunks (fixed-size chunks: the VLR's chunk size each).
    chunks: Vec<u64>,
}

fn parts(path: &Path) -> Parts {
    let bytes = std::fs::read(path).unwrap();
    let start = u32_at(&bytes, 96) as usize;
    let format = bytes[104];
    let record_len = u16_at(&bytes, 105) as usize;
    let (major, minor) = (bytes[24], bytes[25]);
    assert_eq!(major, 1);
    let (mut n, mut evlr_at) = (u64::from(u32_at(&bytes, 107)), 0usize);
    if minor >= 4 {
        n = u64_at(&bytes, 247);
        if u32_at(&bytes, 243) > 0 {
            evlr_at = u64_at(&bytes, 235) as usize;
        }
    }
    let compressed = format & 0x80 != 0;
    let id = format & 0x3f;
    let points_end = if evlr_at > 0 { evlr_at } else { bytes.len() };
    let (records, chunks) = if compressed {
        let header = las::Reader::from_path(path).unwrap().header().clone();
        let vlr = header.laz_vlr().unwrap();
        let mut src = std::io::Cursor::new(&bytes[..]);
        src.set_position(start as u64);
        let table = laz::laszip::ChunkTable::read_from(&mut src, &vlr).unwrap();
        let chunks = table.as_ref().iter().map(|c| c.point_count).collect();
        src.set_position(start as u64);
        let mut records = vec![0u8; n as usize * record_len];
        laz::LasZipDecompressor::new(src, vlr).unwrap().decompress_many(&mut records).unwrap();
        (records, chunks)
    } else {
        let end = start + n as usize * record_len;
        assert!(end <= points_end);
        (bytes[start..end].to_vec(), Vec::new())
    };
    Parts {
        head: bytes[..start].to_vec(),
        records,
        record_len,
        evlrs: if evlr_at > 0 { bytes[evlr_at..].to_vec() } else { Vec::new() },
        compressed,
        class_at: if id >= 6 { 16 } else { 15 },
        legacy: id < 6,
        chunks,
    }
}

/// A label pattern that differs from most source classes and fits the format (no 12: `las` reads a
/// legacy 12 as the overlap flag).
fn pattern(n: usize, legacy: bool) -> Vec<u32> {
    let codes: &[u32] =
        if legacy { &[2, 3, 4, 5, 6, 9, 17, 0, 1, 31] } else { &[2, 3, 4, 5, 6, 9, 17, 0, 64, 255, 12] };
    (0..n).map(|i| codes[(i * 7 + i / 3) % codes.len()]).collect()
}

/// Writes `labels` as a prediction of `source` into `dir` under the source's name and checks the copy.
fn check_copy(source: &Path, dir: &Path, labels: &[u32]) -> PathBuf {
    let out = dir.join(source.file_name().unwrap());
    let t = Instant::now();
    write_prediction_like(source, &out, labels).unwrap();
    let size = |p: &Path| std::fs::metadata(p).unwrap().len();
    eprintln!(
        "{}: {} points written in {:.3} s, {} bytes (source {})",
        source.display(),
        labels.len(),
        t.elapsed().as_secs_f64(),
        size(&out),
        size(source)
    );
    let (a, b) = (parts(source), parts(&out));
    let name = source.display();
    assert_eq!(b.compressed, a.compressed, "{name}: LAZ stays LAZ");
    assert_eq!(a.head.len(), b.head.len(), "{name}");
    // The header and VLRs: byte-identical but for the EVLR offset of a LAZ, which follows the new data.
    let mut head = b.head.clone();
    if a.compressed && !a.evlrs.is_empty() {
        head[235..243].copy_from_slice(&a.head[235..243]);
    }
    assert!(head == a.head, "{name}: header or VLR bytes differ");
    assert!(a.evlrs == b.evlrs, "{name}: EVLR bytes differ");
    if a.compressed {
        assert_eq!(a.chunks, b.chunks, "{name}: chunking");
    }
    assert_eq!(a.records.len(), b.records.len(), "{name}");
    let (len, at) = (a.record_len, a.class_at);
    for (i, ((ra, rb), &l)) in a.records.chunks(len).zip(b.records.chunks(len)).zip(labels).enumerate() {
        assert_eq!(ra[..at], rb[..at], "{name}: point {i}, bytes before the classification");
        assert_eq!(ra[at + 1..], rb[at + 1..], "{name}: point {i}, bytes after the classification");
        if a.legacy {
            assert_eq!(u32::from(rb[at] & 0x1f), l, "{name}: point {i}");
            assert_eq!(ra[at] & 0xe0, rb[at] & 0xe0, "{name}: point {i}: synthetic, key-point, withheld flags");
        } else {
            assert_eq!(u32::from(rb[at]), l, "{name}: point {i}");
        }
    }
    // As a `las` (or laspy) user sees it: every field of every point equal but the classification.
    let mut ra = las::Reader::from_path(source).unwrap();
    let mut rb = las::Reader::from_path(&out).unwrap();
    assert_eq!(ra.header().point_format(), rb.header().point_format(), "{name}");
    assert_eq!(ra.header().transforms(), rb.header().transforms(), "{name}: scale and offset");
    assert_eq!(ra.header().vlrs(), rb.header().vlrs(), "{name}");
    assert_eq!(ra.header().evlrs(), rb.header().evlrs(), "{name}");
    let (da, db) = (ra.read_all().unwrap(), rb.read_all().unwrap());
    assert_eq!(da.len(), db.len(), "{name}");
    for (i, (pa, pb)) in da.points().zip(db.points()).enumerate() {
        let (mut pa, pb) = (pa.unwrap(), pb.unwrap());
        assert_eq!(u32::from(u8::from(pb.classification)), labels[i], "{name}: point {i}");
        pa.classification = pb.classification;
        assert_eq!(pa, pb, "{name}: point {i}");
    }
    // And gidseg reads the labels back.
    assert_eq!(read_cloud(&out).unwrap().labels.as_deref(), Some(labels), "{name}");
    out
}

#[test]
fn ign_tiles_las_1_4_format_8_with_wkt_and_nir_are_copied_but_for_the_classification() {
    let Some(data) = data_dir() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mut tiles: Vec<PathBuf> = std::fs::read_dir(data.join("las/ign")).unwrap().map(|e| e.unwrap().path()).collect();
    tiles.sort();
    assert_eq!(tiles.len(), 4);
    for tile in &tiles {
        let n = read_cloud(tile).unwrap().len();
        let out = check_copy(tile, dir.path(), &pattern(n, false));
        let header = las::Reader::from_path(&out).unwrap().header().clone();
        assert_eq!(header.version(), las::Version::new(1, 4));
        assert_eq!(header.point_format().to_u8().unwrap(), 8);
        assert!(header.point_format().has_nir && header.has_wkt_crs());
        assert!(header.vlrs().iter().any(|v| v.is_wkt_crs()), "WKT CRS kept");
        assert_eq!(out.extension().unwrap(), "laz");
    }
}

#[test]
fn las_1_2_format_3_is_copied_in_place() {
    let Some(data) = data_dir() else { return };
    let dir = tempfile::tempdir().unwrap();
    let source = data.join("las/sample_c.las");
    let labels = pattern(14408, true);
    let out = check_copy(&source, dir.path(), &labels);
    // Uncompressed: the whole file is the source's but for the classification bytes.
    let (a, b) = (std::fs::read(&source).unwrap(), std::fs::read(&out).unwrap());
    assert_eq!(a.len(), b.len());
    let start = u32_at(&a, 96) as usize;
    let differing = a.iter().zip(&b).enumerate().filter(|(_, (x, y))| x != y).map(|(i, _)| i);
    assert!(differing.into_iter().all(|i| i >= start && (i - start) % 34 == 15));
}

#[test]
fn laz_with_extra_bytes_keeps_them() {
    let Some(data) = data_dir() else { return };
    let dir = tempfile::tempdir().unwrap();
    let source = data.join("las/las_with_several_extra_byte_bloc.laz");
    let n = 697721;
    let out = check_copy(&source, dir.path(), &pattern(n, false));
    let header = las::Reader::from_path(&out).unwrap().header().clone();
    assert!(header.point_format().extra_bytes > 0);
}

#[test]
fn labels_that_do_not_fit_are_errors_naming_the_point_and_leave_no_file() {
    let Some(data) = data_dir() else { return };
    let dir = tempfile::tempdir().unwrap();
    let source = data.join("las/sample_c.las");
    let out = dir.path().join("sample_c.las");
    let mut labels = vec![2; 14408];
    labels[100] = 64;
    let err = write_prediction_like(&source, &out, &labels).unwrap_err().to_string();
    assert!(err.contains("point 100: label 64") && err.contains("sample_c.las") && err.contains("0-31"), "{err}");
    let tile = data.join("las/ign/test_data_77050_627760_LA93_IGN69.laz");
    let mut labels = vec![2; 56035];
    labels[7] = 256;
    let err = write_prediction_like(&tile, &dir.path().join("t.laz"), &labels).unwrap_err().to_string();
    assert!(err.contains("point 7: label 256") && err.contains("0-255"), "{err}");
    let err = write_prediction_like(&source, &out, &[1, 2]).unwrap_err().to_string();
    assert!(err.contains("2 labels for the 14408 points"), "{err}");
    let err = write_prediction_like(&source, &dir.path().join("x.laz"), &[1]).unwrap_err().to_string();
    assert!(err.contains("not a copy"), "{err}");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "nothing written");
}

/// A small LAS 1.4 file with colour, GPS time, NIR, a VLR and two EVLRs, written by `las`.
fn synthetic(path: &Path, format: u8, compressed: bool) {
    let mut builder = las::Builder::from((1, 4));
    builder.point_format = las::point::Format::new(format).unwrap();
    builder.point_format.is_compressed = compressed;
    let t = |offset| las::Transform { scale: 0.01, offset };
    builder.transforms = las::Vector { x: t(650000.0), y: t(6860000.0), z: t(0.0) };
    builder.system_identifier = "gidseg test".into();
    builder.generating_software = "a surveyor's tool".into();
    builder.vlrs.push(las::Vlr {
        user_id: "survey".into(),
        record_id: 7,
        description: "a VLR".into(),
        data: vec![1; 40],
    });
    for k in 0..2u8 {
        let data = (0..300u32).map(|i| (i as u8) ^ k).collect();
        builder.evlrs.push(las::Vlr {
            user_id: "survey".into(),
            record_id: 100 + u16::from(k),
            description: "an EVLR".into(),
            data,
        });
    }
    let header = builder.into_header().unwrap();
    let mut writer = las::Writer::from_path(path, header).unwrap();
    for i in 0..1500u32 {
        let f = f64::from(i);
        let fmt = las::point::Format::new(format).unwrap();
        let point = las::Point {
            x: 650000.0 + f * 0.37,
            y: 6860000.0 - f * 0.11,
            z: 30.0 + (f * 0.1).sin(),
            intensity: (i * 37) as u16,
            return_number: 1 + (i % 3) as u8,
            number_of_returns: 3,
            classification: las::point::Classification::new([2, 5, 6][i as usize % 3]).unwrap(),
            is_synthetic: i % 5 == 0,
            is_withheld: i % 7 == 0,
            user_data: i as u8,
            point_source_id: 17,
            gps_time: fmt.has_gps_time.then_some(3.0e5 + f * 1e-4),
            color: fmt.has_color.then(|| las::Color::new((i * 3) as u16, (i * 5) as u16, (i * 7) as u16)),
            nir: fmt.has_nir.then_some((i * 11) as u16),
            ..Default::default()
        };
        writer.write_point(point).unwrap();
    }
    writer.close().unwrap();
}

#[test]
fn evlrs_are_kept_and_a_laz_header_points_to_them() {
    let dir = tempfile::tempdir().unwrap();
    for (format, compressed) in [(8u8, true), (8, false), (1, true), (3, false)] {
        let src_dir = dir.path().join(format!("src{format}{compressed}"));
        std::fs::create_dir_all(&src_dir).unwrap();
        let source = src_dir.join(if compressed { "s.laz" } else { "s.las" });
        synthetic(&source, format, compressed);
        let p = parts(&source);
        assert_eq!(p.evlrs.len(), 2 * (60 + 300), "the fixture has its two EVLRs");
        let out_dir = dir.path().join(format!("out{format}{compressed}"));
        let out = check_copy(&source, &out_dir, &pattern(1500, format < 6));
        // `las` 0.11 reads the first EVLR only: found, it shows the header's offset points to it.
        let evlrs = las::Reader::from_path(&out).unwrap().header().evlrs().to_vec();
        assert_eq!(evlrs[0].data, (0..300u32).map(|i| i as u8).collect::<Vec<u8>>());
        assert_eq!(parts(&out).evlrs.len(), 2 * (60 + 300));
    }
}

#[test]
fn variable_size_laz_chunks_are_kept() {
    // A LAZ file in variable-size chunks (as some writers make them): the synthetic file's points
    // compressed again in chunks of 700, 100 and 700 points, its laszip VLR saying so.
    let dir = tempfile::tempdir().unwrap();
    let fixed = dir.path().join("fixed.laz");
    synthetic(&fixed, 8, true);
    let p = parts(&fixed);
    let header = las::Reader::from_path(&fixed).unwrap().header().clone();
    let vlr = laz::LazVlrBuilder::new(header.laz_vlr().unwrap().items().clone()).with_variable_chunk_size().build();
    let mut vlr_data = Vec::new();
    vlr.write_to(&mut vlr_data).unwrap();
    let mut head = p.head.clone();
    let at = head.windows(14).position(|w| w == b"laszip encoded").unwrap() - 2;
    let data_at = at + 54;
    assert_eq!(u16_at(&head, at + 20), vlr_data.len() as u16);
    head[data_at..data_at + vlr_data.len()].copy_from_slice(&vlr_data);
    let start = head.len() as u64;
    let mut out = std::io::Cursor::new(head);
    out.set_position(start);
    let mut compressor = laz::LasZipCompressor::new(&mut out, vlr).unwrap();
    let len = p.record_len;
    for (k, range) in [0..700, 700..800, 800..1500].into_iter().enumerate() {
        compressor.compress_many(&p.records[range.start * len..range.end * len]).unwrap();
        // `done` closes the last chunk.
        if k < 2 {
            compressor.finish_current_chunk().unwrap();
        }
    }
    compressor.done().unwrap();
    drop(compressor);
    let evlr_at = out.position();
    let mut bytes = out.into_inner();
    bytes.extend_from_slice(&p.evlrs);
    bytes[235..243].copy_from_slice(&evlr_at.to_le_bytes());
    let source = dir.path().join("variable.laz");
    std::fs::write(&source, &bytes).unwrap();
    let check = parts(&source);
    assert_eq!(check.records, p.records);
    assert_eq!(check.chunks, [700, 100, 700]);
    check_copy(&source, &dir.path().join("out"), &pattern(1500, false));
}

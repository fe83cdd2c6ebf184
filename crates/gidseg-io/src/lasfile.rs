//! ASPRS LAS and laszip-compressed LAZ through the `las` crate: xyz, intensity, RGB and the classification.
//!
//! Reading: intensity u16 -> [0, 1] by /65535; colour, where the point format has it, to 8 bits (files
//! that store 16-bit colour are shifted down, files that store 0-255 in the u16 are kept); the ASPRS
//! classification code becomes the raw label. Coordinates are f64 in the file and f32 in a [`PointCloud`]:
//! projected coordinates of ~10^6 m keep only ~0.1 m there (a limitation of the cloud type, not of LAS).
//!
//! Writing a prediction of a LAS/LAZ file ([`write_like`]) copies the file: header (version, point
//! format, global encoding, GUID, system identifier, generating software, creation date, point counts,
//! bounds, scale, offset), VLRs, EVLRs, every point record (extra bytes included) in its order, with only
//! the classification of each point set to its label: the low 5 bits of byte 15 in formats 0-5 (the
//! synthetic, key-point and withheld flags kept; a label above 31 is an error there), byte 16 in formats
//! 6-10 (a label above 255 is an error). A LAS file is byte-identical but for those bytes. A LAZ file's
//! points are decompressed, set and compressed again with its own laszip VLR and chunk sizes, so the
//! decompressed records are identical but for the classification; only the compressed data, and the
//! header's offset to the EVLRs behind it, change.
//!
//! Writing a cloud anew ([`write`], for other inputs): scale 0.001 (mm, finer than any LiDAR's accuracy)
//! with offsets at the cloud's minimum, one return a pulse. LAS 1.2 point format 0 (2 with colour) while
//! every label fits the legacy 5-bit classification, else LAS 1.4 format 6 (7 with colour). `.laz` paths
//! are compressed.

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use las::point::Format as PointFormat;
use las::raw::point::{Flags, ScanAngle};
use las::{Builder, Color, PointDataBuilder, Reader, Transform, Vector, Writer};
use std::fs::File;
use std::io::{BufReader, Cursor, Read, Seek, SeekFrom, Write};
use std::path::Path;

/// Points decoded a batch; bounds the decode buffer however large the file.
const BATCH: u64 = 1 << 16;
/// The scale written for x, y and z.
pub const SCALE: f64 = 0.001;

fn las_error(path: &Path, context: &str, e: las::Error) -> Error {
    Error::format(path, format!("{context}: {e}"))
}

/// True where the `las` (or `laz`) error is the file ending early.
fn is_eof(e: &las::Error) -> bool {
    let io = match e {
        las::Error::Io(io) => io,
        las::Error::LasZipError(laz::LasZipError::IoError(io)) => io,
        _ => return false,
    };
    io.kind() == std::io::ErrorKind::UnexpectedEof
}

/// What [`preflight`] found in a file's header.
struct Checked {
    /// The number of points the header promises.
    promised: u64,
    raw: las::raw::Header,
    /// The laszip VLR of a compressed file.
    laz: Option<laz::LazVlr>,
}

/// Opens a LAS / LAZ file and [`preflight`]s it: the file (at its start), its length and its header.
fn open_checked(path: &Path) -> Result<(File, u64, Checked)> {
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let checked = preflight(path, &mut file, file_len)?;
    Ok((file, file_len, checked))
}

/// Fails early where a header's sizes do not fit the file. `las` and `laz` trust them, and allocate from
/// them: a corrupt 4-byte LAZ chunk count alone makes `laz` ask for 64 GiB and abort the process.
/// Leaves `file` at its start.
fn preflight(path: &Path, file: &mut File, file_len: u64) -> Result<Checked> {
    if file_len == 0 {
        return Err(Error::format(path, "empty file: not a LAS file"));
    }
    let eof = |what: &str| {
        Error::format(path, format!("file cut short: its {file_len} bytes end before the {what} is complete"))
    };
    let raw = las::raw::Header::read_from(&mut *file).map_err(|e| metadata_error(path, file_len, e))?;
    // As `las` counts: the legacy field unless it is zero.
    let promised = match raw.number_of_point_records {
        0 => raw.large_file.map_or(0, |l| l.number_of_point_records),
        n => u64::from(n),
    };
    let start = u64::from(raw.offset_to_point_data);
    let record = u64::from(raw.point_data_record_length);
    let Some(end) = promised.checked_mul(record).and_then(|b| b.checked_add(start)) else {
        return Err(Error::format(path, format!("corrupt header: {promised} points of {record} bytes")));
    };
    let compressed = raw.point_data_record_format & 0x80 != 0;
    if !compressed && end > file_len {
        // An uncompressed file's size tells exactly how many records it holds.
        let held = file_len.saturating_sub(start) / record.max(1);
        let detail = format!(" ({record}-byte records from byte {start}, file size {file_len} bytes)");
        return Err(crate::format::cut_short(path, "points", promised, held, &detail));
    }
    let mut word = [0u8; 8];
    let mut read_at = |at: u64, len: usize| -> Option<u64> {
        file.seek(SeekFrom::Start(at)).ok()?;
        file.read_exact(&mut word[..len]).ok()?;
        word[len..].fill(0);
        Some(u64::from_le_bytes(word))
    };
    if let Some(evlr) = raw.evlr.filter(|e| e.start_of_first_evlr > 0 && e.number_of_evlrs > 0) {
        // `las` reads the first EVLR: a 60-byte header whose bytes 20..28 give the data length.
        let first = evlr.start_of_first_evlr;
        let len = read_at(first.saturating_add(20), 8).ok_or_else(|| eof("extended VLR"))?;
        if first.saturating_add(60).saturating_add(len) > file_len {
            return Err(eof("extended VLR"));
        }
    }
    let mut laz = None;
    if compressed {
        // The LAZ data starts with the chunk table's offset; a writer that could not seek back puts it last.
        // The offset is signed: -1 (or anything not past `start`) means "look at the end".
        let past_start = |t: u64| t as i64 > start as i64;
        let mut table = read_at(start, 8).ok_or_else(|| eof("LAZ chunk table offset"))?;
        if !past_start(table) {
            table = read_at(file_len.saturating_sub(8), 8).unwrap_or(0);
        }
        if past_start(table) {
            let chunks = read_at(table.saturating_add(4), 4).ok_or_else(|| eof("LAZ chunk table"))?;
            // Each chunk starts with at least a 4-byte decoder state, between the offset and the table.
            if chunks > (table - start) / 4 {
                return Err(Error::format(path, format!("corrupt LAZ chunk table: {chunks} chunks at byte {table}")));
            }
        }
        // `laz` splits each point by its item sizes without checking that they add up to the record.
        file.seek(SeekFrom::Start(0)).map_err(|e| Error::io(path, e))?;
        let header = las::Header::new(&mut *file).map_err(|e| metadata_error(path, file_len, e))?;
        let vlr = header.laz_vlr().map_err(|e| las_error(path, "LAZ", e))?;
        let items: u64 = vlr.items().iter().map(|i| u64::from(i.size())).sum();
        if items != record {
            return Err(Error::format(path, format!("corrupt LAZ: items of {items} bytes for {record}-byte points")));
        }
        laz = Some(vlr);
    }
    file.seek(SeekFrom::Start(0)).map_err(|e| Error::io(path, e))?;
    Ok(Checked { promised, raw, laz })
}

/// The error for a file whose LAS metadata (header, VLRs, EVLRs, LAZ chunk table) cannot be read.
fn metadata_error(path: &Path, file_len: u64, e: las::Error) -> Error {
    if is_eof(&e) {
        Error::format(path, format!("file cut short: its {file_len} bytes end before the LAS metadata is complete"))
    } else {
        las_error(path, "not a readable LAS/LAZ file", e)
    }
}

/// Reads a `.las` or `.laz` file (compression is read from the header, not the name).
pub fn read(path: &Path) -> Result<PointCloud> {
    let (file, file_len, checked) = open_checked(path)?;
    let promised = checked.promised;
    let mut reader =
        Reader::new(BufReader::with_capacity(1 << 20, file)).map_err(|e| metadata_error(path, file_len, e))?;
    let header = reader.header();
    if header.number_of_points() != promised {
        return Err(Error::format(path, "inconsistent LAS point counts"));
    }
    let format = *header.point_format();
    let units = crs_units(header);
    if units.geographic {
        return Err(Error::format(
            path,
            "the coordinates are longitude and latitude (a geographic CRS): voxel sizes need a projected CRS in \
             metres or feet; reproject the file first (e.g. with PDAL's filters.reprojection)",
        ));
    }
    // Work in metres: a CRS in feet is scaled on read (prediction files keep the input's coordinates).
    let m = units.metres_per_unit();
    // Never trust the header's count for allocation; uncompressed files were checked against their size.
    let capacity = if format.is_compressed { promised.min(file_len / 2) } else { promised } as usize;
    let mut cloud = PointCloud::with_capacity(capacity);
    let mut labels = Vec::with_capacity(capacity);
    let mut rgb16: Vec<[u16; 3]> = Vec::new();
    let mut nir16: Vec<u16> = Vec::new();
    let mut returns: Vec<[u8; 2]> = Vec::with_capacity(capacity);
    // Projected coordinates (hundreds of km) lose centimetres in f32: keep them relative to an f64
    // origin, the header's minimum corner rounded to a metre.
    let b = header.bounds();
    let o = [b.min.x.floor(), b.min.y.floor(), b.min.z.floor()].map(|v| if v.is_finite() { v } else { 0.0 });
    cloud.origin = [o[0] * m[0], o[1] * m[1], o[2] * m[2]];
    let mut pd = PointDataBuilder::new().for_header(header).build();
    let mut done = 0u64;
    while done < promised {
        let got = reader.fill_points(BATCH.min(promised - done), &mut pd).map_err(|e| {
            if is_eof(&e) {
                crate::format::cut_short(path, "points", promised, done, &format!(" before the data ended ({e})"))
            } else {
                las_error(path, &format!("corrupt point data after {done} of {promised} points"), e)
            }
        })?;
        if got == 0 {
            return Err(crate::format::cut_short(path, "points", promised, done, ""));
        }
        cloud.xyz.extend(
            pd.x().zip(pd.y()).zip(pd.z()).map(|((x, y), z)| {
                [((x - o[0]) * m[0]) as f32, ((y - o[1]) * m[1]) as f32, ((z - o[2]) * m[2]) as f32]
            }),
        );
        cloud.intensity.extend(pd.intensity().map(|i| f32::from(i) / 65535.0));
        labels.extend(pd.classification().map(u32::from));
        if let Some(colours) = pd.rgb() {
            rgb16.extend(colours.map(|(r, g, b)| [r, g, b]));
        }
        if let Some(nir) = pd.nir() {
            nir16.extend(nir);
        }
        returns.extend(pd.return_number().zip(pd.number_of_returns()).map(|(r, n)| [r, n]));
        done += got;
    }
    if format.has_color {
        // The spec says 16-bit colour, but many writers store 0-255: only scale when something exceeds 255.
        let shift = if rgb16.iter().flatten().any(|&c| c > 255) { 8 } else { 0 };
        cloud.rgb = Some(rgb16.iter().map(|c| c.map(|v| (v >> shift) as u8)).collect());
    }
    if format.has_nir {
        let shift = if nir16.iter().any(|&c| c > 255) { 8 } else { 0 };
        cloud.nir = Some(nir16.iter().map(|&v| (v >> shift) as u8).collect());
    }
    cloud.returns = Some(returns);
    cloud.labels = Some(labels);
    Ok(cloud)
}

/// Writes a cloud as LAS, or LAZ when the path ends in `.laz`, atomically. Labels become the
/// classification (0 where the cloud has none), the cloud's colour, near infrared and returns are
/// kept (point format 0, 2, 6, 7 or 8: the smallest that holds them); a label above 255, a return
/// number above 15 or a non-finite point is an error.
pub fn write(path: &Path, cloud: &PointCloud) -> Result<()> {
    let compressed = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("laz"));
    let bytes = encode(path, cloud, compressed)?;
    crate::write_atomic(path, |w| w.write_all(&bytes))
}

/// Encodes a cloud as the bytes of a LAS (or LAZ) file; `path` only names the target in errors.
pub fn encode(path: &Path, cloud: &PointCloud, compressed: bool) -> Result<Vec<u8>> {
    crate::format::check_cloud(path, cloud)?;
    if let Some(i) = (0..cloud.len()).find(|&i| !cloud.is_finite(i)) {
        return Err(Error::format(
            path,
            format!("point {i} has a non-finite coordinate {:?}, which LAS cannot store", cloud.xyz[i]),
        ));
    }
    let labels = cloud.labels.as_deref();
    if let Some((i, l)) = labels.into_iter().flatten().enumerate().find(|(_, l)| **l > 255) {
        return Err(Error::labels(
            path,
            format!("point {i}: label {l} does not fit a LAS classification (0-255); map it to ASPRS codes first"),
        ));
    }
    let returns = cloud.returns.as_deref();
    if let Some((i, r)) = returns.into_iter().flatten().enumerate().find(|(_, r)| r[0] > 15 || r[1] > 15) {
        return Err(Error::format(
            path,
            format!("point {i}: return {} of {} does not fit LAS (return numbers 0-15)", r[0], r[1]),
        ));
    }
    // Legacy formats hold 5-bit classes, 3-bit return counts, no near infrared and at most u32::MAX
    // points, and a LAS 1.2 header counts returns 1-5 only; anything beyond needs LAS 1.4's formats 6-8.
    let extended = labels.into_iter().flatten().any(|&l| l > 31)
        || returns.into_iter().flatten().any(|r| r[0] > 5 || r[1] > 7)
        || cloud.nir.is_some()
        || cloud.len() as u64 > u64::from(u32::MAX);
    let has_colour = cloud.rgb.is_some();
    // Near infrared comes only with colour (format 8): a cloud with NIR and no colour writes black.
    let mut format = PointFormat::new(match (extended, has_colour, cloud.nir.is_some()) {
        (_, _, true) => 8,
        (false, false, false) => 0,
        (false, true, false) => 2,
        (true, false, false) => 6,
        (true, true, false) => 7,
    })
    .map_err(|e| las_error(path, "point format", e))?;
    format.is_compressed = compressed;

    let bounds = cloud.bounds().unwrap_or(crate::cloud::Bounds { min: [0.0; 3], max: [0.0; 3] });
    let axis = |a: usize| -> Result<Transform> {
        let extent = (f64::from(bounds.max[a]) - f64::from(bounds.min[a])) / SCALE;
        if extent >= f64::from(i32::MAX) {
            return Err(Error::format(path, format!("extent {extent:.0} mm on axis {a} is too large for LAS at 1 mm")));
        }
        Ok(Transform { scale: SCALE, offset: cloud.origin[a] + f64::from(bounds.min[a]) })
    };
    let transforms = Vector { x: axis(0)?, y: axis(1)?, z: axis(2)? };

    let mut bytes = Vec::with_capacity(cloud.len() * usize::from(format.len()));
    for i in 0..cloud.len() {
        let q = |a: usize| ((f64::from(cloud.xyz[i][a]) - f64::from(bounds.min[a])) / SCALE).round() as i32;
        let class = labels.map_or(0, |l| l[i] as u8);
        // The cloud's returns as they are; return 1 of 1 where it has none (readers treat return
        // number 0 as invalid).
        let [number, of] = returns.map_or([1, 1], |r| r[i]);
        let (flags, scan_angle) = if extended {
            (Flags::ThreeByte(number | of << 4, 0, class), ScanAngle::Scaled(0))
        } else {
            (Flags::TwoByte(number | of << 3, class), ScanAngle::Rank(0))
        };
        let v = cloud.intensity[i];
        let raw = las::raw::Point {
            x: q(0),
            y: q(1),
            z: q(2),
            intensity: if v.is_nan() { 0 } else { (v.clamp(0.0, 1.0) * 65535.0).round() as u16 },
            flags,
            scan_angle,
            gps_time: extended.then_some(0.0),
            // u8 -> u16 by * 257 spans the full 16-bit range, as the spec asks.
            color: format.has_color.then(|| {
                let [r, g, b] = cloud.rgb.as_ref().map_or([0; 3], |c| c[i].map(|v| u16::from(v) * 257));
                Color::new(r, g, b)
            }),
            nir: cloud.nir.as_ref().map(|n| u16::from(n[i]) * 257),
            ..Default::default()
        };
        raw.write_to(&mut bytes, &format).map_err(|e| las_error(path, &format!("point {i}"), e))?;
    }

    let mut builder = Builder::from((1, if extended { 4 } else { 2 }));
    builder.point_format = format;
    builder.transforms = transforms;
    builder.generating_software = "gidseg".into();
    let header = builder.into_header().map_err(|e| las_error(path, "LAS header", e))?;
    let points = PointDataBuilder::new()
        .with_format(format)
        .with_transforms(transforms)
        .build_from_bytes(bytes)
        .map_err(|e| las_error(path, "LAS points", e))?;
    let mut writer = Writer::new(Cursor::new(Vec::new()), header).map_err(|e| las_error(path, "LAS writer", e))?;
    writer.write_points(&points).map_err(|e| las_error(path, "writing LAS points", e))?;
    let out = writer.into_inner().map_err(|e| las_error(path, "finishing the LAS file", e))?;
    Ok(out.into_inner())
}

/// Where a LAS 1.4 header keeps the offset of the first EVLR (u64), and LAS 1.3+ that of the waveform data.
const START_OF_FIRST_EVLR: usize = 235;
const START_OF_WAVEFORM: usize = 227;

/// How the classification sits in a file's point records.
struct ClassByte {
    record_len: usize,
    /// Byte offset of the classification in a record: 15 in formats 0-5, 16 in formats 6-10.
    at: usize,
    /// Formats 0-5 keep the class in the low 5 bits, the synthetic, key-point and withheld flags above.
    legacy: bool,
}

impl ClassByte {
    /// Checks every label fits the format's classification; the error names the point and, for a
    /// legacy format, what would hold the code.
    fn new(source: &Path, out: &Path, raw: &las::raw::Header, format: &PointFormat, labels: &[u32]) -> Result<Self> {
        let legacy = !format.is_extended;
        let id = format.to_u8().map_err(|e| las_error(source, "point format", e))?;
        let class = ClassByte {
            record_len: usize::from(raw.point_data_record_length),
            at: if legacy { 15 } else { 16 },
            legacy,
        };
        if class.record_len <= class.at {
            return Err(Error::format(source, format!("{}-byte point records are too short", class.record_len)));
        }
        let max = if legacy { 31 } else { 255 };
        if let Some((i, l)) = labels.iter().enumerate().find(|(_, l)| **l > max) {
            let why = if !legacy {
                "a LAS classification holds 0-255".to_string()
            } else if raw.version >= las::Version::new(1, 4) {
                format!(
                    "point format {id} holds classes 0-31 (5 bits); this LAS 1.4 file could hold codes up to 255 \
                     only in point formats 6-10, which would rewrite every point record"
                )
            } else {
                format!("point format {id} of LAS {} holds classes 0-31 (5 bits)", raw.version)
            };
            return Err(Error::labels(
                out,
                format!(
                    "point {i}: label {l} does not fit {}: {why}; map the labels to codes 0-{max} first",
                    source.display()
                ),
            ));
        }
        Ok(class)
    }

    /// Sets the classification of each record of `records` to its label (checked by [`Self::new`]).
    fn patch(&self, records: &mut [u8], labels: &[u32]) {
        for (record, &label) in records.chunks_exact_mut(self.record_len).zip(labels) {
            let b = &mut record[self.at];
            *b = if self.legacy { (*b & 0xE0) | label as u8 } else { label as u8 };
        }
    }
}

/// Writes a prediction for the LAS or LAZ file `source` to `out`, atomically: a copy of `source` in
/// which only each point's classification is its label (see the module doc). Compression follows the
/// source's header.
pub fn write_like(source: &Path, out: &Path, labels: &[u32]) -> Result<()> {
    let (file, _, checked) = open_checked(source)?;
    if labels.len() as u64 != checked.promised {
        return Err(Error::labels(
            out,
            format!("{} labels for the {} points of {}", labels.len(), checked.promised, source.display()),
        ));
    }
    let format =
        PointFormat::new(checked.raw.point_data_record_format).map_err(|e| las_error(source, "point format", e))?;
    let class = ClassByte::new(source, out, &checked.raw, &format, labels)?;
    let start = u64::from(checked.raw.offset_to_point_data);
    let mut src = BufReader::with_capacity(1 << 20, file);
    match &checked.laz {
        None => crate::try_write_atomic(out, |w| {
            // Header, VLRs, points and whatever follows them (EVLRs) in place, only the classifications set.
            copy_bytes(source, out, &mut src, w, start, "header and VLRs")?;
            let mut buf = vec![0u8; BATCH as usize * class.record_len];
            for (k, batch) in labels.chunks(BATCH as usize).enumerate() {
                let records = &mut buf[..batch.len() * class.record_len];
                src.read_exact(records).map_err(|e| {
                    let done = k as u64 * BATCH;
                    crate::format::cut_short(source, "points", checked.promised, done, &format!(" ({e})"))
                })?;
                class.patch(records, batch);
                w.write_all(records).map_err(|e| Error::io(out, e))?;
            }
            std::io::copy(&mut src, w).map_err(|e| Error::io(out, e))?;
            Ok(())
        }),
        Some(vlr) => copy_laz(source, out, src, &checked, vlr, &class, labels),
    }
}

/// Copies `len` bytes of `src` to `w`; a source that ends first is an error naming `what`.
fn copy_bytes<R: Read, W: Write>(
    source: &Path,
    out: &Path,
    src: &mut R,
    w: &mut W,
    len: u64,
    what: &str,
) -> Result<()> {
    let copied = std::io::copy(&mut src.take(len), w).map_err(|e| Error::io(out, e))?;
    if copied < len {
        return Err(Error::format(
            source,
            format!("file cut short: it ends {copied} bytes into its {len} bytes of {what}"),
        ));
    }
    Ok(())
}

/// [`write_like`] for a LAZ file: the points decompressed, their classifications set and compressed again
/// with the source's laszip VLR (its chunk size, or its own chunk sizes where they vary); header, VLRs and
/// EVLRs verbatim but for the header's offsets past the point data, which move with its new length.
fn copy_laz(
    source: &Path,
    out: &Path,
    mut src: BufReader<File>,
    checked: &Checked,
    vlr: &laz::LazVlr,
    class: &ClassByte,
    labels: &[u32],
) -> Result<()> {
    let raw = &checked.raw;
    let (n, start) = (checked.promised, u64::from(raw.offset_to_point_data));
    let corrupt = |msg: String| Error::format(source, msg);
    let mut head = Vec::new();
    copy_bytes(source, out, &mut src, &mut head, start, "header and VLRs")?;
    // What follows the compressed points: the EVLRs, if any (the waveform data is one of them in LAS 1.4).
    let evlr = raw.evlr.filter(|e| e.number_of_evlrs > 0 && e.start_of_first_evlr > 0).map(|e| e.start_of_first_evlr);
    if let Some(at) = evlr.filter(|&at| at < start) {
        return Err(corrupt(format!(
            "corrupt header: its EVLRs at byte {at} start before the point data at byte {start}"
        )));
    }
    let waveform = raw.start_of_waveform_data_packet_record.unwrap_or(0);
    let internal_waveform = raw.global_encoding & 0x2 != 0 && waveform > 0;
    if internal_waveform && evlr.is_none_or(|at| waveform < at) {
        return Err(corrupt(format!(
            "waveform data inside the file (byte {waveform}) outside the EVLRs: not supported in a LAZ copy"
        )));
    }
    // Variable-size chunks are kept as the source has them; fixed-size ones the compressor makes itself.
    let chunks: Vec<u64> = if vlr.uses_variable_size_chunks() {
        let table = laz::laszip::ChunkTable::read_from(&mut src, vlr)
            .map_err(|e| corrupt(format!("corrupt LAZ chunk table: {e}")))?;
        src.seek(SeekFrom::Start(start)).map_err(|e| Error::io(source, e))?;
        let sizes: Vec<u64> = table.as_ref().iter().map(|c| c.point_count).collect();
        let held = sizes.iter().fold(0u64, |a, &b| a.saturating_add(b));
        if held != n {
            return Err(corrupt(format!("corrupt LAZ chunk table: its chunks hold {held} points, the header {n}")));
        }
        sizes
    } else {
        vec![n]
    };
    let mut decompressor =
        laz::LasZipDecompressor::new(&mut src, vlr.clone()).map_err(|e| corrupt(format!("LAZ point data: {e}")))?;
    crate::try_write_atomic(out, |w| {
        let io = |e: std::io::Error| Error::io(out, e);
        w.write_all(&head).map_err(io)?;
        let mut compressor =
            laz::LasZipCompressor::new(&mut *w, vlr.clone()).map_err(|e| corrupt(format!("LAZ: {e}")))?;
        let mut buf = vec![0u8; BATCH as usize * class.record_len];
        let mut done = 0u64;
        for (c, &size) in chunks.iter().enumerate() {
            let end = done + size;
            while done < end {
                let k = BATCH.min(end - done) as usize;
                let records = &mut buf[..k * class.record_len];
                decompressor.decompress_many(records).map_err(|e| {
                    if e.kind() == std::io::ErrorKind::UnexpectedEof {
                        crate::format::cut_short(source, "points", n, done, &format!(" before the data ended ({e})"))
                    } else {
                        corrupt(format!("corrupt LAZ point data after {done} of {n} points: {e}"))
                    }
                })?;
                class.patch(records, &labels[done as usize..done as usize + k]);
                compressor.compress_many(records).map_err(io)?;
                done += k as u64;
            }
            // The last chunk is closed by `done`, which would otherwise add an empty one.
            if c + 1 < chunks.len() {
                compressor.finish_current_chunk().map_err(io)?;
            }
        }
        compressor.done().map_err(io)?;
        drop(compressor);
        let new_evlr = w.stream_position().map_err(io)?;
        if let Some(at) = evlr {
            let src = decompressor.get_mut();
            src.seek(SeekFrom::Start(at)).map_err(|e| Error::io(source, e))?;
            std::io::copy(src, w).map_err(io)?;
            let mut patch = |offset: usize, value: u64| -> std::io::Result<()> {
                w.seek(SeekFrom::Start(offset as u64))?;
                w.write_all(&value.to_le_bytes())
            };
            patch(START_OF_FIRST_EVLR, new_evlr).map_err(io)?;
            if internal_waveform {
                patch(START_OF_WAVEFORM, waveform - at + new_evlr).map_err(io)?;
            }
            w.seek(SeekFrom::End(0)).map_err(io)?;
        }
        Ok(())
    })
}

/// What a LAS / LAZ header says beyond the points: for `gidseg info`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LasHeader {
    /// `1.4`.
    pub version: String,
    pub point_format: u8,
    pub compressed: bool,
    pub scale: [f64; 3],
    pub offset: [f64; 3],
    /// The coordinate reference system: the name of a WKT definition (`RGF93 v1 / Lambert-93 +
    /// NGF-IGN69 height`), `GeoTIFF keys` for the older encoding, or `None` where none is given.
    pub crs: Option<String>,
    /// The CRS's linear units as gidseg reads them (`US survey foot (0.304800609601219 m)`): the
    /// coordinates are scaled to metres on read.
    pub units: String,
    /// Metres per coordinate unit of x, y, z.
    pub metres_per_unit: [f64; 3],
    /// The names of the extra bytes dimensions (the `LASF_Spec` record 4 descriptors).
    pub extra_dimensions: Vec<String>,
    /// Each VLR and EVLR as `user_id record_id: description`.
    pub records: Vec<String>,
}

/// Reads the header of a LAS / LAZ file (no points).
pub fn describe(path: &Path) -> Result<LasHeader> {
    let (file, file_len, _) = open_checked(path)?;
    let reader = Reader::new(BufReader::new(file)).map_err(|e| metadata_error(path, file_len, e))?;
    let h = reader.header();
    let t = h.transforms();
    let records: Vec<&las::Vlr> = h.vlrs().iter().chain(h.evlrs()).collect();
    let text = |data: &[u8]| String::from_utf8_lossy(data).trim_end_matches('\0').trim().to_string();
    let wkt = projection_record(h, WKT_RECORD).map(|v| text(&v.data));
    let crs = match wkt {
        Some(w) => Some(wkt_name(&w).unwrap_or(w)),
        None => projection_record(h, GEOTIFF_KEYS_RECORD).map(|_| "GeoTIFF keys".to_string()),
    };
    // Extra bytes descriptors: 192 bytes each, the name at bytes 4..36.
    let extra_dimensions = records
        .iter()
        .filter(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
        .flat_map(|v| v.data.chunks_exact(192).map(|d| text(&d[4..36])))
        .collect();
    let units = crs_units(h);
    Ok(LasHeader {
        units: units.describe(),
        metres_per_unit: units.metres_per_unit(),
        version: h.version().to_string(),
        point_format: h.point_format().to_u8().unwrap_or(u8::MAX),
        compressed: h.point_format().is_compressed,
        scale: [t.x.scale, t.y.scale, t.z.scale],
        offset: [t.x.offset, t.y.offset, t.z.offset],
        crs,
        extra_dimensions,
        records: records.iter().map(|v| format!("{} {}: {}", v.user_id, v.record_id, v.description)).collect(),
    })
}

/// `LASF_Projection` record ids: the OGC WKT definition and the GeoTIFF key directory.
const WKT_RECORD: u16 = 2112;
const GEOTIFF_KEYS_RECORD: u16 = 34735;

/// The header's `LASF_Projection` VLR or EVLR of record `id`.
fn projection_record(h: &las::Header, id: u16) -> Option<&las::Vlr> {
    h.vlrs().iter().chain(h.evlrs()).find(|v| v.user_id == "LASF_Projection" && v.record_id == id)
}

/// The units of a LAS header's CRS: its WKT record where it has one, else its GeoTIFF keys.
fn crs_units(h: &las::Header) -> crate::crs::CrsUnits {
    if let Some(w) = projection_record(h, WKT_RECORD) {
        return crate::crs::units_from_wkt(String::from_utf8_lossy(&w.data).trim_end_matches('\0'));
    }
    match projection_record(h, GEOTIFF_KEYS_RECORD) {
        Some(k) => {
            let keys: Vec<u16> = k.data.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
            crate::crs::units_from_geotiff_keys(&keys)
        }
        None => crate::crs::CrsUnits::default(),
    }
}

/// The name a WKT definition gives its outermost system: `COMPD_CS["name", ...` or `PROJCS["name"`.
fn wkt_name(wkt: &str) -> Option<String> {
    let open = wkt.find("[\"")?;
    let rest = &wkt[open + 2..];
    Some(rest[..rest.find('"')?].to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(labels: Vec<u32>, rgb: bool) -> PointCloud {
        let n = labels.len();
        PointCloud {
            origin: [0.0; 3],
            xyz: (0..n).map(|i| [i as f32 * 1.5 - 3.0, 100.25 + i as f32, -7.125 * i as f32]).collect(),
            intensity: (0..n).map(|i| i as f32 / n as f32).collect(),
            rgb: rgb.then(|| (0..n).map(|i| [i as u8, 255 - i as u8, 7]).collect()),
            nir: None,
            returns: None,
            labels: Some(labels),
        }
    }

    fn assert_close(a: &PointCloud, b: &PointCloud) {
        assert_eq!(a.len(), b.len());
        for i in 0..a.len() {
            let (p, q) = (a.position(i), b.position(i));
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() <= 0.0006, "{p:?} vs {q:?}");
            }
        }
        for (p, q) in a.intensity.iter().zip(&b.intensity) {
            assert!((p - q).abs() <= 1.0 / 65535.0, "{p} vs {q}");
        }
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.labels, b.labels);
    }

    #[test]
    fn round_trip_las_and_laz_with_colour_and_labels() {
        let dir = tempfile::tempdir().unwrap();
        // 12 (overlap) is refused by las::Point but is a valid byte: it must survive.
        let cloud = sample(vec![0, 1, 2, 6, 12, 31, 9], true);
        for name in ["c.las", "c.laz"] {
            let p = dir.path().join(name);
            write(&p, &cloud).unwrap();
            let r = Reader::from_path(&p).unwrap();
            assert_eq!(r.header().point_format().to_u8().unwrap(), 2, "{name}");
            assert_eq!(r.header().point_format().is_compressed, name.ends_with(".laz"));
            assert_eq!(r.header().transforms().x.scale, SCALE);
            assert_eq!(r.header().transforms().x.offset, -3.0);
            assert_close(&read(&p).unwrap(), &cloud);
        }
    }

    #[test]
    fn labels_above_31_use_las_1_4_and_no_colour_is_format_6() {
        let dir = tempfile::tempdir().unwrap();
        let cloud = sample(vec![64, 255, 2], false);
        let p = dir.path().join("e.las");
        write(&p, &cloud).unwrap();
        let mut r = Reader::from_path(&p).unwrap();
        assert_eq!(r.header().version(), las::Version::new(1, 4));
        assert_eq!(r.header().point_format().to_u8().unwrap(), 6);
        let pts = r.read_all().unwrap();
        let first = pts.points().next().unwrap().unwrap();
        assert_eq!((first.return_number, first.number_of_returns), (1, 1));
        assert_close(&read(&p).unwrap(), &cloud);
    }

    #[test]
    fn near_infrared_and_returns_survive_a_fresh_write() {
        let dir = tempfile::tempdir().unwrap();
        let mut cloud = sample(vec![0, 1, 2, 6], true);
        cloud.nir = Some(vec![0, 1, 128, 255]);
        cloud.returns = Some(vec![[1, 1], [1, 3], [2, 3], [3, 3]]);
        for name in ["n.las", "n.laz"] {
            let p = dir.path().join(name);
            write(&p, &cloud).unwrap();
            assert_eq!(Reader::from_path(&p).unwrap().header().point_format().to_u8().unwrap(), 8, "{name}");
            let back = read(&p).unwrap();
            assert_close(&back, &cloud);
            assert_eq!((back.nir.as_ref(), back.returns.as_ref()), (cloud.nir.as_ref(), cloud.returns.as_ref()));
        }
        // Returns alone fit the legacy format up to return 5 of 7; beyond, LAS 1.4.
        let mut legacy = sample(vec![1, 2], false);
        legacy.returns = Some(vec![[5, 7], [0, 0]]);
        let p = dir.path().join("r.las");
        write(&p, &legacy).unwrap();
        assert_eq!(Reader::from_path(&p).unwrap().header().point_format().to_u8().unwrap(), 0);
        assert_eq!(read(&p).unwrap().returns, legacy.returns);
        legacy.returns = Some(vec![[6, 6], [9, 12]]);
        write(&p, &legacy).unwrap();
        assert_eq!(Reader::from_path(&p).unwrap().header().point_format().to_u8().unwrap(), 6);
        assert_eq!(read(&p).unwrap().returns, legacy.returns);
        // NIR without colour: format 8 with black colour.
        let mut dark = sample(vec![1], false);
        dark.nir = Some(vec![200]);
        write(&p, &dark).unwrap();
        let back = read(&p).unwrap();
        assert_eq!((back.rgb, back.nir), (Some(vec![[0, 0, 0]]), Some(vec![200])));
        legacy.returns = Some(vec![[16, 16], [1, 1]]);
        let err = encode(Path::new("bad.las"), &legacy, false).unwrap_err().to_string();
        assert!(err.contains("bad.las") && err.contains("point 0: return 16 of 16"), "{err}");
    }

    #[test]
    fn unlabelled_cloud_writes_class_zero() {
        let dir = tempfile::tempdir().unwrap();
        let mut cloud = sample(vec![1, 2], false);
        cloud.labels = None;
        let p = dir.path().join("u.las");
        write(&p, &cloud).unwrap();
        assert_eq!(read(&p).unwrap().labels, Some(vec![0, 0]));
    }

    #[test]
    fn label_too_large_for_las_is_an_error() {
        let err = encode(Path::new("big.las"), &sample(vec![1, 256], false), false).unwrap_err().to_string();
        assert!(err.contains("big.las") && err.contains("point 1: label 256"), "{err}");
    }

    #[test]
    fn non_finite_point_is_an_error() {
        let mut cloud = sample(vec![1, 2], false);
        cloud.xyz[1][2] = f32::NAN;
        let err = encode(Path::new("nan.las"), &cloud, false).unwrap_err().to_string();
        assert!(err.contains("nan.las") && err.contains("point 1"), "{err}");
    }

    fn truncated_errors(name: &str, cloud: &PointCloud, cuts: &[usize]) {
        let dir = tempfile::tempdir().unwrap();
        let full = encode(Path::new(name), cloud, name.ends_with(".laz")).unwrap();
        for &cut in cuts {
            let p = dir.path().join(name);
            std::fs::write(&p, &full[..cut.min(full.len() - 1)]).unwrap();
            let err = read(&p).expect_err(&format!("cut at {cut}")).to_string();
            assert!(err.contains(name), "{err}");
        }
    }

    #[test]
    fn truncated_las_is_an_error() {
        let cloud = sample((0..500).map(|i| i % 20).collect(), true);
        truncated_errors("t.las", &cloud, &[0, 10, 200, 227, 300, 5000, 12000, 13000]);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("cut.las");
        let full = encode(&p, &cloud, false).unwrap();
        std::fs::write(&p, &full[..full.len() - 30]).unwrap();
        let err = read(&p).unwrap_err().to_string();
        assert!(err.contains("cut.las") && err.contains("promises 500 points, found only 498"), "{err}");
    }

    #[test]
    fn truncated_laz_is_an_error() {
        let cloud = sample((0..500).map(|i| i % 20).collect(), true);
        truncated_errors("t.laz", &cloud, &[0, 10, 200, 300, 400, 1000, 2000, 3000, 4000]);
    }

    #[test]
    fn corrupt_laz_chunk_count_is_an_error_not_an_abort() {
        let cloud = sample((0..100).map(|i| i % 20).collect(), false);
        let mut bytes = encode(Path::new("c.laz"), &cloud, true).unwrap();
        let start = u32::from_le_bytes(bytes[96..100].try_into().unwrap()) as usize;
        let table = u64::from_le_bytes(bytes[start..start + 8].try_into().unwrap()) as usize;
        bytes[table + 4..table + 8].copy_from_slice(&u32::MAX.to_le_bytes());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("chunks.laz");
        std::fs::write(&p, &bytes).unwrap();
        let err = read(&p).unwrap_err().to_string();
        assert!(err.contains("chunks.laz") && err.contains("corrupt LAZ chunk table"), "{err}");
    }

    #[test]
    fn laz_whose_chunk_table_offset_is_only_at_the_end_reads() {
        // What a writer that could not seek back leaves: -1 up front, the offset in the last 8 bytes.
        let cloud = sample((0..100).map(|i| i % 20).collect(), true);
        let mut bytes = encode(Path::new("e.laz"), &cloud, true).unwrap();
        let start = u32::from_le_bytes(bytes[96..100].try_into().unwrap()) as usize;
        let table: [u8; 8] = bytes[start..start + 8].try_into().unwrap();
        bytes[start..start + 8].copy_from_slice(&(-1i64).to_le_bytes());
        bytes.extend(table);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("end.laz");
        std::fs::write(&p, &bytes).unwrap();
        assert_close(&read(&p).unwrap(), &cloud);
    }

    #[test]
    fn corrupt_point_count_is_an_error() {
        let cloud = sample((0..10).collect(), false);
        let mut bytes = encode(Path::new("n.las"), &cloud, false).unwrap();
        bytes[107..111].copy_from_slice(&u32::MAX.to_le_bytes());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("n.las");
        std::fs::write(&p, &bytes).unwrap();
        let err = read(&p).unwrap_err().to_string();
        assert!(
            err.contains("n.las") && err.contains(&format!("promises {} points, found only 10", u32::MAX)),
            "{err}"
        );
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(200))]
        #[test]
        fn reader_never_panics_on_damaged_files(
            flips in proptest::collection::vec((0usize..6000, proptest::num::u8::ANY), 0..6),
            cut in 0usize..7000,
            laz in proptest::bool::ANY,
            extended in proptest::bool::ANY,
        ) {
            // Extended (LAS 1.4) headers have the 64-bit counts and EVLR fields to damage too.
            let cloud = sample((0..150).map(|i| i % 20 + if extended { 40 } else { 0 }).collect(), true);
            let mut bytes = encode(Path::new("f.las"), &cloud, laz).unwrap();
            for (at, v) in flips {
                if let Some(b) = bytes.get_mut(at) {
                    *b = v;
                }
            }
            bytes.truncate(cut);
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("fuzz.las");
            std::fs::write(&p, &bytes).unwrap();
            // What the reader takes, a prediction copy takes without a panic too.
            if let Ok(cloud) = read(&p) {
                let _ = write_like(&p, &dir.path().join("copy.las"), &vec![2; cloud.len()]);
            }
        }
    }
}

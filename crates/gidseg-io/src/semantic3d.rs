//! Semantic3D text clouds (`x y z intensity r g b`, one point a line) and `.labels` files (one integer a line).
//!
//! Real files are gigabytes, so both are streamed: a large buffer is refilled from the file and each complete
//! line is parsed in place, never the whole file at once. Each line is parsed in one pass over its bytes, numbers
//! converted as they are scanned (a plain decimal exactly, by Clinger's fast path, anything else by
//! `str::parse`).
//!
//! Intensity: the files store an integer of about -2048..=2047. It is kept as `(i + 2048) / 4095`, which maps
//! that range onto [0, 1] (values outside it land a little outside, unclamped), and written back as
//! `round(v * 4095 - 2048)`, so integers survive a round trip exactly.
//!
//! The line streaming and number parsing are shared with the ascii PLY reader.

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use std::fs::File;
use std::io::{ErrorKind, Read, Write};
use std::path::Path;

/// How much is read from the file at a time.
const READ_BUF: usize = 4 << 20;
/// A longer line cannot be a Semantic3D (or ascii PLY) line; refusing it bounds memory on binary input.
pub(crate) const MAX_LINE: usize = 1 << 20;

const COLUMNS: [&str; 7] = ["x", "y", "z", "intensity", "r", "g", "b"];

/// Semantic3D's integer intensity to the [0, 1] convention of [`PointCloud::intensity`].
#[inline]
pub fn intensity_from_raw(raw: f32) -> f32 {
    (raw + 2048.0) / 4095.0
}

/// The [0, 1] intensity back to Semantic3D's integer (a NaN intensity becomes -2048).
#[inline]
pub fn intensity_to_raw(v: f32) -> i32 {
    if v.is_nan() { -2048 } else { (v * 4095.0 - 2048.0).round() as i32 }
}

/// Calls `f(line_number, line)` for every line of `src`, numbered from 1, without its `\n` or `\r\n`.
/// A final line without a newline counts too. `path` only names the source in errors.
pub(crate) fn for_each_line<R: Read>(
    path: &Path,
    mut src: R,
    mut f: impl FnMut(usize, &[u8]) -> Result<()>,
) -> Result<()> {
    let mut buf = vec![0u8; READ_BUF];
    let (mut start, mut end, mut line_no) = (0usize, 0usize, 0usize);
    loop {
        while let Some(nl) = buf[start..end].iter().position(|&b| b == b'\n') {
            line_no += 1;
            f(line_no, trim_cr(&buf[start..start + nl]))?;
            start += nl + 1;
        }
        if end - start > MAX_LINE {
            return Err(Error::format(
                path,
                format!("line {}: longer than {} bytes, not a text point file", line_no + 1, MAX_LINE),
            ));
        }
        // Move the unfinished line to the front; it is at most MAX_LINE, so room is left to read into.
        buf.copy_within(start..end, 0);
        end -= start;
        start = 0;
        let n = loop {
            match src.read(&mut buf[end..]) {
                Ok(n) => break n,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => return Err(Error::io(path, e)),
            }
        };
        if n == 0 {
            if end > 0 {
                f(line_no + 1, trim_cr(&buf[..end]))?;
            }
            return Ok(());
        }
        end += n;
    }
}

fn trim_cr(line: &[u8]) -> &[u8] {
    line.strip_suffix(b"\r").unwrap_or(line)
}

/// Whitespace-separated tokens of a line.
pub(crate) fn tokens(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|b| b.is_ascii_whitespace()).filter(|t| !t.is_empty())
}

pub(crate) fn is_blank(line: &[u8]) -> bool {
    line.iter().all(|b| b.is_ascii_whitespace())
}

/// The token as text for an error message (lossy, and shortened so a garbage line stays readable).
pub(crate) fn show(tok: &[u8]) -> String {
    let s = String::from_utf8_lossy(&tok[..tok.len().min(40)]).into_owned();
    if tok.len() > 40 { format!("{s}...") } else { s }
}

const POW10: [f32; 8] = [1.0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7];

/// The columns of one line, parsed in a single pass: each number is converted while it is scanned.
struct Fields<'a> {
    line: &'a [u8],
    pos: usize,
}

/// One column: its value, the end of the line, or the token that is not a number of the wanted kind.
enum Field<'a, T> {
    Value(T),
    End,
    Bad(&'a [u8]),
}

impl<'a> Fields<'a> {
    fn new(line: &'a [u8]) -> Self {
        Fields { line, pos: 0 }
    }

    /// Skips whitespace; false at the end of the line.
    #[inline]
    fn skip_blank(&mut self) -> bool {
        while self.pos < self.line.len() && self.line[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        self.pos < self.line.len()
    }

    /// Consumes the rest of the current token and returns all of it, from `start`.
    #[cold]
    fn token_from(&mut self, start: usize) -> &'a [u8] {
        while self.pos < self.line.len() && !self.line[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        &self.line[start..self.pos]
    }

    /// The next column as f32. A plain decimal (`-12.345`) of at most 7 digits is converted exactly by one
    /// correctly rounded division of two values exact in f32 (Clinger's fast path); anything else
    /// (exponents, longer mantissas, `nan`, `inf`) goes to `str::parse`.
    #[inline]
    fn f32(&mut self) -> Field<'a, f32> {
        if !self.skip_blank() {
            return Field::End;
        }
        let (line, start) = (self.line, self.pos);
        let mut i = start;
        let neg = line[i] == b'-';
        i += usize::from(neg || line[i] == b'+');
        let (mut mantissa, mut digits, mut frac, mut dot) = (0u32, 0usize, 0usize, false);
        while i < line.len() && digits <= 7 {
            let c = line[i];
            if c.is_ascii_digit() {
                mantissa = mantissa * 10 + u32::from(c - b'0');
                digits += 1;
                frac += usize::from(dot);
            } else if c == b'.' && !dot {
                dot = true;
            } else {
                break;
            }
            i += 1;
        }
        if (1..=7).contains(&digits) && (i == line.len() || line[i].is_ascii_whitespace()) {
            self.pos = i;
            let v = mantissa as f32 / POW10[frac];
            return Field::Value(if neg { -v } else { v });
        }
        let tok = self.token_from(start);
        match std::str::from_utf8(tok).ok().and_then(|t| t.parse().ok()) {
            Some(v) => Field::Value(v),
            None => Field::Bad(tok),
        }
    }

    /// The next column as a non-negative integer no larger than `max` (`+` allowed, nothing else).
    #[inline]
    fn uint(&mut self, max: u32) -> Field<'a, u32> {
        if !self.skip_blank() {
            return Field::End;
        }
        let (line, start) = (self.line, self.pos);
        let mut i = start + usize::from(line[start] == b'+');
        let mut v = 0u64;
        while i < line.len() && line[i].is_ascii_digit() && v <= u64::from(max) {
            v = v * 10 + u64::from(line[i] - b'0');
            i += 1;
        }
        let digits = i - start - usize::from(line[start] == b'+');
        if digits > 0 && v <= u64::from(max) && (i == line.len() || line[i].is_ascii_whitespace()) {
            self.pos = i;
            return Field::Value(v as u32);
        }
        Field::Bad(self.token_from(start))
    }

    /// How many more columns the line holds.
    fn remaining(&mut self) -> usize {
        let mut n = 0;
        while self.skip_blank() {
            let start = self.pos;
            self.token_from(start);
            n += 1;
        }
        n
    }
}

/// Parses a whole token as f32, as a Semantic3D column is parsed (for the tests against `str::parse`).
#[cfg(test)]
fn parse_f32(tok: &[u8]) -> Option<f32> {
    let mut f = Fields::new(tok);
    match f.f32() {
        Field::Value(v) if f.remaining() == 0 => Some(v),
        _ => None,
    }
}

fn open(path: &Path) -> Result<File> {
    File::open(path).map_err(|e| Error::io(path, e))
}

/// Reads a Semantic3D `.txt` cloud. Blank lines are skipped; a missing, extra or bad column is an error
/// naming the line. An empty file is an error.
pub fn read_txt(path: &Path) -> Result<PointCloud> {
    let file = open(path)?;
    // A Semantic3D line is about 40 bytes: size the arrays from the file size, capped for sanity.
    let guess = file.metadata().map(|m| (m.len() / 40) as usize).unwrap_or(0).min(1 << 28);
    decode_txt(path, file, guess)
}

/// Parses Semantic3D text from any reader; `path` only names the source in errors.
pub fn decode_txt<R: Read>(path: &Path, src: R, capacity: usize) -> Result<PointCloud> {
    let mut cloud = PointCloud::with_capacity(capacity);
    let mut rgb = Vec::with_capacity(capacity);
    for_each_line(path, src, |line_no, line| {
        let mut f = Fields::new(line);
        let mut vals = [0f32; 4];
        let mut col = [0u8; 3];
        for k in 0..COLUMNS.len() {
            // Parsed values are stored and the loop goes on; what is left is the column that failed.
            let bad = if k < 4 {
                match f.f32() {
                    Field::Value(v) => {
                        vals[k] = v;
                        continue;
                    }
                    Field::End => None,
                    Field::Bad(tok) => Some((tok, "a number")),
                }
            } else {
                match f.uint(255) {
                    Field::Value(v) => {
                        col[k - 4] = v as u8;
                        continue;
                    }
                    Field::End => None,
                    Field::Bad(tok) => Some((tok, "a colour value 0-255")),
                }
            };
            let msg = match bad {
                // A line with no column at all is blank.
                None if k == 0 => return Ok(()),
                None => format!(
                    "missing column {} ({}): expected 7 columns `x y z intensity r g b`, found {k}",
                    k + 1,
                    COLUMNS[k]
                ),
                Some((tok, want)) => format!("column {} ({}) `{}` is not {want}", k + 1, COLUMNS[k], show(tok)),
            };
            return Err(Error::format(path, format!("line {line_no}: {msg}")));
        }
        let extra = f.remaining();
        if extra > 0 {
            return Err(Error::format(
                path,
                format!("line {line_no}: {} columns, expected 7 (`x y z intensity r g b`)", 7 + extra),
            ));
        }
        cloud.xyz.push([vals[0], vals[1], vals[2]]);
        cloud.intensity.push(intensity_from_raw(vals[3]));
        rgb.push(col);
        Ok(())
    })?;
    if cloud.is_empty() {
        return Err(Error::format(path, "empty file: no points"));
    }
    cloud.rgb = Some(rgb);
    Ok(cloud)
}

/// Reads a Semantic3D `.labels` file: one non-negative integer a line (blank lines skipped).
pub fn read_labels(path: &Path) -> Result<Vec<u32>> {
    decode_labels(path, open(path)?)
}

/// Parses a `.labels` file from any reader; `path` only names the source in errors.
pub fn decode_labels<R: Read>(path: &Path, src: R) -> Result<Vec<u32>> {
    let mut labels = Vec::new();
    for_each_line(path, src, |line_no, line| {
        let mut f = Fields::new(line);
        let label = match f.uint(u32::MAX) {
            Field::Value(l) => l,
            Field::End => return Ok(()),
            Field::Bad(tok) => {
                let msg = format!("line {line_no}: `{}` is not a non-negative integer label", show(tok));
                return Err(Error::labels(path, msg));
            }
        };
        let extra = f.remaining();
        if extra > 0 {
            return Err(Error::labels(path, format!("line {line_no}: expected one label, found {}", 1 + extra)));
        }
        labels.push(label);
        Ok(())
    })?;
    if labels.is_empty() {
        return Err(Error::labels(path, "empty file: no labels"));
    }
    Ok(labels)
}

/// Writes a Semantic3D `.txt` cloud atomically. Coordinates are written in the shortest form that reads
/// back to the same f32; a cloud without colour gets `0 0 0`. Labels are not written (see [`write_labels`]).
pub fn write_txt(path: &Path, cloud: &PointCloud) -> Result<()> {
    crate::format::check_cloud(path, cloud)?;
    crate::write_atomic(path, |w| {
        let offset = cloud.origin != [0.0; 3];
        for i in 0..cloud.len() {
            let [r, g, b] = cloud.rgb.as_ref().map_or([0; 3], |c| c[i]);
            let raw = intensity_to_raw(cloud.intensity[i]);
            if offset {
                // Georeferenced (see `PointCloud::origin`): 0.1 mm in the file's own frame.
                let [x, y, z] = cloud.position(i);
                writeln!(w, "{x:.4} {y:.4} {z:.4} {raw} {r} {g} {b}")?;
            } else {
                let [x, y, z] = cloud.xyz[i];
                writeln!(w, "{x} {y} {z} {raw} {r} {g} {b}")?;
            }
        }
        Ok(())
    })
}

/// Writes a Semantic3D `.labels` file atomically.
pub fn write_labels(path: &Path, labels: &[u32]) -> Result<()> {
    crate::write_atomic(path, |w| {
        for l in labels {
            writeln!(w, "{l}")?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            origin: [0.0; 3],
            xyz: vec![[1.5, -2.25, 3.125], [0.001, 123456.79, -0.0], [1e-7, 3.4e38, -42.0]],
            intensity: vec![intensity_from_raw(-1446.0), intensity_from_raw(2047.0), intensity_from_raw(-2048.0)],
            rgb: Some(vec![[91, 86, 71], [0, 255, 1], [7, 8, 9]]),
            nir: None,
            returns: None,
            labels: None,
        }
    }

    /// Parses `text` as `scan.txt` and checks that the error names the file and says each of `needles`.
    fn assert_txt_error(text: &str, needles: &[&str]) {
        let err = decode_txt(Path::new("scan.txt"), text.as_bytes(), 0).unwrap_err().to_string();
        assert!(err.contains("scan.txt") && needles.iter().all(|n| err.contains(n)), "{err}");
    }

    #[test]
    fn round_trip_cloud_and_labels() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.txt");
        write_txt(&p, &sample()).unwrap();
        assert_eq!(read_txt(&p).unwrap(), sample());
        let lp = dir.path().join("s.labels");
        write_labels(&lp, &[0, 8, 4_000_000_000]).unwrap();
        assert_eq!(read_labels(&lp).unwrap(), vec![0, 8, 4_000_000_000]);
    }

    #[test]
    fn intensity_is_normalised_and_written_back_as_integer() {
        assert_eq!(intensity_from_raw(-2048.0), 0.0);
        assert_eq!(intensity_from_raw(2047.0), 1.0);
        for raw in -2048..=2047 {
            assert_eq!(intensity_to_raw(intensity_from_raw(raw as f32)), raw);
        }
        let c = decode_txt(Path::new("a.txt"), "1 2 3 -1446 91 86 71\n".as_bytes(), 0).unwrap();
        assert!((c.intensity[0] - 602.0 / 4095.0).abs() < 1e-7);
    }

    #[test]
    fn parses_real_looking_lines_crlf_blank_lines_and_no_final_newline() {
        let text = "-2.402 -1.301 -1.539 -1446 91 86 71\r\n\n  \t\n1e1\t+2.5  -3 7 0 255 3";
        let c = decode_txt(Path::new("a.txt"), text.as_bytes(), 0).unwrap();
        assert_eq!(c.xyz, vec![[-2.402, -1.301, -1.539], [10.0, 2.5, -3.0]]);
        assert_eq!(c.rgb, Some(vec![[91, 86, 71], [0, 255, 3]]));
    }

    #[test]
    fn fast_float_path_matches_str_parse() {
        for s in ["0", "-0.5", "123.456", "9999999", "0.0000001", "1.", ".5", "3.4028235", "12345678.9", "1e-3"] {
            assert_eq!(parse_f32(s.as_bytes()), s.parse::<f32>().ok(), "{s}");
        }
        for s in ["", "-", ".", "1..2", "1,5", "abc", "--1"] {
            assert_eq!(parse_f32(s.as_bytes()), None, "{s}");
        }
    }

    #[test]
    fn missing_column_names_file_and_line() {
        assert_txt_error("1 2 3 4 5 6 7\n1 2 3 4 5 6\n", &["line 2", "missing column 7 (b)"]);
    }

    #[test]
    fn bad_number_names_file_line_and_column() {
        assert_txt_error("1 2 3 4 5 6 7\n\n1 2 x3 4 5 6 7\n", &["line 3", "column 3 (z) `x3`"]);
    }

    #[test]
    fn colour_out_of_range_is_an_error() {
        assert_txt_error("1 2 3 4 5 256 7\n", &["line 1", "column 6 (g)", "0-255"]);
    }

    #[test]
    fn extra_column_is_an_error() {
        assert_txt_error("1 2 3 4 5 6 7 8 9\n", &["line 1: 9 columns"]);
    }

    #[test]
    fn bad_label_names_file_and_line() {
        let err = decode_labels(Path::new("s.labels"), "1\n2\n-3\n".as_bytes()).unwrap_err().to_string();
        assert!(err.contains("s.labels") && err.contains("line 3") && err.contains("`-3`"), "{err}");
        let err = decode_labels(Path::new("s.labels"), "1 2\n".as_bytes()).unwrap_err().to_string();
        assert!(err.contains("line 1: expected one label, found 2"), "{err}");
    }

    #[test]
    fn overlong_line_is_an_error_not_a_memory_blowup() {
        let text = "1".repeat(MAX_LINE + 10);
        assert_txt_error(&text, &["line 1: longer than"]);
    }

    #[test]
    fn lines_split_across_refills_are_parsed_whole() {
        // A reader that hands out 3 bytes at a time exercises the carry-over of unfinished lines.
        struct Trickle<'a>(&'a [u8]);
        impl Read for Trickle<'_> {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                let n = self.0.len().min(3).min(buf.len());
                buf[..n].copy_from_slice(&self.0[..n]);
                self.0 = &self.0[n..];
                Ok(n)
            }
        }
        let text = b"1.25 2 3 0 1 2 3\n4 5 6.5 0 4 5 6\n7 8 9 0 7 8 9";
        let c = decode_txt(Path::new("t.txt"), Trickle(text), 0).unwrap();
        assert_eq!(c.xyz, vec![[1.25, 2.0, 3.0], [4.0, 5.0, 6.5], [7.0, 8.0, 9.0]]);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(300))]
        #[test]
        fn txt_parser_never_panics(text in "[-+0-9a-z. \t\r\n]{0,300}") {
            let _ = decode_txt(Path::new("fuzz.txt"), text.as_bytes(), 0);
            let _ = decode_labels(Path::new("fuzz.labels"), text.as_bytes());
        }

        #[test]
        fn txt_parser_never_panics_on_bytes(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..300)) {
            let _ = decode_txt(Path::new("fuzz.txt"), &bytes[..], 0);
            let _ = decode_labels(Path::new("fuzz.labels"), &bytes[..]);
        }

        #[test]
        fn parse_f32_agrees_with_str_parse(s in "[-+]?[0-9]{0,9}(\\.[0-9]{0,12})?") {
            proptest::prop_assert_eq!(parse_f32(s.as_bytes()), s.parse::<f32>().ok());
        }
    }
}

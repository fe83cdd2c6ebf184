//! The binary form in which points travel to the page: typed arrays, not JSON.
//!
//! Layout (little-endian): the 4 bytes `GSL1`, a u32 header length `H`, `H` bytes of JSON header
//! (padded with spaces to a multiple of 4), then the arrays, each starting at a multiple of 4. The
//! header holds `points`, `origin` (the cloud's origin in the file's frame, metres), `segments`
//! (which scan each run of points belongs to: `scan`, `id`, `start`, `count`, `locked`) and
//! `arrays`: name -> `{type, offset, length}` (offset in bytes from the start, length in elements).
//! Arrays: `xyz` f32 (3 a point), `intensity` f32, `painted` u16 (class index; 65535 unlabelled),
//! and where known `gt` and `pred` u16 (class index; 65535 none), `margin` f32 (top-1 less top-2
//! probability) and `rgb` u8 (3 a point).

use crate::session::Segment;
use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Serialize)]
struct ArrayInfo {
    #[serde(rename = "type")]
    kind: &'static str,
    offset: usize,
    length: usize,
}

#[derive(Serialize)]
struct Header {
    points: usize,
    origin: [f64; 3],
    segments: Vec<Segment>,
    arrays: BTreeMap<&'static str, ArrayInfo>,
}

/// Collects a response's arrays, then lays them out behind the header.
pub struct Writer {
    header: Header,
    /// Each array's bytes, in order.
    data: Vec<(&'static str, &'static str, usize, Vec<u8>)>,
}

impl Writer {
    pub fn new(points: usize, origin: [f64; 3], segments: Vec<Segment>) -> Writer {
        Writer { header: Header { points, origin, segments, arrays: BTreeMap::new() }, data: Vec::new() }
    }

    pub fn f32s(&mut self, name: &'static str, v: impl Iterator<Item = f32>) {
        let bytes: Vec<u8> = v.flat_map(f32::to_le_bytes).collect();
        self.data.push((name, "f32", bytes.len() / 4, bytes));
    }

    pub fn u16s(&mut self, name: &'static str, v: &[u16]) {
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.data.push((name, "u16", v.len(), bytes));
    }

    pub fn u8s(&mut self, name: &'static str, v: impl Iterator<Item = u8>) {
        let bytes: Vec<u8> = v.collect();
        self.data.push((name, "u8", bytes.len(), bytes));
    }

    /// The response's bytes.
    pub fn finish(mut self) -> Vec<u8> {
        // The offsets depend on the header's length, which depends on the offsets' digits: lay out
        // with a guess, then again until the length is stable.
        let mut header_len = 0;
        loop {
            let mut at = 8 + header_len;
            self.header.arrays.clear();
            for (name, kind, length, bytes) in &self.data {
                self.header.arrays.insert(name, ArrayInfo { kind, offset: at, length: *length });
                at += bytes.len().next_multiple_of(4);
            }
            let json = serde_json::to_vec(&self.header).expect("the header serialises");
            let len = json.len().next_multiple_of(4);
            if len == header_len {
                let mut out = Vec::with_capacity(at);
                out.extend_from_slice(b"GSL1");
                out.extend_from_slice(&(len as u32).to_le_bytes());
                out.extend_from_slice(&json);
                out.resize(8 + len, b' ');
                for (_, _, _, bytes) in &self.data {
                    out.extend_from_slice(bytes);
                    out.resize(out.len().next_multiple_of(4), 0);
                }
                return out;
            }
            header_len = len;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reads a response back as the page does.
    fn parse(bytes: &[u8]) -> serde_json::Value {
        assert_eq!(&bytes[..4], b"GSL1");
        let h = u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as usize;
        assert_eq!(h % 4, 0);
        serde_json::from_slice(&bytes[8..8 + h]).unwrap()
    }

    #[test]
    fn arrays_sit_where_the_header_says_aligned() {
        let seg = Segment { scan: 0, id: "00/000000".into(), start: 0, count: 3, locked: None };
        let mut w = Writer::new(3, [1.0, 2.0, 3.0], vec![seg]);
        w.f32s("xyz", [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0].into_iter());
        w.u16s("painted", &[7, u16::MAX, 2]);
        w.u8s("rgb", [1u8, 2, 3, 4, 5, 6, 7, 8, 9].into_iter());
        w.f32s("margin", [0.5f32, 0.25, 1.0].into_iter());
        let bytes = w.finish();
        let h = parse(&bytes);
        assert_eq!(h["points"], 3);
        assert_eq!(h["segments"][0]["id"], "00/000000");
        let a = &h["arrays"];
        for name in ["xyz", "painted", "rgb", "margin"] {
            assert_eq!(a[name]["offset"].as_u64().unwrap() % 4, 0, "{name}");
        }
        let at = |n: &str| a[n]["offset"].as_u64().unwrap() as usize;
        let f = |o: usize| f32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
        assert_eq!(f(at("xyz") + 8 * 4), 9.0);
        assert_eq!(u16::from_le_bytes(bytes[at("painted") + 2..at("painted") + 4].try_into().unwrap()), u16::MAX);
        assert_eq!(bytes[at("rgb") + 8], 9);
        assert_eq!(f(at("margin") + 4), 0.25);
        assert_eq!(bytes.len(), at("margin") + 12);
    }
}

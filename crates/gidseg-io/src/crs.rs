//! What a file's coordinate reference system says about its units: the linear unit of x, y and z
//! from a WKT definition or GeoTIFF keys, so that every stage works in metres.

use serde::Serialize;

/// A linear unit and its length in metres.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinearUnit {
    pub name: String,
    pub metres: f64,
}

impl LinearUnit {
    pub fn metre() -> Self {
        LinearUnit { name: "metre".into(), metres: 1.0 }
    }

    fn is_metre(&self) -> bool {
        (self.metres - 1.0).abs() < 1e-12
    }
}

impl std::fmt::Display for LinearUnit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_metre() { write!(f, "{}", self.name) } else { write!(f, "{} ({} m)", self.name, self.metres) }
    }
}

/// The units of a coordinate reference system, as far as the definition states them.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct CrsUnits {
    /// Of x and y (a projected system's unit).
    pub horizontal: Option<LinearUnit>,
    /// Of z, where a vertical system names one.
    pub vertical: Option<LinearUnit>,
    /// Latitude and longitude in degrees: no linear unit, voxel sizes in metres do not apply.
    pub geographic: bool,
}

impl CrsUnits {
    /// Metres per coordinate unit of x, y and z: the horizontal unit, z the vertical one or, where
    /// none is named, the horizontal one (as US State Plane feet with NAVD88 feet); 1 where the
    /// definition names no unit.
    pub fn metres_per_unit(&self) -> [f64; 3] {
        let h = self.horizontal.as_ref().map_or(1.0, |u| u.metres);
        let v = self.vertical.as_ref().map_or(h, |u| u.metres);
        [h, h, v]
    }

    /// Whether the coordinates are already metres (or nothing says otherwise).
    pub fn is_metric(&self) -> bool {
        self.metres_per_unit() == [1.0; 3]
    }

    /// "US survey foot (0.3048006096012192 m); z: metre", for `gidseg info`.
    pub fn describe(&self) -> String {
        if self.geographic {
            return "degrees (geographic)".into();
        }
        match (&self.horizontal, &self.vertical) {
            (None, None) => "not stated (read as metres)".into(),
            (Some(h), None) => h.to_string(),
            (Some(h), Some(v)) if h == v => h.to_string(),
            (h, Some(v)) => format!("{}; z: {v}", h.as_ref().map_or("not stated".to_string(), |h| h.to_string())),
        }
    }
}

/// One `UNIT["name", factor]` (or WKT2 `LENGTHUNIT`) of a WKT string, with the keywords enclosing it.
struct WktUnit {
    path: Vec<String>,
    unit: LinearUnit,
    angular: bool,
}

fn wkt_units(wkt: &str) -> (Vec<WktUnit>, Option<String>) {
    let bytes = wkt.as_bytes();
    let mut stack: Vec<String> = Vec::new();
    let mut units = Vec::new();
    let mut word = String::new();
    let mut outermost = None;
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i] as char;
        match c {
            '"' => {
                // Skip a quoted string ("" is an escaped quote).
                i += 1;
                while i < bytes.len() {
                    if bytes[i] == b'"' {
                        if bytes.get(i + 1) == Some(&b'"') {
                            i += 1;
                        } else {
                            break;
                        }
                    }
                    i += 1;
                }
                word.clear();
            }
            '[' | '(' => {
                let key = std::mem::take(&mut word).to_ascii_uppercase();
                if outermost.is_none() {
                    outermost = Some(key.clone());
                }
                if matches!(key.as_str(), "UNIT" | "LENGTHUNIT" | "ANGLEUNIT")
                    && let Some(u) = parse_unit_args(&wkt[i + 1..])
                {
                    let angular = key == "ANGLEUNIT" || is_angular(&u.name);
                    units.push(WktUnit { path: stack.clone(), unit: u, angular });
                }
                stack.push(key);
            }
            ']' | ')' => {
                stack.pop();
                word.clear();
            }
            ',' => word.clear(),
            c if c.is_ascii_alphanumeric() || c == '_' => word.push(c),
            _ => {}
        }
        i += 1;
    }
    (units, outermost)
}

/// `"name",factor` at the start of `args`.
fn parse_unit_args(args: &str) -> Option<LinearUnit> {
    let args = args.trim_start();
    let rest = args.strip_prefix('"')?;
    let end = rest.find('"')?;
    let name = rest[..end].to_string();
    let after = rest[end + 1..].trim_start().strip_prefix(',')?.trim_start();
    let num_end =
        after.find(|c: char| !(c.is_ascii_digit() || matches!(c, '.' | 'e' | 'E' | '-' | '+'))).unwrap_or(after.len());
    let metres: f64 = after[..num_end].parse().ok()?;
    (metres.is_finite() && metres > 0.0).then_some(LinearUnit { name, metres })
}

fn is_angular(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    ["degree", "grad", "radian", "arc-second", "arc-minute"].iter().any(|a| n.contains(a))
}

const PROJECTED: [&str; 2] = ["PROJCS", "PROJCRS"];
const VERTICAL: [&str; 3] = ["VERT_CS", "VERTCS", "VERTCRS"];
const GEOGRAPHIC: [&str; 5] = ["GEOGCS", "GEOGCRS", "BASEGEOGCRS", "GEODCRS", "BASEGEODCRS"];

/// The units a WKT definition (WKT1 as LAS 1.4 files carry it, or WKT2) gives its axes: the last
/// linear unit of the projected system outside its geographic base (WKT1 puts the axes' unit after
/// the projection's parameters; WKT2 under CS / AXIS), and the last of the vertical system.
pub fn units_from_wkt(wkt: &str) -> CrsUnits {
    let (units, outermost) = wkt_units(wkt);
    let within = |u: &WktUnit, set: &[&str]| u.path.iter().any(|k| set.contains(&k.as_str()));
    let horizontal = units
        .iter()
        .rfind(|u| !u.angular && within(u, &PROJECTED) && !within(u, &GEOGRAPHIC) && !within(u, &VERTICAL))
        .map(|u| u.unit.clone());
    let vertical = units.iter().rfind(|u| !u.angular && within(u, &VERTICAL)).map(|u| u.unit.clone());
    let projected = units.iter().any(|u| within(u, &PROJECTED))
        || outermost.as_deref().is_some_and(|o| PROJECTED.contains(&o))
        || wkt.to_ascii_uppercase().contains("PROJCS[")
        || wkt.to_ascii_uppercase().contains("PROJCRS[");
    let geographic = !projected && outermost.as_deref().is_some_and(|o| GEOGRAPHIC.contains(&o) || o == "COMPD_CS");
    CrsUnits { horizontal, vertical, geographic }
}

/// EPSG unit codes of the GeoTIFF linear-unit keys.
fn epsg_linear_unit(code: u16) -> Option<LinearUnit> {
    let (name, metres) = match code {
        9001 => ("metre", 1.0),
        9002 => ("foot", 0.3048),
        9003 => ("US survey foot", 1200.0 / 3937.0),
        9005 => ("Clarke's foot", 0.3047972654),
        9036 => ("kilometre", 1000.0),
        9014 => ("fathom", 1.8288),
        9030 => ("nautical mile", 1852.0),
        9035 => ("statute mile", 1609.344),
        9037 => ("Clarke's yard", 0.9143917962),
        9093 => ("statute mile", 1609.344),
        9096 => ("yard", 0.9144),
        _ => return None,
    };
    Some(LinearUnit { name: name.into(), metres })
}

/// The units GeoTIFF keys (LAS record 34735: a u16 directory) state: ProjLinearUnitsGeoKey (3076)
/// and VerticalUnitsGeoKey (4099); GTModelTypeGeoKey (1024) = 2 is a geographic system. A system
/// given only by its EPSG code (ProjectedCSTypeGeoKey) states no unit here: it reads as metres.
pub fn units_from_geotiff_keys(keys: &[u16]) -> CrsUnits {
    let mut units = CrsUnits::default();
    let Some(&count) = keys.get(3) else { return units };
    for entry in keys[4..].chunks_exact(4).take(count as usize) {
        // [key id, TIFF tag location (0: the value is inline), count, value]
        let (id, location, value) = (entry[0], entry[1], entry[3]);
        if location != 0 {
            continue;
        }
        match id {
            1024 => units.geographic = value == 2,
            3076 => units.horizontal = epsg_linear_unit(value),
            4099 => units.vertical = epsg_linear_unit(value),
            _ => {}
        }
    }
    units
}

#[cfg(test)]
mod tests {
    use super::*;

    const NEBRASKA_FT: &str = r#"COMPD_CS["NAD83(2011) / Nebraska (ftUS) + NAVD88 height (ftUS)",PROJCS["NAD83(2011) / Nebraska (ftUS)",GEOGCS["NAD83(2011)",DATUM["NAD83_National_Spatial_Reference_System_2011",SPHEROID["GRS 1980",6378137,298.257222101]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],PARAMETER["standard_parallel_1",43],PARAMETER["false_easting",1640416.6667],UNIT["US survey foot",0.304800609601219],AXIS["Easting",EAST],AXIS["Northing",NORTH]],VERT_CS["NAVD88 height (ftUS)",VERT_DATUM["North American Vertical Datum 1988",2005],UNIT["US survey foot",0.304800609601219]]]"#;

    #[test]
    fn wkt1_feet_with_a_vertical_system() {
        let u = units_from_wkt(NEBRASKA_FT);
        assert_eq!(u.horizontal.as_ref().unwrap().name, "US survey foot");
        assert!((u.metres_per_unit()[0] - 0.304800609601219).abs() < 1e-15);
        assert_eq!(u.metres_per_unit()[2], u.metres_per_unit()[0]);
        assert!(!u.geographic && !u.is_metric());
        assert_eq!(u.describe(), "US survey foot (0.304800609601219 m)");
    }

    #[test]
    fn wkt1_lambert93_in_metres_and_a_metre_height_on_feet() {
        let l93 = r#"PROJCS["RGF93 v1 / Lambert-93",GEOGCS["RGF93 v1",DATUM["x",SPHEROID["GRS 1980",6378137,298.257222101]],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],UNIT["metre",1],AXIS["Easting",EAST]]"#;
        let u = units_from_wkt(l93);
        assert!(u.is_metric() && u.horizontal.is_some());
        let mixed =
            NEBRASKA_FT.replace(r#"2005],UNIT["US survey foot",0.304800609601219]"#, r#"2005],UNIT["metre",1]"#);
        let u = units_from_wkt(&mixed);
        assert_eq!(u.metres_per_unit()[2], 1.0);
        assert!((u.metres_per_unit()[1] - 0.3048006).abs() < 1e-6);
        assert!(u.describe().ends_with("; z: metre"), "{}", u.describe());
    }

    #[test]
    fn wkt2_length_units_outside_the_base_geographic_system() {
        let w = r#"PROJCRS["NAD83 / Texas Central (ftUS)",BASEGEOGCRS["NAD83",DATUM["North American Datum 1983",ELLIPSOID["GRS 1980",6378137,298.257222101,LENGTHUNIT["metre",1]]],ANGLEUNIT["degree",0.0174532925199433]],CONVERSION["SPCS83 Texas Central zone (US Survey feet)",PARAMETER["False easting",2296583.333,LENGTHUNIT["US survey foot",0.304800609601219]]],CS[Cartesian,2],AXIS["easting (X)",east,ORDER[1],LENGTHUNIT["US survey foot",0.304800609601219]]]"#;
        let u = units_from_wkt(w);
        assert_eq!(u.horizontal.unwrap().name, "US survey foot");
        let geo = r#"GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],UNIT["degree",0.0174532925199433]]"#;
        assert!(units_from_wkt(geo).geographic);
        assert_eq!(units_from_wkt(geo).describe(), "degrees (geographic)");
        assert_eq!(units_from_wkt("garbage [\"x").describe(), "not stated (read as metres)");
    }

    #[test]
    fn geotiff_keys() {
        // Directory header (1, 1, 0, 3 keys), then projected model, US survey feet, vertical metres.
        let keys = [1, 1, 0, 3, 1024, 0, 1, 1, 3076, 0, 1, 9003, 4099, 0, 1, 9001];
        let u = units_from_geotiff_keys(&keys);
        assert!((u.metres_per_unit()[0] - 1200.0 / 3937.0).abs() < 1e-15);
        assert_eq!(u.metres_per_unit()[2], 1.0);
        assert!(!u.geographic);
        // EPSG:2154 alone (as the PDAL sample) states no unit: metres.
        assert!(units_from_geotiff_keys(&[1, 1, 0, 1, 3072, 0, 1, 2154]).is_metric());
        assert!(units_from_geotiff_keys(&[1, 1, 0, 1, 1024, 0, 1, 2]).geographic);
        // A truncated directory is read as far as it goes, never out of bounds.
        assert!(units_from_geotiff_keys(&[1, 1, 0, 9, 3076, 0, 1]).is_metric());
        assert!(units_from_geotiff_keys(&[]).is_metric());
    }
}

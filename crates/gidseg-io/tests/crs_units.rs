//! A LAS file in US survey feet (a State Plane CRS in its WKT record) reads in metres, `describe`
//! names the unit, and a prediction written as its copy keeps the file's own coordinates.

use gidseg_io::lasfile::describe;
use gidseg_io::{read_cloud, write_prediction_like};
use std::path::Path;

const NEBRASKA_FT: &str = r#"COMPD_CS["NAD83(2011) / Nebraska (ftUS) + NAVD88 height (ftUS)",PROJCS["NAD83(2011) / Nebraska (ftUS)",GEOGCS["NAD83(2011)",DATUM["NAD83_National_Spatial_Reference_System_2011",SPHEROID["GRS 1980",6378137,298.257222101]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],UNIT["US survey foot",0.304800609601219],AXIS["Easting",EAST],AXIS["Northing",NORTH]],VERT_CS["NAVD88 height (ftUS)",VERT_DATUM["North American Vertical Datum 1988",2005],UNIT["US survey foot",0.304800609601219]]]"#;
const FOOT: f64 = 0.304800609601219;

/// Points 10 ft apart along x at (x0 + 10 i, y0, z0 + i) ft, class 2, in a LAS 1.4 file with `wkt`.
fn write_las(path: &Path, wkt: Option<&str>, n: usize) -> Vec<[f64; 3]> {
    let mut b = las::Builder::from((1, 4));
    b.point_format = las::point::Format::new(6).unwrap();
    b.transforms = las::Vector {
        x: las::Transform { scale: 0.01, offset: 1_640_000.0 },
        y: las::Transform { scale: 0.01, offset: 500_000.0 },
        z: las::Transform { scale: 0.01, offset: 0.0 },
    };
    if let Some(w) = wkt {
        let mut data = w.as_bytes().to_vec();
        data.push(0);
        b.vlrs.push(las::Vlr {
            user_id: "LASF_Projection".into(),
            record_id: 2112,
            description: "OGC WKT".into(),
            data,
        });
    }
    let header = b.into_header().unwrap();
    let mut w = las::Writer::from_path(path, header).unwrap();
    let mut pts = Vec::new();
    for i in 0..n {
        let p = [1_640_416.5 + 10.0 * i as f64, 512_345.25, 1_200.0 + i as f64];
        w.write_point(las::Point {
            x: p[0],
            y: p[1],
            z: p[2],
            classification: las::point::Classification::Ground,
            gps_time: Some(0.0),
            ..Default::default()
        })
        .unwrap();
        pts.push(p);
    }
    w.close().unwrap();
    pts
}

#[test]
fn a_tile_in_feet_reads_in_metres_and_writes_back_in_feet() {
    let dir = std::env::temp_dir().join(format!("gidseg-crs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let feet = dir.join("nebraska_ft.las");
    let pts = write_las(&feet, Some(NEBRASKA_FT), 20);

    let h = describe(&feet).unwrap();
    assert_eq!(h.crs.as_deref(), Some("NAD83(2011) / Nebraska (ftUS) + NAVD88 height (ftUS)"));
    assert_eq!(h.units, format!("US survey foot ({FOOT} m)"));
    assert_eq!(h.metres_per_unit, [FOOT; 3]);

    let cloud = read_cloud(&feet).unwrap();
    assert_eq!(cloud.len(), 20);
    for (i, p) in cloud.xyz.iter().enumerate() {
        // Absolute position in metres: the origin plus the point, both scaled.
        for a in 0..3 {
            let got = cloud.origin[a] + p[a] as f64;
            assert!((got - pts[i][a] * FOOT).abs() < 2e-3, "point {i} axis {a}: {got} m vs {} ft", pts[i][a]);
        }
    }
    // 10 ft steps are 3.048 m steps.
    let step = cloud.xyz[1][0] - cloud.xyz[0][0];
    assert!((step as f64 - 10.0 * FOOT).abs() < 1e-4, "step {step}");

    // The same points without a CRS are read as metres.
    let plain = dir.join("plain.las");
    write_las(&plain, None, 20);
    let c = read_cloud(&plain).unwrap();
    assert!((c.xyz[1][0] - c.xyz[0][0] - 10.0).abs() < 1e-4);
    assert_eq!(describe(&plain).unwrap().units, "not stated (read as metres)");

    // A prediction copy keeps the coordinates in feet, bit for bit, and holds the new classes.
    let out = dir.join("pred.las");
    let labels: Vec<u32> = (0..20).map(|i| if i % 2 == 0 { 2 } else { 6 }).collect();
    write_prediction_like(&feet, &out, &labels).unwrap();
    let read = |p: &Path| las::Reader::from_path(p).unwrap().read_all().unwrap();
    let (a, b) = (read(&feet), read(&out));
    let coords = |d: &las::PointData| d.x().zip(d.y()).zip(d.z()).map(|((x, y), z)| [x, y, z]).collect::<Vec<_>>();
    assert_eq!(coords(&a), coords(&b), "the copy moved points");
    assert_eq!(b.classification().map(u32::from).collect::<Vec<_>>(), labels);
    assert_eq!(describe(&out).unwrap().units, h.units);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_geographic_tile_is_refused_with_the_reason() {
    let dir = std::env::temp_dir().join(format!("gidseg-crs-geo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let geo = dir.join("wgs84.las");
    let wkt = r#"GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],UNIT["degree",0.0174532925199433]]"#;
    write_las(&geo, Some(wkt), 3);
    let e = read_cloud(&geo).unwrap_err().to_string();
    assert!(e.contains("wgs84.las") && e.contains("geographic CRS") && e.contains("reproject"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

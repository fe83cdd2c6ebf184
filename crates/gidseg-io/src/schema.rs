//! `LabelSchema`: raw label ids, their names and colours, and the map to training classes.
//!
//! Schemas are YAML files in the layout of semantic-kitti-api's `semantic-kitti.yaml` (`labels`,
//! `color_map` in bgr, `learning_map`, `learning_map_inv`, `learning_ignore`), so a user's own
//! SemanticKITTI config loads as it is. gidseg adds three optional keys: `class_names` and
//! `class_colors` (names and bgr colours of the training classes, where they are not the name of
//! `learning_map_inv`'s raw label) and `unknown_raw: error|ignore` (what a raw id outside `labels`
//! means; default `error`). Four schemas are built in; any other name is read as a path.

use crate::error::{Error, Result};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// The class index that marks a point neither trained on nor scored.
pub const IGNORE: u16 = u16::MAX;

const BUILTIN: &[(&str, &str)] = &[
    ("semantic-kitti", include_str!("schemas/semantic-kitti.yaml")),
    ("semantic-kitti-6", include_str!("schemas/semantic-kitti-6.yaml")),
    ("semantic3d", include_str!("schemas/semantic3d.yaml")),
    ("asprs", include_str!("schemas/asprs.yaml")),
];

#[derive(Deserialize)]
struct SchemaFile {
    #[serde(default)]
    name: Option<String>,
    labels: BTreeMap<u32, String>,
    #[serde(default)]
    color_map: BTreeMap<u32, [u8; 3]>,
    learning_map: BTreeMap<u32, u32>,
    learning_map_inv: BTreeMap<u32, u32>,
    #[serde(default)]
    learning_ignore: BTreeMap<u32, serde_yaml_ng::Value>,
    #[serde(default)]
    class_names: BTreeMap<u32, String>,
    #[serde(default)]
    class_colors: BTreeMap<u32, [u8; 3]>,
    #[serde(default)]
    unknown_raw: Option<String>,
}

/// One training class: what the network predicts and the metrics score.
#[derive(Debug, Clone, PartialEq)]
pub struct Class {
    pub name: String,
    pub rgb: [u8; 3],
    /// The id in `learning_map`'s target space (SemanticKITTI's 1..19).
    pub train_id: u32,
    /// The raw id a prediction of this class is written as (`learning_map_inv`).
    pub raw_id: u32,
}

#[derive(Debug, Clone)]
pub struct LabelSchema {
    pub name: String,
    /// Raw id -> (name, rgb).
    raw: BTreeMap<u32, (String, [u8; 3])>,
    /// Raw id -> class index, or [`IGNORE`].
    raw_to_class: BTreeMap<u32, u16>,
    classes: Vec<Class>,
    unknown_is_ignored: bool,
    /// True where the file names its training classes itself (`class_names`): categories that group
    /// raw labels under new names, as semantic-kitti-6's "ground".
    defines_categories: bool,
}

fn bgr_to_rgb(c: [u8; 3]) -> [u8; 3] {
    [c[2], c[1], c[0]]
}

fn as_bool(v: &serde_yaml_ng::Value) -> Option<bool> {
    match v {
        serde_yaml_ng::Value::Bool(b) => Some(*b),
        serde_yaml_ng::Value::String(s) => match s.to_lowercase().as_str() {
            "true" | "yes" => Some(true),
            "false" | "no" => Some(false),
            _ => None,
        },
        _ => None,
    }
}

impl LabelSchema {
    pub fn builtin_names() -> Vec<&'static str> {
        BUILTIN.iter().map(|(n, _)| *n).collect()
    }

    /// A built-in schema by name, or else a schema file at that path.
    pub fn load(name_or_path: &str) -> Result<Self> {
        if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(name_or_path, text);
        }
        let path = Path::new(name_or_path);
        if path.exists() {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
            return Self::parse(name_or_path, &text);
        }
        Err(Error::schema(
            name_or_path,
            format!("no such built-in schema or file (built-in: {})", Self::builtin_names().join(", ")),
        ))
    }

    /// Parses schema YAML; `origin` names it in errors.
    pub fn parse(origin: &str, text: &str) -> Result<Self> {
        let f: SchemaFile = serde_yaml_ng::from_str(text).map_err(|e| Error::schema(origin, e.to_string()))?;
        let mut ignored_train = std::collections::BTreeSet::new();
        for (id, v) in &f.learning_ignore {
            match as_bool(v) {
                Some(true) => {
                    ignored_train.insert(*id);
                }
                Some(false) => {}
                None => return Err(Error::schema(origin, format!("learning_ignore {id}: expected true or false"))),
            }
        }
        let raw: BTreeMap<u32, (String, [u8; 3])> = f
            .labels
            .iter()
            .map(|(id, name)| (*id, (name.clone(), f.color_map.get(id).map(|c| bgr_to_rgb(*c)).unwrap_or([0, 0, 0]))))
            .collect();
        let mut train_ids: Vec<u32> = f.learning_map.values().copied().collect();
        train_ids.extend(f.learning_map_inv.keys().copied());
        train_ids.sort_unstable();
        train_ids.dedup();
        train_ids.retain(|t| !ignored_train.contains(t));
        let mut classes = Vec::with_capacity(train_ids.len());
        for &t in &train_ids {
            let raw_id = *f
                .learning_map_inv
                .get(&t)
                .ok_or_else(|| Error::schema(origin, format!("training class {t} has no entry in learning_map_inv")))?;
            let raw_entry = raw.get(&raw_id);
            let name = f
                .class_names
                .get(&t)
                .cloned()
                .or_else(|| raw_entry.map(|r| r.0.clone()))
                .ok_or_else(|| Error::schema(origin, format!("training class {t}: raw id {raw_id} has no name")))?;
            let rgb = f.class_colors.get(&t).map(|c| bgr_to_rgb(*c)).or(raw_entry.map(|r| r.1)).unwrap_or([0, 0, 0]);
            classes.push(Class { name, rgb, train_id: t, raw_id });
        }
        if classes.is_empty() {
            return Err(Error::schema(origin, "no training classes (all are ignored)"));
        }
        let mut raw_to_class = BTreeMap::new();
        for (&r, &t) in &f.learning_map {
            if !raw.contains_key(&r) {
                return Err(Error::schema(origin, format!("learning_map names raw id {r}, which `labels` lacks")));
            }
            let c = train_ids.iter().position(|&x| x == t).map(|p| p as u16).unwrap_or(IGNORE);
            raw_to_class.insert(r, c);
        }
        if let Some(r) = raw.keys().find(|r| !raw_to_class.contains_key(r)) {
            return Err(Error::schema(origin, format!("raw id {r} has no entry in learning_map")));
        }
        let unknown_is_ignored = match f.unknown_raw.as_deref() {
            None | Some("error") => false,
            Some("ignore") => true,
            Some(other) => {
                return Err(Error::schema(origin, format!("unknown_raw must be `error` or `ignore`, not `{other}`")));
            }
        };
        Ok(LabelSchema {
            defines_categories: !f.class_names.is_empty(),
            name: f.name.unwrap_or_else(|| origin.to_string()),
            raw,
            raw_to_class,
            classes,
            unknown_is_ignored,
        })
    }

    /// Whether the training classes are categories with names of their own (see the field).
    pub fn defines_categories(&self) -> bool {
        self.defines_categories
    }

    pub fn num_classes(&self) -> usize {
        self.classes.len()
    }

    pub fn classes(&self) -> &[Class] {
        &self.classes
    }

    pub fn class_names(&self) -> Vec<&str> {
        self.classes.iter().map(|c| c.name.as_str()).collect()
    }

    /// The name of a raw id (its semantic part), or `class N` for an id outside `labels`.
    pub fn raw_name(&self, raw: u32) -> String {
        let s = crate::semantic_id(raw);
        self.raw.get(&s).map(|r| r.0.clone()).unwrap_or_else(|| format!("class {s}"))
    }

    pub fn raw_rgb(&self, raw: u32) -> [u8; 3] {
        self.raw.get(&crate::semantic_id(raw)).map(|r| r.1).unwrap_or([0, 0, 0])
    }

    /// The class index of a raw label (semantic part only), [`IGNORE`] for ignored classes, or
    /// `None` for an id the schema does not know (unless the schema ignores unknown ids).
    pub fn class_of(&self, raw: u32) -> Option<u16> {
        match self.raw_to_class.get(&crate::semantic_id(raw)) {
            Some(c) => Some(*c),
            None if self.unknown_is_ignored => Some(IGNORE),
            None => None,
        }
    }

    /// Maps a whole label array; an unknown raw id is an error naming the file and the point index.
    pub fn map_labels(&self, path: &Path, labels: &[u32]) -> Result<Vec<u16>> {
        labels
            .iter()
            .enumerate()
            .map(|(i, &l)| {
                self.class_of(l).ok_or_else(|| {
                    Error::labels(
                        path,
                        format!("point {i}: label id {} is not in schema {}", crate::semantic_id(l), self.name),
                    )
                })
            })
            .collect()
    }

    /// The raw id a predicted class is written as (through `learning_map_inv`).
    pub fn raw_of_class(&self, class: u16) -> u32 {
        self.classes[class as usize].raw_id
    }

    /// Every raw id the schema names, in order.
    pub fn raw_ids(&self) -> impl Iterator<Item = u32> + '_ {
        self.raw.keys().copied()
    }

    /// Whether this schema's predictions read true in `target`'s id space: every raw id its classes
    /// are written as names the same label there (semantic-kitti-6 writes SemanticKITTI ids, which
    /// semantic-kitti reads; it does not write ASPRS codes).
    pub fn writes_into(&self, target: &LabelSchema) -> bool {
        self.name == target.name
            || self
                .classes
                .iter()
                .all(|c| target.raw.get(&c.raw_id).is_some_and(|t| self.raw.get(&c.raw_id).is_some_and(|r| r.0 == t.0)))
    }

    /// The raw id of `target` each of this schema's classes is written as when mapped by name: a
    /// target class of the same name (its `learning_map_inv` id), else a target label named as the
    /// class or as the raw label the class is written as; `None` where nothing matches.
    pub fn map_into(&self, target: &LabelSchema) -> Vec<Option<u32>> {
        let same = |a: &str, b: &str| a.eq_ignore_ascii_case(b);
        self.classes
            .iter()
            .map(|c| {
                let own_raw = self.raw.get(&c.raw_id).map(|r| r.0.as_str()).unwrap_or(&c.name);
                target.classes.iter().find(|t| same(&t.name, &c.name)).map(|t| t.raw_id).or_else(|| {
                    target.raw.iter().find(|(_, (n, _))| same(n, &c.name) || same(n, own_raw)).map(|(&id, _)| id)
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_schema_writes_into_the_id_spaces_that_name_its_ids_alike() {
        let load = |n: &str| LabelSchema::load(n).unwrap();
        let (kitti, kitti6, asprs, s3d) =
            (load("semantic-kitti"), load("semantic-kitti-6"), load("asprs"), load("semantic3d"));
        assert!(kitti6.writes_into(&kitti) && kitti.writes_into(&kitti) && asprs.writes_into(&asprs));
        assert!(!kitti6.writes_into(&asprs), "40 road, 50 building... are no ASPRS codes");
        assert!(!asprs.writes_into(&kitti), "ASPRS 2 ground, 6 building are no SemanticKITTI ids");
        assert!(!s3d.writes_into(&kitti) && !kitti.writes_into(&s3d));
        // By name: semantic-kitti-6's ground becomes ASPRS 2 ground, structure (written as 50
        // building) ASPRS 6 building; vehicle, nature, human and object have no ASPRS name.
        assert_eq!(kitti6.class_names(), ["ground", "structure", "vehicle", "nature", "human", "object"]);
        assert_eq!(kitti6.map_into(&asprs), [Some(2), Some(6), None, None, None, None]);
        // ASPRS into SemanticKITTI: building -> 50 building, ground -> none of SemanticKITTI's ids.
        let names = asprs.class_names();
        let to_kitti = asprs.map_into(&kitti);
        assert_eq!(to_kitti[names.iter().position(|n| *n == "building").unwrap()], Some(50));
        assert_eq!(to_kitti[names.iter().position(|n| *n == "ground").unwrap()], None);
        // Into itself, every class maps to its own raw id.
        assert_eq!(kitti6.map_into(&kitti6), kitti6.classes().iter().map(|c| Some(c.raw_id)).collect::<Vec<_>>());
    }

    #[test]
    fn builtins_load_with_expected_class_counts() {
        let expect = [("semantic-kitti", 19), ("semantic-kitti-6", 6), ("semantic3d", 8), ("asprs", 7)];
        for (name, n) in expect {
            let s = LabelSchema::load(name).unwrap();
            assert_eq!(s.num_classes(), n, "{name}");
        }
    }

    #[test]
    fn semantic_kitti_maps_as_the_official_learning_map() {
        let s = LabelSchema::load("semantic-kitti").unwrap();
        assert_eq!(s.class_names()[0], "car");
        assert_eq!(s.class_names()[18], "traffic-sign");
        assert_eq!(s.class_of(0), Some(IGNORE));
        assert_eq!(s.class_of(52), Some(IGNORE));
        assert_eq!(s.class_of(252), s.class_of(10));
        assert_eq!(s.class_of(crate::pack_label(40, 9)), Some(8)); // road, instance bits masked
        assert_eq!(s.class_of(7), None);
        assert_eq!(s.raw_of_class(8), 40);
        assert_eq!(s.classes()[0].rgb, [100, 150, 245]); // bgr [245,150,100] in the yaml
    }

    #[test]
    fn six_categories_group_the_raw_classes() {
        let s = LabelSchema::load("semantic-kitti-6").unwrap();
        assert_eq!(s.class_names(), vec!["ground", "structure", "vehicle", "nature", "human", "object"]);
        for (raw, class) in [(40, 0), (60, 0), (49, 0), (52, 1), (259, 2), (255, 4), (254, 4), (99, 5), (72, 3)] {
            assert_eq!(s.class_of(raw), Some(class), "raw {raw}");
        }
        assert_eq!(s.class_of(1), Some(IGNORE));
        assert_eq!(s.raw_of_class(2), 10);
    }

    #[test]
    fn asprs_ignores_unknown_codes_and_noise() {
        let s = LabelSchema::load("asprs").unwrap();
        assert_eq!(s.class_of(6), Some(4));
        assert_eq!(s.class_of(7), Some(IGNORE));
        assert_eq!(s.class_of(31), Some(IGNORE));
        assert_eq!(s.raw_name(31), "class 31");
        assert_eq!(s.raw_of_class(6), 17);
    }

    #[test]
    fn unknown_label_is_an_error_with_point_index() {
        let s = LabelSchema::load("semantic-kitti").unwrap();
        let err = s.map_labels(Path::new("a.label"), &[40, 40, 7]).unwrap_err().to_string();
        assert!(err.contains("a.label") && err.contains("point 2") && err.contains("label id 7"), "{err}");
    }

    #[test]
    fn bad_schema_files_are_clear_errors() {
        assert!(LabelSchema::load("no-such-schema").unwrap_err().to_string().contains("built-in"));
        let missing_inv =
            "labels: {0: a, 1: b}\nlearning_map: {0: 0, 1: 1}\nlearning_map_inv: {0: 0}\nlearning_ignore: {0: true}";
        assert!(LabelSchema::parse("t", missing_inv).unwrap_err().to_string().contains("learning_map_inv"));
        assert!(LabelSchema::parse("t", "labels: [").is_err());
    }
}

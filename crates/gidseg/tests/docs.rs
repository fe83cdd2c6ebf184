//! Docs that cannot drift: every `gidseg` command line that README.md and docs/*.md show names a
//! subcommand and flags the binary's `--help` has, and every `configs/*.toml` they name exists and
//! loads as a run config.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

/// README.md and every docs/*.md, with their text.
fn documents() -> Vec<(PathBuf, String)> {
    let root = workspace();
    let mut paths = vec![root.join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    paths.extend(docs);
    paths.into_iter().map(|p| (p.clone(), std::fs::read_to_string(&p).unwrap())).collect()
}

/// The code of a markdown text: the lines of fenced blocks (backslash continuations joined) and
/// every inline `code` span, each with its line number.
fn code_spans(text: &str) -> Vec<(usize, String)> {
    let mut spans = Vec::new();
    let mut fenced = false;
    let mut pending: Option<(usize, String)> = None;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            let (start, mut joined) = pending.take().unwrap_or((n, String::new()));
            let body = line.trim_end();
            if let Some(head) = body.strip_suffix('\\') {
                joined.push_str(head);
                joined.push(' ');
                pending = Some((start, joined));
            } else {
                joined.push_str(body);
                spans.push((start, joined));
            }
            continue;
        }
        let mut parts = line.split('`');
        parts.next();
        while let (Some(code), Some(_)) = (parts.next(), parts.next()) {
            spans.push((n, code.to_string()));
        }
    }
    spans
}

/// A command line of the binary a document shows: the subcommand path (each level possibly a set
/// of alternatives, `curves|confusion`) and the long flags after it.
#[derive(Debug, PartialEq)]
struct Shown {
    line: usize,
    path: Vec<Vec<String>>,
    flags: Vec<String>,
}

/// Every `gidseg ...` command in a piece of code. A command ends at a shell separator (`;`, `&&`,
/// a spaced `|`, a redirection) or a closing parenthesis.
fn commands_in(line: usize, code: &str) -> Vec<Shown> {
    let mut found = Vec::new();
    let mut rest = code;
    while let Some(at) = rest.find("gidseg") {
        let before = rest[..at].chars().next_back();
        let after = &rest[at + "gidseg".len()..];
        rest = after;
        // `gidseg` as a word of its own: not `gidseg-geom`, `gidseg-demo/` or `crates/gidseg`.
        if before.is_some_and(|c| c.is_alphanumeric() || "-_./".contains(c)) {
            continue;
        }
        if !after.starts_with(char::is_whitespace) {
            continue;
        }
        let mut end = after.len();
        for sep in [" | ", ";", "&&", " > ", " 2>", " >>", ")", "`"] {
            if let Some(i) = after.find(sep) {
                end = end.min(i);
            }
        }
        let mut path = Vec::new();
        let mut flags = Vec::new();
        for token in after[..end].split_whitespace() {
            let token = token.trim_matches(|c: char| c == '[' || c == ']' || c == ',' || c == '.' || c == ':');
            if let Some(flag) = token.strip_prefix("--") {
                let name: String =
                    flag.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '-').collect::<String>();
                let name = name.trim_end_matches('-').to_string();
                if !name.is_empty() {
                    flags.push(name);
                }
            } else if flags.is_empty()
                && path.len() < 2
                && !token.is_empty()
                && token.split('|').all(|w| !w.is_empty() && w.chars().all(|c| c.is_ascii_lowercase() || c == '-'))
            {
                path.push(token.split('|').map(str::to_string).collect());
            } else if flags.is_empty() && path.len() < 2 {
                // A positional argument (a path) ends the subcommand path.
                path.push(Vec::new());
            }
        }
        path.retain(|alternatives| !alternatives.is_empty());
        found.push(Shown { line, path, flags });
    }
    found
}

/// `gidseg ARGS --help`, cached: `None` where the binary rejects that subcommand path.
struct Help {
    cache: BTreeMap<Vec<String>, Option<String>>,
}

impl Help {
    fn get(&mut self, path: &[String]) -> Option<String> {
        self.cache
            .entry(path.to_vec())
            .or_insert_with(|| {
                let out = Command::new(env!("CARGO_BIN_EXE_gidseg")).args(path).arg("--help").output().unwrap();
                out.status.success().then(|| String::from_utf8_lossy(&out.stdout).into_owned())
            })
            .clone()
    }

    /// Whether `path` names subcommands of its own (its help has a "Commands:" list).
    fn has_subcommands(&mut self, path: &[String]) -> bool {
        self.get(path).is_some_and(|h| h.contains("\nCommands:"))
    }
}

/// What is wrong with one shown command, if anything.
fn check(shown: &Shown, help: &mut Help) -> Vec<String> {
    let mut problems = Vec::new();
    // Expand the alternatives of each level, keeping only levels the binary has as subcommands.
    let mut paths: Vec<Vec<String>> = vec![Vec::new()];
    for level in &shown.path {
        let mut next = Vec::new();
        for p in &paths {
            if !help.has_subcommands(p) {
                next.push(p.clone());
                continue;
            }
            for alt in level {
                let mut q = p.clone();
                q.push(alt.clone());
                if help.get(&q).is_none() {
                    problems.push(format!("`gidseg {}`: no such subcommand", q.join(" ")));
                } else {
                    next.push(q);
                }
            }
        }
        paths = next;
    }
    for p in &paths {
        let Some(text) = help.get(p) else { continue };
        for flag in &shown.flags {
            let word = format!("--{flag}");
            let known = text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-')).any(|w| w == word);
            if !known {
                problems.push(format!("`gidseg {}`: no flag {word}", p.join(" ")));
            }
        }
    }
    problems
}

fn problems_of(name: &str, text: &str, help: &mut Help) -> Vec<String> {
    let mut problems = Vec::new();
    for (line, code) in code_spans(text) {
        for shown in commands_in(line, &code) {
            for p in check(&shown, help) {
                problems.push(format!("{name}:{}: {p}", shown.line));
            }
        }
    }
    problems
}

#[test]
fn every_command_line_in_the_docs_exists_in_the_binary() {
    let mut help = Help { cache: BTreeMap::new() };
    let mut problems = Vec::new();
    let mut commands = 0;
    for (path, text) in documents() {
        let name = path.strip_prefix(workspace()).unwrap().display().to_string();
        commands += code_spans(&text).iter().map(|(l, c)| commands_in(*l, c).len()).sum::<usize>();
        problems.extend(problems_of(&name, &text, &mut help));
    }
    assert!(commands > 50, "found only {commands} gidseg command lines in the docs: is the parser broken?");
    assert!(problems.is_empty(), "the docs show what the binary lacks:\n{}", problems.join("\n"));
}

#[test]
fn the_checker_catches_a_missing_flag_and_a_missing_subcommand() {
    let mut help = Help { cache: BTreeMap::new() };
    let text = "Run `gidseg predict --checkpoint C --no-such-flag` or\n\n```bash\ngidseg plot curves|nonsense \
                --run R\ngidseg train --config X \\\n    --resume --epochs-typo 3\ngidseg frobnicate --x\n```\n";
    let problems = problems_of("t.md", text, &mut help);
    assert_eq!(
        problems,
        [
            "t.md:1: `gidseg predict`: no flag --no-such-flag",
            "t.md:4: `gidseg plot nonsense`: no such subcommand",
            "t.md:5: `gidseg train`: no flag --epochs-typo",
            "t.md:7: `gidseg frobnicate`: no such subcommand",
        ]
    );
    // The same commands, correct, pass.
    let good = "`gidseg predict --checkpoint C --passes 4`, `gidseg plot curves|confusion --out F`, \
                `gidseg bench preprocess --scan S`, `gidseg --version`";
    assert_eq!(problems_of("g.md", good, &mut help), Vec::<String>::new());
}

#[test]
fn every_config_the_docs_name_exists_and_loads() {
    let root = workspace();
    let mut named = BTreeSet::new();
    for (_, text) in documents() {
        let mut rest = text.as_str();
        while let Some(at) = rest.find("configs/") {
            let tail = &rest[at..];
            let len = tail.find(|c: char| !(c.is_ascii_alphanumeric() || "/._-".contains(c))).unwrap_or(tail.len());
            let name = tail[..len].trim_end_matches('.');
            if name.ends_with(".toml") {
                named.insert(name.to_string());
            }
            rest = &tail[len.max(1)..];
        }
    }
    assert!(named.len() >= 5, "the docs name only {named:?}");
    for name in &named {
        let path = root.join(name);
        assert!(path.is_file(), "the docs name {name}, which does not exist");
        if !name.starts_with("configs/variants/") {
            gidseg_model::run::RunConfig::load(&path).unwrap_or_else(|e| panic!("{name} does not load: {e}"));
        }
    }
    // And every shipped config loads, named in the docs or not; every variants file's rows apply
    // to every run config, but rows of range-image networks only to one with `[preprocess.range]`
    // (training refuses them elsewhere), which at least one shipped config has.
    // Each config with its text and whether it has a range view.
    let configs: Vec<_> = std::fs::read_dir(root.join("configs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .map(|path| {
            let config = gidseg_model::run::RunConfig::load(&path)
                .unwrap_or_else(|e| panic!("{} does not load: {e}", path.display()));
            let text = std::fs::read_to_string(&path).unwrap();
            (path, text, config.preprocess.range.is_some())
        })
        .collect();
    let variants: Vec<_> =
        std::fs::read_dir(root.join("configs/variants")).unwrap().map(|e| e.unwrap().path()).collect();
    assert!(!variants.is_empty());
    for v in &variants {
        let text = std::fs::read_to_string(v).unwrap();
        let rows: toml::Value = toml::from_str(&text).unwrap();
        let range_rows = rows["variant"].as_array().unwrap().iter().any(|row| {
            row.get("set")
                .and_then(|s| s.get("model.model"))
                .is_some_and(|m| m.clone().try_into::<gidseg_model::config::ModelKind>().is_ok_and(|k| k.is_range()))
        });
        let mut applied = 0;
        for (base, base_text, has_range) in &configs {
            if range_rows && !has_range {
                continue;
            }
            gidseg_model::run::variant_configs(base, base_text, v, &text).unwrap_or_else(|e| panic!("{e}"));
            applied += 1;
        }
        assert!(applied > 0, "{} applies to no shipped config", v.display());
    }
}

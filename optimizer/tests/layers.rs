//! The optimizer's layers import only downwards: runs -> algos -> qd ->
//! eval -> learn -> policy -> nn. A module may use its own layer and those
//! below it; an upward `use crate::...` fails this test, named by file and
//! line. Test code (`tests.rs` and `*_tests.rs`, `#[cfg(test)] mod`s,
//! `testing.rs`) may build its fixtures from any layer, and the `ccqd`
//! binary sits above them all.

use std::path::{Path, PathBuf};

/// The layers, lowest first.
const LAYERS: [&str; 7] = ["nn", "policy", "learn", "eval", "qd", "algos", "runs"];

fn rank(layer: &str) -> Option<usize> {
    LAYERS.iter().position(|l| *l == layer)
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The lines of a source file that are not test code or comments,
/// numbered from 1. A `#[cfg(test)] mod x { ... }` is skipped to its
/// closing brace, wherever it is in the file.
fn code_lines(text: &str) -> Vec<(usize, &str)> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let opens_test_module = lines[i].trim() == "#[cfg(test)]"
            && lines.get(i + 1).is_some_and(|l| {
                let l = l.trim();
                (l.starts_with("mod ") || l.starts_with("pub mod ")) && l.ends_with('{')
            });
        if opens_test_module {
            let mut depth = 0i64;
            i += 1;
            while i < lines.len() {
                depth += lines[i].matches('{').count() as i64;
                depth -= lines[i].matches('}').count() as i64;
                i += 1;
                if depth <= 0 {
                    break;
                }
            }
            continue;
        }
        if !lines[i].trim_start().starts_with("//") {
            out.push((i + 1, lines[i]));
        }
        i += 1;
    }
    out
}

/// The crate-level names a line's paths reach, from a file of module
/// path `module` (`["qd", "mapelites"]`): `crate::x`, each name of
/// `crate::{x, y}`, and `super::` paths that climb to the crate root.
fn named_layers(line: &str, module: &[&str]) -> Vec<String> {
    let ident_end = |s: &str| {
        s.find(|c: char| !(c.is_alphanumeric() || c == '_'))
            .unwrap_or(s.len())
    };
    let mut names = Vec::new();
    for (at, m) in line.match_indices("crate::") {
        if line[..at].ends_with(|c: char| c.is_alphanumeric() || c == '_') {
            continue; // `ccqd_crate::` or the like
        }
        let rest = &line[at + m.len()..];
        if let Some(list) = rest.strip_prefix('{') {
            let list = &list[..list.find('}').unwrap_or(list.len())];
            for item in list.split(',') {
                let item = item.trim();
                if !item.is_empty() {
                    names.push(item[..ident_end(item)].to_string());
                }
            }
        } else {
            names.push(rest[..ident_end(rest)].to_string());
        }
    }
    for (at, _) in line.match_indices("super::") {
        if line[..at].ends_with("super::")
            || line[..at].ends_with(|c: char| c.is_alphanumeric() || c == '_')
        {
            continue; // counted from the first `super::` of the chain
        }
        let mut rest = &line[at..];
        let mut up = 0;
        while let Some(r) = rest.strip_prefix("super::") {
            up += 1;
            rest = r;
        }
        if up >= module.len() {
            names.push(rest[..ident_end(rest)].to_string());
        }
    }
    names
}

/// A source file's module path: `qd/mapelites.rs` is `["qd", "mapelites"]`,
/// `qd/mod.rs` is `["qd"]`.
fn module_path(rel: &Path) -> Vec<&str> {
    let mut parts: Vec<&str> = rel
        .iter()
        .map(|c| c.to_str().unwrap().trim_end_matches(".rs"))
        .collect();
    if parts.last() == Some(&"mod") {
        parts.pop();
    }
    parts
}

#[test]
fn imports_go_only_downwards() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    files.sort();
    let mut upward = Vec::new();
    let mut checked = 0;
    for file in &files {
        let rel = file.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_str()
            .unwrap();
        let Some(own) = rank(top) else {
            // lib.rs, testing.rs and the binary.
            continue;
        };
        if rel
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n == "tests.rs" || n.ends_with("_tests.rs"))
        {
            continue;
        }
        checked += 1;
        let text = std::fs::read_to_string(file).unwrap();
        let module = module_path(rel);
        for (n, line) in code_lines(&text) {
            for layer in named_layers(line, &module) {
                match rank(&layer) {
                    Some(r) if r > own => upward.push(format!(
                        "{}:{n}: the {top} layer uses the {layer} layer above it: {}",
                        rel.display(),
                        line.trim()
                    )),
                    Some(_) => {}
                    None => upward.push(format!(
                        "{}:{n}: crate::{layer} is in no layer: {}",
                        rel.display(),
                        line.trim()
                    )),
                }
            }
        }
    }
    assert!(
        checked > 40,
        "only {checked} files checked: is src/ laid out by layer?"
    );
    assert!(
        upward.is_empty(),
        "{} upward imports:\n{}",
        upward.len(),
        upward.join("\n")
    );
}

#[test]
fn the_checker_sees_upward_paths_and_ignores_tests_and_comments() {
    let text = "use crate::qd::archive::Archive;\n// crate::runs in a comment\nfn f() { crate::runs::config::resolve(); }\n#[cfg(test)]\nmod tests {\n    use crate::runs::config;\n    fn g() { if true { } }\n}\nuse crate::{eval, algos::Algo};\nuse super::runs::run;\nuse super::archive::Archive;\n";
    let module = ["qd"];
    let named: Vec<(usize, Vec<String>)> = code_lines(text)
        .into_iter()
        .map(|(n, l)| (n, named_layers(l, &module)))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    assert_eq!(
        named,
        vec![
            (1, s(&["qd"])),
            (3, s(&["runs"])),
            (9, s(&["eval", "algos"])),
            (10, s(&["runs"])),
            (11, s(&["archive"])),
        ]
    );
    // From a deeper module, one `super::` stays inside its layer.
    assert!(named_layers("use super::archive::Archive;", &["qd", "mapelites"]).is_empty());
    assert_eq!(
        named_layers("use super::super::runs::x;", &["qd", "mapelites"]),
        s(&["runs"])
    );
    assert_eq!(
        module_path(Path::new("qd/mod.rs")),
        vec!["qd"],
        "a folder's mod.rs is the folder's module"
    );
}

//! The optimizer's layers import only downwards: runs -> algos -> qd ->
//! eval -> learn -> policy -> nn. A module may use its own layer and those
//! below it; an upward `use crate::...` fails this test, named by file and
//! line. Test code (`tests.rs`, `#[cfg(test)] mod`s, `testing.rs`) may build its
//! fixtures from any layer, and the `ccqd` binary sits above them all.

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

/// The lines of a source file that are not test code or comments, numbered from 1.
fn code_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let mut lines: Vec<&str> = text.lines().collect();
    // Unit-test modules end the file they are in.
    if let Some(at) = lines
        .windows(2)
        .position(|w| w[0].trim() == "#[cfg(test)]" && w[1].trim().starts_with("mod "))
    {
        lines.truncate(at);
    }
    lines
        .into_iter()
        .enumerate()
        .map(|(i, l)| (i + 1, l))
        .filter(|(_, l)| !l.trim_start().starts_with("//"))
}

/// The layers a line names as `crate::<layer>`.
fn named_layers(line: &str) -> Vec<&str> {
    line.match_indices("crate::")
        .filter(|(at, _)| {
            // `crate::` itself, not `ccqd_crate::` or the like.
            !line[..*at].ends_with(|c: char| c.is_alphanumeric() || c == '_')
        })
        .map(|(at, m)| {
            let rest = &line[at + m.len()..];
            let end = rest
                .find(|c: char| !(c.is_alphanumeric() || c == '_'))
                .unwrap_or(rest.len());
            &rest[..end]
        })
        .collect()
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
        if rel.file_name().is_some_and(|n| n == "tests.rs") {
            continue;
        }
        checked += 1;
        let text = std::fs::read_to_string(file).unwrap();
        for (n, line) in code_lines(&text) {
            for layer in named_layers(line) {
                match rank(layer) {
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
fn the_checker_sees_an_upward_import_and_ignores_tests_and_comments() {
    let text = "use crate::qd::archive::Archive;\n// crate::runs in a comment\nfn f() { crate::runs::config::resolve(); }\n#[cfg(test)]\nmod tests {\n    use crate::runs::config;\n}\n";
    let named: Vec<(usize, Vec<&str>)> = code_lines(text)
        .map(|(n, l)| (n, named_layers(l)))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    assert_eq!(named, vec![(1, vec!["qd"]), (3, vec!["runs"])]);
}

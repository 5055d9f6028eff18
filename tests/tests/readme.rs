//! The shell blocks of the Rust-side READMEs and of docs/, checked as
//! written: every command in a ```sh block must be one this checkout
//! accepts (docs/deployment.md's blocks are run for real instead, by
//! tests/tests/deploy/guide.rs). Then the references that docs/ keeps by
//! hand, checked against the code: docs/configuration.md against the
//! presets' RunConfig, and docs/own-simulator.md's task-file fields against
//! envserver/src/taskdef.rs.
//!
//! Most of them are long jobs (a 20-minute study, `make test` itself), so
//! they are not run here; instead each one is checked as far as it can be
//! without running it:
//! * `ccqd ...` and `ccqd-envserver ...` (bare or under `target/*/`) are run
//!   with `--help` appended: clap parses every subcommand, flag and value
//!   before it prints the help, so a renamed flag or a bad value fails;
//!   files they name (`--model`, `--task`, `--config` with a path in the
//!   repository) must exist;
//! * `make T`: T is a target of the Makefile;
//! * `scripts/X`: an executable script of the repository;
//! * `cargo bench|run|test -p P --bench|--example|--test N`: P has that
//!   bench, example or test; `cargo test -p P --lib ...`: P has a library;
//!   `cargo install --path P`: P is a crate;
//! * `export VAR=value`: an assignment, nothing run;
//! * `python F.py ...`: F.py is a script of the repository (the Python
//!   suite runs clients/python's examples themselves).
//!
//! Any other command fails the test until this file learns what it is.
//! clients/python/README.md is run block by block by the Python suite
//! (clients/python/tests/test_readme.py).

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The READMEs whose shell blocks this test checks, besides every page of
/// docs/ but those in [`RUN_ELSEWHERE`].
const READMES: &[&str] = &[
    "README.md",
    "CONTRIBUTING.md",
    "envserver/tasks/README.md",
    "envserver/assets/README.md",
    "optimizer/testdata/README.md",
    "tests/golden/README.md",
];

/// Pages of docs/ whose blocks another test runs for real.
const RUN_ELSEWHERE: &[(&str, &str)] = &[(
    "docs/deployment.md",
    "tests/tests/deploy/guide.rs runs every block from the release bundle",
)];

/// Every file whose shell blocks this test checks.
fn documents() -> Vec<String> {
    let mut docs: Vec<String> = READMES.iter().map(|s| s.to_string()).collect();
    let mut pages: Vec<String> = std::fs::read_dir(root().join("docs"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| format!("docs/{}", e.file_name().to_string_lossy()))
        .filter(|p| p.ends_with(".md") && !RUN_ELSEWHERE.iter().any(|(r, _)| r == p))
        .collect();
    pages.sort();
    docs.extend(pages);
    docs
}

/// (file, line number, line) of every line in a ```sh block.
fn sh_lines(file: &str) -> Vec<(String, usize, String)> {
    let text = std::fs::read_to_string(root().join(file)).unwrap();
    let mut out = Vec::new();
    let mut in_sh = false;
    let mut in_other = false;
    for (i, line) in text.lines().enumerate() {
        let t = line.trim_start();
        if let Some(lang) = t.strip_prefix("```") {
            if in_sh || in_other {
                (in_sh, in_other) = (false, false);
            } else if lang.trim() == "sh" || lang.trim() == "bash" {
                in_sh = true;
            } else {
                in_other = true;
            }
            continue;
        }
        if in_sh && !t.is_empty() && !t.starts_with('#') {
            out.push((file.to_string(), i + 1, line.to_string()));
        }
    }
    out
}

/// Shell words of one command (quotes and backslashes as a shell takes them).
fn words(command: &str) -> Vec<String> {
    let (mut out, mut cur, mut quote, mut any) = (Vec::new(), String::new(), None, false);
    let mut chars = command.chars();
    while let Some(c) = chars.next() {
        match (quote, c) {
            (None, '\'' | '"') => (quote, any) = (Some(c), true),
            (Some(q), c) if c == q => quote = None,
            (None, '\\') => cur.extend(chars.next()),
            (None, c) if c.is_whitespace() => {
                if any || !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
                any = false;
            }
            (_, c) => cur.push(c),
        }
    }
    if any || !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// The commands of one line: comments dropped, split at `;` and `&&`.
fn commands(line: &str) -> Vec<Vec<String>> {
    let code = match line.find(" #") {
        Some(i) => &line[..i],
        None => line,
    };
    code.split("&&")
        .flat_map(|c| c.split(';'))
        .map(words)
        .filter(|w| !w.is_empty())
        .collect()
}

fn binary(name: &str) -> PathBuf {
    let dir = ccqd_optimizer::eval::envproc::envserver_binary()
        .expect("ccqd-envserver built")
        .parent()
        .unwrap()
        .to_path_buf();
    dir.join(name)
}

/// Why `argv` is not a command this checkout accepts, or `None`.
fn problem(argv: &[String]) -> Option<String> {
    // Leading VAR=value assignments.
    let argv: Vec<&str> = argv
        .iter()
        .map(String::as_str)
        .skip_while(|w| w.contains('=') && !w.starts_with('-'))
        .collect();
    let (program, args) = argv.split_first()?;
    let name = program.rsplit('/').next().unwrap();
    match name {
        // Only assignments (e.g. PATH), each to a value without a command in it.
        "export" => args
            .iter()
            .find(|a| !a.contains('=') || a.contains("$(") || a.contains('`'))
            .map(|a| format!("export {a}: only VAR=value assignments are checked")),
        "ccqd" | "ccqd-envserver" => {
            let out = std::process::Command::new(binary(name))
                .args(args)
                .arg("--help")
                .output()
                .unwrap();
            if !out.status.success() {
                return Some(format!(
                    "{name} rejects it: {}",
                    String::from_utf8_lossy(&out.stderr).trim()
                ));
            }
            for pair in args.windows(2) {
                let looks_local = pair[1].contains('/') && !pair[1].starts_with("tcp/");
                if matches!(pair[0], "--model" | "--task" | "--config")
                    && looks_local
                    && !root().join(pair[1]).exists()
                {
                    return Some(format!("{} {}: no such file", pair[0], pair[1]));
                }
            }
            None
        }
        "make" => {
            let makefile = std::fs::read_to_string(root().join("Makefile")).unwrap();
            args.iter()
                .find(|t| !makefile.lines().any(|l| l.starts_with(&format!("{t}:"))))
                .map(|t| format!("the Makefile has no target {t}"))
        }
        _ if program.starts_with("scripts/") => {
            use std::os::unix::fs::PermissionsExt;
            match std::fs::metadata(root().join(program)) {
                Ok(m) if m.permissions().mode() & 0o111 != 0 => None,
                Ok(_) => Some(format!("{program} is not executable")),
                Err(_) => Some(format!("{program}: no such script")),
            }
        }
        "cargo" => {
            let value = |flag: &str| {
                args.windows(2)
                    .find(|p| p[0] == flag)
                    .map(|p| p[1].to_string())
            };
            if args.first() == Some(&"install") {
                return match value("--path") {
                    Some(p) if root().join(&p).join("Cargo.toml").is_file() => None,
                    Some(p) => Some(format!("cargo install --path {p}: no crate there")),
                    None => Some("cargo install without --path".into()),
                };
            }
            if args.first() == Some(&"build") {
                // A build of this workspace, in either profile.
                return (!args
                    .iter()
                    .all(|a| ["build", "--release", "--workspace", "--bins"].contains(a)))
                .then(|| {
                    format!(
                        "cargo {}: only builds of the workspace's binaries are checked",
                        args.join(" ")
                    )
                });
            }
            let package = value("-p")?;
            let dir = root().join(package.trim_start_matches("ccqd-"));
            if args.first() == Some(&"test") && args.contains(&"--lib") {
                // A crate's unit tests; a name filter's first segment is
                // one of its modules.
                if !dir.join("src/lib.rs").is_file() {
                    return Some(format!("{package} has no library"));
                }
                let filter = args
                    .iter()
                    .skip_while(|a| **a != "--lib")
                    .skip(1)
                    .take_while(|a| **a != "--")
                    .find(|a| !a.starts_with('-'));
                return filter.and_then(|f| {
                    let module = f.split("::").next().unwrap_or(f);
                    let src = dir.join("src");
                    (!src.join(format!("{module}.rs")).is_file() && !src.join(module).is_dir())
                        .then(|| format!("{package} has no module {module}"))
                });
            }
            let (kind, dir, name) = match (value("--bench"), value("--example"), value("--test")) {
                (Some(b), _, _) => ("bench", dir.join("benches"), b),
                (None, Some(e), _) => ("example", dir.join("examples"), e),
                (None, None, Some(t)) => ("test", dir.join("tests"), t),
                _ => return Some("a cargo command this test does not know".into()),
            };
            (!dir.join(format!("{name}.rs")).exists())
                .then(|| format!("{package} has no {kind} {name}"))
        }
        "python" | "python3" => match args.first() {
            Some(script) if script.ends_with(".py") && root().join(script).is_file() => None,
            Some(script) => Some(format!("{script}: no such Python script in the repository")),
            None => Some("an interactive python session".into()),
        },
        _ => Some(format!(
            "{program}: a command tests/tests/readme.rs does not know how to check"
        )),
    }
}

#[test]
fn every_command_in_the_readmes_shell_blocks_is_accepted_as_written() {
    let mut checked = 0;
    let mut bad = Vec::new();
    for file in documents() {
        for (file, n, line) in sh_lines(&file) {
            for argv in commands(&line) {
                checked += 1;
                if let Some(p) = problem(&argv) {
                    bad.push(format!("{file}:{n}: `{}`: {p}", line.trim()));
                }
            }
        }
    }
    assert!(
        checked >= 20,
        "only {checked} commands found: is the parser broken?"
    );
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

#[test]
fn the_checker_itself_rejects_what_would_not_run() {
    let bad = |line: &str| commands(line).iter().any(|a| problem(a).is_some());
    assert!(bad("ccqd run --no-such-flag"));
    assert!(bad("ccqd study --budget lots"));
    assert!(bad(
        "ccqd-envserver --model no/such/robot.xml --task no/such/robot.toml"
    ));
    assert!(bad("make no-such-target"));
    assert!(bad("scripts/no-such-script.sh"));
    assert!(bad(
        "python clients/python/examples/no_such_server.py --listen tcp/127.0.0.1:7457 &"
    ));
    assert!(!bad(
        "python clients/python/examples/serve_pendulum.py --listen tcp/127.0.0.1:7457 &"
    ));
    assert!(bad("cargo bench -p ccqd-optimizer --bench no_such_bench"));
    assert!(!bad("cargo test -p ccqd-tests --test readme"));
    assert!(bad("cargo test -p ccqd-tests --test no_such_test"));
    assert!(!bad(
        "cargo test -p ccqd-optimizer --lib algos::cuda_tests -- --ignored"
    ));
    assert!(bad("cargo test -p ccqd-no-such-crate --lib"));
    assert!(bad(
        "cargo test -p ccqd-optimizer --lib no_such_module::x -- --ignored"
    ));
    assert!(bad("rm -rf /"));
    assert!(!bad(r#"export PATH="$PWD/target/debug:$PATH""#));
    assert!(bad("export $(cat secrets)"));
    assert!(!bad("cargo install --path optimizer"));
    assert!(!bad("cargo build --release --workspace --bins"));
    assert!(bad("cargo build --release --features evil"));
    assert!(bad("cargo install --path no-such-crate"));
    assert!(!bad(
        "ccqd run --task hopper_uni --set me.batch_size=2   # a comment"
    ));
    assert!(!bad("X=1 cargo bench -p ccqd-optimizer --bench training"));
    assert_eq!(
        words(r#"ccqd run --set "policy.hidden=[16, 16]" 'a b'"#),
        ["ccqd", "run", "--set", "policy.hidden=[16, 16]", "a b"]
    );
}

/// A reference test's verdict: it read more than `least` entries (else
/// its parser is broken and it proves nothing), and found nothing `bad`.
fn verdict(what: &str, read: usize, least: usize, bad: &[String]) {
    assert!(
        read > least,
        "{what}: only {read} entries read: is the parser broken?"
    );
    assert!(bad.is_empty(), "{what}:\n{}", bad.join("\n"));
}

/// Every key of a config table, dotted, with its value as TOML writes it inline.
fn flatten(prefix: &str, value: &toml::Value, out: &mut Vec<(String, String)>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        v => out.push((prefix.to_string(), v.to_string())),
    }
}

fn preset_keys(name: &str) -> Vec<(String, String)> {
    let config = ccqd_optimizer::runs::config::resolve(name, None, &[]).unwrap();
    let mut out = Vec::new();
    flatten("", &toml::Value::try_from(&config).unwrap(), &mut out);
    out
}

/// Do two inline TOML values say the same? Floats match where they round
/// to the same f32 (the config's floats are f32: `0.005` is the
/// 0.004999999888241291 that `ccqd config` prints).
fn same_value(doc: &str, config: &str) -> bool {
    fn parse(v: &str) -> Option<toml::Value> {
        toml::from_str::<toml::Table>(&format!("v = {v}"))
            .ok()?
            .remove("v")
    }
    fn eq(a: &toml::Value, b: &toml::Value) -> bool {
        use toml::Value::*;
        match (a, b) {
            (Float(x), Float(y)) => *x as f32 == *y as f32,
            (Integer(x), Float(y)) | (Float(y), Integer(x)) => *x as f32 == *y as f32,
            (Array(x), Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(a, b)| eq(a, b)),
            (Table(x), Table(y)) => {
                x.len() == y.len() && x.iter().all(|(k, a)| y.get(k).is_some_and(|b| eq(a, b)))
            }
            (a, b) => a == b,
        }
    }
    matches!((parse(doc), parse(config)), (Some(a), Some(b)) if eq(&a, &b))
}

/// `(key, cpu, paper)` of every row of docs/configuration.md's tables
/// (`| `key` | `cpu value` | `paper value` | meaning |`).
fn reference_rows(text: &str) -> Vec<(String, String, String)> {
    let cell = |c: &str| c.trim().trim_matches('`').to_string();
    text.lines()
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split(" | ").collect();
            assert!(cells.len() >= 4, "a row without 4 cells: {l}");
            (cell(cells[0]), cell(cells[1]), cell(cells[2]))
        })
        .collect()
}

/// docs/configuration.md lists every key a run's config has, with the
/// `cpu` and `paper` presets' values as `ccqd config` prints them, and no
/// key that a config does not have (keys absent from both presets, the
/// optional ones, say `unset`).
#[test]
fn the_configuration_reference_lists_every_key_with_both_presets_defaults() {
    let text = std::fs::read_to_string(root().join("docs/configuration.md")).unwrap();
    let rows = reference_rows(&text);
    let (cpu, paper) = (preset_keys("cpu"), preset_keys("paper"));
    let mut bad = Vec::new();
    for (key, value) in &cpu {
        let paper_value = paper
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str());
        match rows.iter().find(|(k, _, _)| k == key) {
            None => bad.push(format!("{key}: not in docs/configuration.md")),
            Some((_, c, p)) => {
                if !same_value(c, value) {
                    bad.push(format!(
                        "{key}: the cpu preset has {value}, the reference says {c}"
                    ));
                }
                if !paper_value.is_some_and(|v| same_value(p, v)) {
                    bad.push(format!(
                        "{key}: the paper preset has {paper_value:?}, the reference says {p}"
                    ));
                }
            }
        }
    }
    for (key, c, _) in &rows {
        if !cpu.iter().any(|(k, _)| k == key) && c != "unset" {
            bad.push(format!("{key}: in the reference but not in a run's config"));
        }
    }
    verdict("docs/configuration.md is out of date", cpu.len(), 50, &bad);
}

/// A struct or tagged enum of envserver/src/taskdef.rs: its serde tag (enums),
/// and per variant (one, unnamed, for a struct) its snake_case name and fields.
#[derive(Debug, Default)]
struct DefType {
    tag: Option<String>,
    variants: Vec<(String, Vec<String>)>,
}

fn snake(camel: &str) -> String {
    let mut out = String::new();
    for (i, c) in camel.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_lowercase());
    }
    out
}

/// The task-definition types of taskdef.rs, read from its source (rustfmt's
/// layout: structs' `pub field:` lines, enums' variants at 4 spaces with
/// their fields inline or at 8).
fn taskdef_types(src: &str) -> std::collections::BTreeMap<String, DefType> {
    let mut types = std::collections::BTreeMap::new();
    let mut tag = None;
    let mut current: Option<(String, DefType, bool)> = None;
    let field = |s: &str| -> Option<String> {
        let s = s.trim().trim_start_matches("pub ");
        let (name, _) = s.split_once(':')?;
        (!name.contains(' ') && !name.starts_with("//") && !name.starts_with('#'))
            .then(|| name.to_string())
    };
    for line in src.lines() {
        if let Some(t) = line.split("tag = \"").nth(1) {
            tag = t.split('"').next().map(String::from);
        }
        if let Some(rest) = line
            .strip_prefix("pub struct ")
            .or(line.strip_prefix("pub enum "))
        {
            let name = rest.split_whitespace().next().unwrap().to_string();
            let is_enum = line.starts_with("pub enum");
            let mut def = DefType {
                tag: if is_enum { tag.take() } else { None },
                ..Default::default()
            };
            if !is_enum {
                def.variants.push((String::new(), Vec::new()));
            }
            current = Some((name, def, is_enum));
            continue;
        }
        let Some((_, def, is_enum)) = current.as_mut() else {
            continue;
        };
        if line == "}" {
            let (name, def, _) = current.take().unwrap();
            types.insert(name, def);
            tag = None;
            continue;
        }
        let t = line.trim();
        if t.starts_with("///") || t.starts_with("#[") || t.is_empty() {
            continue;
        }
        if *is_enum && line.starts_with("    ") && !line.starts_with("     ") {
            let variant = t.split(|c: char| !c.is_alphanumeric()).next().unwrap();
            if variant.is_empty() {
                continue; // the `},` closing a variant's fields
            }
            let mut fields = Vec::new();
            if let Some(inner) = t.split_once('{').map(|(_, r)| r) {
                fields.extend(
                    inner
                        .trim_end_matches([',', '}', ' '])
                        .split(',')
                        .filter_map(field),
                );
            }
            def.variants.push((snake(variant), fields));
        } else if let Some(f) = field(t) {
            def.variants
                .last_mut()
                .expect("a field inside a type")
                .1
                .push(f);
        }
    }
    types
}

/// docs/own-simulator.md's "Task-file fields" table names every field of
/// every task-definition type at its path, each enum's tag with every
/// variant, and for each field the variants that have it; and nothing else.
#[test]
fn the_task_file_reference_matches_taskdef_rs() {
    let src = std::fs::read_to_string(root().join("envserver/src/taskdef.rs")).unwrap();
    let types = taskdef_types(&src);
    // Where each type sits in a task file.
    let paths: &[(&str, &[&str])] = &[
        ("TaskDef", &[""]),
        ("ResetDef", &["reset."]),
        ("Noise", &["reset.qpos_noise.", "reset.qvel_noise."]),
        ("ObsBlockDef", &["observation[]."]),
        ("RewardTermDef", &["reward[]."]),
        ("TerminationDef", &["termination[]."]),
        ("DescriptorDef", &["descriptor."]),
        ("FeatureDef", &["descriptor.features[]."]),
        ("StateScalarDef", &["of."]),
    ];
    assert_eq!(
        types.keys().collect::<Vec<_>>(),
        {
            let mut k: Vec<&str> = paths.iter().map(|(t, _)| *t).collect();
            k.sort();
            k
        },
        "taskdef.rs has other types than this test knows: place each in `paths`"
    );
    let doc = std::fs::read_to_string(root().join("docs/own-simulator.md")).unwrap();
    let table = doc
        .split("## Task-file fields")
        .nth(1)
        .expect("docs/own-simulator.md has a \"## Task-file fields\" section");
    // (field path, "for" cell, meaning) of each row.
    let rows: Vec<(String, String, String)> = table
        .lines()
        .take_while(|l| !l.starts_with("## "))
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            // `\|` is a bar inside a cell.
            let l = l.replace("\\|", "\u{1}");
            let cells: Vec<&str> = l
                .trim()
                .trim_matches('|')
                .split('|')
                .map(str::trim)
                .collect();
            assert!(cells.len() == 5, "a row without 5 cells: {l}");
            (
                cells[0].trim_matches('`').to_string(),
                cells[3].to_string(),
                cells[4].to_string(),
            )
        })
        .collect();
    let mut expected = std::collections::BTreeSet::new();
    let mut bad = Vec::new();
    for (ty, prefixes) in paths {
        let def = &types[*ty];
        for prefix in *prefixes {
            if let Some(tag) = &def.tag {
                let path = format!("{prefix}{tag}");
                expected.insert(path.clone());
                match rows.iter().find(|(p, _, _)| *p == path) {
                    None => bad.push(format!("{path}: no row")),
                    Some((_, _, meaning)) => {
                        for (v, _) in &def.variants {
                            if !meaning.contains(&format!("\"{v}\"")) {
                                bad.push(format!("{path}: the meaning does not name \"{v}\""));
                            }
                        }
                    }
                }
            }
            let mut fields: Vec<&String> = def.variants.iter().flat_map(|(_, f)| f).collect();
            fields.sort();
            fields.dedup();
            for f in fields {
                let path = format!("{prefix}{f}");
                expected.insert(path.clone());
                let having: Vec<&str> = def
                    .variants
                    .iter()
                    .filter(|(_, fs)| fs.contains(f))
                    .map(|(v, _)| v.as_str())
                    .collect();
                let Some((_, for_cell, _)) = rows.iter().find(|(p, _, _)| *p == path) else {
                    bad.push(format!("{path}: no row"));
                    continue;
                };
                let all = having.len() == def.variants.len();
                let listed: Vec<&str> = for_cell
                    .split(',')
                    .map(|v| v.trim().trim_matches('`'))
                    .filter(|v| !v.is_empty())
                    .collect();
                if !(all && listed.is_empty()) && listed != having {
                    bad.push(format!(
                        "{path}: for {listed:?}, but taskdef.rs has it in {having:?}"
                    ));
                }
            }
        }
    }
    // Fields of a type that holds another (`reset`, `observation`, `of`, ...) are rows too.
    for (path, _, _) in &rows {
        if !expected.contains(path) {
            bad.push(format!("{path}: a row for no field of taskdef.rs"));
        }
    }
    verdict(
        "docs/own-simulator.md, Task-file fields",
        rows.len(),
        40,
        &bad,
    );
}

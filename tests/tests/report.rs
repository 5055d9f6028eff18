//! `ccqd report`, `ccqd profile` and `ccqd corrected` on real runs.

use std::path::Path;
use std::process::Stdio;

use ccqd_optimizer::runs::rundir::RunDir;
use ccqd_tests::{ccqd, slider_server, tmp, EnvServerProcess, SMALL};

/// Width and height from a PNG's IHDR chunk.
fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{} is a PNG", path.display());
    assert_eq!(&b[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    (be(16), be(20))
}

fn run(task: &str, seed: &str, out: &Path, server: &EnvServerProcess, budget: &str) {
    let st = ccqd()
        .args([
            "run", "--task", task, "--budget", budget, "--seed", seed, "--out",
        ])
        .arg(out)
        .args(["--env-server", &server.endpoint()])
        .args(SMALL)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
}

fn last_metrics(dir: &Path) -> Vec<String> {
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    csv.lines()
        .last()
        .unwrap()
        .split(',')
        .map(String::from)
        .collect()
}

#[test]
fn reports_write_sized_figures_and_a_page_with_the_final_metrics() {
    let server = EnvServerProcess::start("e2e-report", &["--tasks", "hopper_uni,walker2d_uni"]);
    let (a, b, w) = (tmp("report-a"), tmp("report-b"), tmp("report-w"));
    run("hopper_uni", "1", &a, &server, "20000");
    run("hopper_uni", "2", &b, &server, "20000");
    run("walker2d_uni", "1", &w, &server, "20000");
    let cmp = tmp("report-cmp");
    let out = ccqd()
        .arg("report")
        .args([&a, &b, &w])
        .arg("--out")
        .arg(&cmp)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // hopper: 1-D descriptor (a strip); walker2d: 2-D Voronoi cells.
    for (dir, archive_size) in [(&a, (900, 260)), (&w, (760, 700))] {
        let r = dir.join("report");
        assert_eq!(png_size(&r.join("archive.png")), archive_size);
        assert_eq!(png_size(&r.join("curves.png")), (1380, 420));
        assert_eq!(png_size(&r.join("profile.png")), (640, 420));
        for svg in ["archive.svg", "curves.svg", "profile.svg"] {
            let text = std::fs::read_to_string(r.join(svg)).unwrap();
            assert!(
                text.contains("<svg") && text.len() > 2000,
                "{svg} is a non-trivial SVG"
            );
        }
        let page = std::fs::read_to_string(r.join("report.md")).unwrap();
        let m = last_metrics(dir);
        let qd: f64 = m[3].parse().unwrap();
        assert!(
            page.contains(&format!("| {} | {} |", m[0], m[1])),
            "generation and env steps"
        );
        assert!(
            page.contains(&format!("{qd:.1}")),
            "the final QD-score is on the page:\n{page}"
        );
        assert!(page.contains("![archive](archive.png)") && page.contains("[td3]"));
    }
    assert_eq!(png_size(&cmp.join("comparison.png")), (1380, 420));
    let page = std::fs::read_to_string(cmp.join("comparison.md")).unwrap();
    assert!(page.contains("walker2d_uni") && page.matches("| hopper_uni | me |").count() == 2);

    // The profile: the lowest threshold counts every elite, the highest at least one.
    let out = ccqd()
        .args(["profile"])
        .arg(&a)
        .args(["--points", "5"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let counts: Vec<usize> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    let elites = RunDir::read_archive(&a.join("archive.msgpack"))
        .unwrap()
        .elites
        .len();
    assert_eq!(counts.len(), 5);
    assert_eq!(counts[0], elites);
    assert!(counts.windows(2).all(|w| w[1] <= w[0]) && counts[4] >= 1);
}

#[test]
fn the_corrected_archive_of_a_task_without_reset_noise_equals_the_original() {
    let server = slider_server("e2e-corrected");
    let dir = tmp("corrected");
    let st = ccqd()
        .args([
            "run", "--task", "slider", "--budget", "3000", "--seed", "3", "--out",
        ])
        .arg(&dir)
        .args(["--env-server", &server.endpoint()])
        .args(SMALL)
        .args([
            "--set",
            "episode_len=20",
            "--set",
            "archive.kind=grid",
            "--set",
            "archive.grid_bins=8",
        ])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let out = ccqd()
        .arg("corrected")
        .arg(&dir)
        .args(["--repeats", "3", "--env-server", &server.endpoint()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let original = RunDir::read_archive(&dir.join("archive.msgpack")).unwrap();
    let corrected = RunDir::read_archive(&dir.join("corrected_archive.msgpack")).unwrap();
    assert!(!original.elites.is_empty());
    // Averages of fresh episodes have no one reset seed; the rest is equal.
    assert!(corrected.elites.iter().all(|e| e.reset_seed.is_none()));
    let mut unseeded = original.clone();
    unseeded.elites.iter_mut().for_each(|e| e.reset_seed = None);
    assert_eq!(
        unseeded, corrected,
        "same physics from the same start: nothing moves"
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let qd: Vec<&str> = text
        .lines()
        .find(|l| l.starts_with("qd_score,"))
        .unwrap()
        .split(',')
        .collect();
    assert_eq!(
        qd[1].parse::<f64>().unwrap(),
        qd[2].parse::<f64>().unwrap(),
        "{text}"
    );
}

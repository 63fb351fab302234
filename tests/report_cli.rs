//! Black-box tests of `magail report` (issue #6): the tiny preset end to end, every table and
//! figure present, every number finite, the same tables twice, and resumption.

use std::path::Path;
use std::process::{Command, Output};

fn magail(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_magail"))
        .args(args)
        .current_dir(dir)
        .env("RUST_LOG", "info")
        .output()
        .expect("the magail binary runs")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

const TABLES: [(&str, usize); 3] = [("kl.csv", 9), ("emergent.csv", 10), ("ablation.csv", 9)];
const FIGURES: [&str; 9] = [
    "hist-speed.png",
    "hist-accel.png",
    "hist-turn_rate.png",
    "hist-jerk.png",
    "hist-ittc.png",
    "traces.png",
    "trajectory.png",
    "training.png",
    "camera-strip.png",
];
const VARIANTS: [&str; 15] = [
    "sg",
    "mr",
    "gail-gru",
    "bc-camera",
    "info-gail-camera",
    "ma-gail-camera",
    "bc",
    "info-gail",
    "ma-gail",
    "ma-gail-no-local-camera",
    "ma-gail-no-global-camera",
    "ma-gail-no-ra-camera",
    "ma-gail-no-local",
    "ma-gail-no-global",
    "ma-gail-no-ra",
];

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn tables(dir: &Path) -> Vec<String> {
    TABLES.iter().map(|(f, _)| read(&dir.join(f))).collect()
}

fn report(dir: &Path, out: &str) -> String {
    let o = magail(&["report", "--preset", "tiny", "--out", out], dir);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    t
}

#[test]
fn issue_6_tiny_report_writes_every_table_and_figure_with_finite_numbers() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = report(tmp.path(), "a");
    assert!(t.contains("15 trained now, 0 reused"), "{t}");
    let out = tmp.path().join("a");

    for (file, rows) in TABLES {
        let csv = read(&out.join(file));
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), rows + 1, "{file}:\n{csv}");
        let width = lines[0].split(',').count();
        assert!(width >= 5, "{file}: {}", lines[0]);
        for line in &lines[1..] {
            let cols: Vec<&str> = line.split(',').collect();
            assert_eq!(cols.len(), width, "{file}: {line}");
            for c in &cols[1..] {
                let v: f64 = c
                    .parse()
                    .unwrap_or_else(|_| panic!("{file}: {c:?} in {line}"));
                assert!(v.is_finite() && v >= 0.0, "{file}: {line}");
            }
        }
    }
    let kl = read(&out.join("kl.csv"));
    for label in [
        "SG",
        "MR",
        "GAIL-GRU",
        "BC",
        "InfoGAIL",
        "MA-GAIL",
        "BC (features)",
        "InfoGAIL (features)",
        "MA-GAIL (features)",
    ] {
        assert!(
            kl.contains(&format!("\n{label},")),
            "{label} missing:\n{kl}"
        );
    }
    assert!(read(&out.join("emergent.csv")).contains("Experts (human row),"));
    assert!(read(&out.join("ablation.csv")).contains("\nExperts,"));
    let ablation = read(&out.join("ablation.csv"));
    for label in [
        "MA-GAIL / M^L",
        "MA-GAIL / M^G",
        "MA-GAIL / RA",
        "MA-GAIL (full)",
        "MA-GAIL / RA (features)",
        "MA-GAIL full (features)",
    ] {
        assert!(ablation.contains(label), "{label} missing:\n{ablation}");
    }

    let md = read(&out.join("report.md"));
    for f in FIGURES {
        let png = std::fs::read(out.join("figures").join(f)).expect(f);
        assert!(png.len() > 5_000, "{f} is only {} bytes", png.len());
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{f} is not a PNG");
        assert!(
            md.contains(&format!("(figures/{f})")),
            "report.md lacks {f}"
        );
    }
    for title in [
        "KL divergence",
        "Emergent behaviour",
        "Ablations of MA-GAIL",
    ] {
        assert!(md.contains(title), "report.md lacks {title}");
    }
    assert!(!md.contains("NaN") && !md.contains("inf |"), "{md}");
    for v in VARIANTS {
        for f in ["config.json", "eval.json", "eval-frames.csv"] {
            assert!(out.join(v).join(f).is_file(), "{v}/{f} missing");
        }
    }
    assert!(read(&out.join("timings.csv")).lines().count() == 16);
    // The camera methods learnt from the camera, the others from the features.
    for v in VARIANTS {
        let cfg = read(&out.join(v).join("config.json"));
        assert_eq!(cfg.contains("\"trunk\""), v.ends_with("-camera"), "{v}");
    }
}

#[test]
fn issue_6_same_seed_gives_the_same_tables_and_a_rerun_reuses_trained_methods() {
    let tmp = tempfile::tempdir().expect("tmp");
    report(tmp.path(), "a");
    let first = tables(&tmp.path().join("a"));
    // A fresh directory: everything trained again, the same tables.
    let t = report(tmp.path(), "b");
    assert!(t.contains("15 trained now"), "{t}");
    assert_eq!(tables(&tmp.path().join("b")), first);
    // The same directory again: nothing trained, the same tables.
    let t = report(tmp.path(), "a");
    assert!(t.contains("0 trained now, 15 reused"), "{t}");
    assert_eq!(tables(&tmp.path().join("a")), first);
    // A method whose run directory is damaged is trained again, and only that one.
    let frames = tmp.path().join("a/ma-gail/eval-frames.csv");
    std::fs::write(&frames, "not,a,frames,file\n").expect("corrupt");
    let t = report(tmp.path(), "a");
    assert!(t.contains("1 trained now, 14 reused"), "{t}");
    assert!(t.contains("eval-frames.csv"), "the reason is named: {t}");
    assert!(t.contains("resuming"), "{t}");
    assert_eq!(tables(&tmp.path().join("a")), first);
    // An interrupted GAIL run (no eval.json, newest checkpoint lost) continues from the
    // checkpoint before it, and resumption is exact: the same tables.
    let run = tmp.path().join("a/gail-gru");
    std::fs::remove_file(run.join("eval.json")).expect("rm eval");
    let mut ckpts: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .expect("ckpts")
        .map(|e| e.expect("entry").path())
        .collect();
    ckpts.sort();
    assert!(ckpts.len() >= 2, "{ckpts:?}");
    std::fs::remove_file(ckpts.last().expect("newest")).expect("rm ckpt");
    let t = report(tmp.path(), "a");
    assert!(t.contains("1 trained now, 14 reused"), "{t}");
    assert!(t.contains("resuming from"), "{t}");
    assert_eq!(tables(&tmp.path().join("a")), first);
    // Another seed is another experiment.
    let o = magail(
        &["report", "--preset", "tiny", "--out", "a", "--seed", "5"],
        tmp.path(),
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("15 trained now"), "{}", text(&o));
    assert_ne!(tables(&tmp.path().join("a")), first);
}

#[test]
fn report_subsets_and_bad_arguments() {
    let tmp = tempfile::tempdir().expect("tmp");
    let o = magail(
        &[
            "report",
            "--preset",
            "tiny",
            "--out",
            "s",
            "--methods",
            "ma-gail,bc",
        ],
        tmp.path(),
    );
    assert!(o.status.success(), "{}", text(&o));
    let kl = read(&tmp.path().join("s/kl.csv"));
    assert_eq!(kl.lines().count(), 3, "{kl}");
    assert!(!tmp.path().join("s/sg").exists());

    let o = magail(
        &["report", "--preset", "tiny", "--methods", "ma-gal"],
        tmp.path(),
    );
    assert!(!o.status.success());
    assert!(
        text(&o).contains("unknown method \"ma-gal\""),
        "{}",
        text(&o)
    );
    let o = magail(&["report", "--preset", "huge"], tmp.path());
    assert!(!o.status.success());
    assert!(text(&o).contains("unknown preset"), "{}", text(&o));
}

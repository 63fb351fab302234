//! Black-box tests of `magail demos` and `magail launch`, running the built binary.

use std::path::Path;
use std::process::{Command, Output};

fn magail(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_magail"))
        .args(args)
        .current_dir(dir)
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

#[test]
fn generate_then_inspect_prints_every_style() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = magail(
        &[
            "demos",
            "generate",
            "--per-style",
            "3",
            "--frames",
            "120",
            "--out",
            "d.bin",
        ],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let out = magail(&["demos", "inspect", "d.bin"], dir.path());
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    for style in ["cautious", "normal", "aggressive"] {
        assert!(t.contains(style), "missing {style}: {t}");
    }
    let out = magail(&["demos", "inspect", "d.bin", "--json"], dir.path());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v.as_array().map(|a| a.len()), Some(3));
    assert_eq!(v[0]["demos"], 3);
    assert_eq!(v[2]["frames"], 360);
}

#[test]
fn same_seed_gives_identical_files_and_another_seed_does_not() {
    let dir = tempfile::tempdir().expect("tmp");
    let args = |out: &'static str, seed: &'static str| {
        vec![
            "demos",
            "generate",
            "--per-style",
            "2",
            "--frames",
            "80",
            "--seed",
            seed,
            "--out",
            out,
        ]
    };
    for (out, seed) in [("a.bin", "5"), ("b.bin", "5"), ("c.bin", "6")] {
        let o = magail(&args(out, seed), dir.path());
        assert!(o.status.success(), "{}", text(&o));
    }
    let read = |f: &str| std::fs::read(dir.path().join(f)).expect("read");
    assert_eq!(read("a.bin"), read("b.bin"));
    assert_ne!(read("a.bin"), read("c.bin"));
}

#[test]
fn corrupt_and_truncated_files_name_the_file_and_offset() {
    let dir = tempfile::tempdir().expect("tmp");
    let o = magail(
        &[
            "demos",
            "generate",
            "--per-style",
            "1",
            "--frames",
            "50",
            "--out",
            "d.bin",
        ],
        dir.path(),
    );
    assert!(o.status.success(), "{}", text(&o));
    let bytes = std::fs::read(dir.path().join("d.bin")).expect("read");
    std::fs::write(dir.path().join("cut.bin"), &bytes[..bytes.len() - 100]).expect("write");
    let mut flipped = bytes.clone();
    let mid = bytes.len() / 2;
    flipped[mid] ^= 1;
    std::fs::write(dir.path().join("flip.bin"), &flipped).expect("write");
    for (file, expect) in [
        ("cut.bin", "file ends inside episode"),
        ("flip.bin", "checksum mismatch"),
    ] {
        let o = magail(&["demos", "inspect", file], dir.path());
        let t = text(&o);
        assert!(!o.status.success(), "{file} was accepted");
        assert!(
            t.contains(file) && t.contains("byte ") && t.contains(expect),
            "{t}"
        );
        assert!(!t.contains("panicked"), "{t}");
    }
    let o = magail(&["demos", "inspect", "missing.bin"], dir.path());
    assert!(!o.status.success() && text(&o).contains("missing.bin"));
}

#[test]
fn bad_layout_and_bad_config_are_clear_errors() {
    let dir = tempfile::tempdir().expect("tmp");
    let o = magail(
        &["demos", "generate", "--layout", "monza", "--out", "x.bin"],
        dir.path(),
    );
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("monza") && t.contains("circuit"),
        "{t}"
    );
    std::fs::write(dir.path().join("bad.toml"), "[sim]\nlanes = 0\n").expect("write");
    let o = magail(
        &[
            "demos", "generate", "--config", "bad.toml", "--out", "x.bin",
        ],
        dir.path(),
    );
    let t = text(&o);
    assert!(!o.status.success() && t.contains("lanes"), "{t}");
    assert!(
        !dir.path().join("x.bin").exists(),
        "nothing written on error"
    );
}

// `magail launch` (learner + actors) is tested in service_e2e.rs.

#[test]
fn train_tiny_writes_the_run_directory_and_reports() {
    let dir = tempfile::tempdir().expect("tmp");
    let o = magail(
        &[
            "train",
            "--algo",
            "ma-gail",
            "--preset",
            "tiny",
            "--run-dir",
            "run",
        ],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    for f in [
        "config.json",
        "demos.bin",
        "bc.json",
        "metrics.jsonl",
        "eval.json",
    ] {
        assert!(dir.path().join("run").join(f).exists(), "missing {f}: {t}");
    }
    assert!(
        t.contains("held-out evaluation") && t.contains("experts"),
        "{t}"
    );
    // Same seed, another process (other hash seeds): byte-identical checkpoints.
    let o = magail(
        &[
            "train",
            "--algo",
            "ma-gail",
            "--preset",
            "tiny",
            "--run-dir",
            "run2",
        ],
        dir.path(),
    );
    assert!(o.status.success(), "{}", text(&o));
    let ckpts = |run: &str| {
        let mut v: Vec<(String, Vec<u8>)> =
            std::fs::read_dir(dir.path().join(run).join("checkpoints"))
                .expect("checkpoints")
                .filter_map(|e| e.ok())
                .filter(|e| e.path().is_file())
                .map(|e| {
                    (
                        e.file_name().to_string_lossy().into_owned(),
                        std::fs::read(e.path()).expect("read"),
                    )
                })
                .collect();
        v.sort();
        v
    };
    let (a, b) = (ckpts("run"), ckpts("run2"));
    assert!(!a.is_empty());
    assert_eq!(
        a.iter().map(|(n, _)| n).collect::<Vec<_>>(),
        b.iter().map(|(n, _)| n).collect::<Vec<_>>()
    );
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{name} differs between two runs with the same seed");
    }
    let o = magail(
        &["train", "--algo", "dagger", "--preset", "tiny"],
        dir.path(),
    );
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("dagger") && t.contains("ma-gail"),
        "{t}"
    );
}

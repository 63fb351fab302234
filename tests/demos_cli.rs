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
    // Refused before anything runs, by name, without a panic or a run directory: a global
    // memory that cannot hold whole demonstrations; a zero embedding width (it used to panic
    // inside nalgebra); a NaN critic step size (it used to train).
    for (toml, keys) in [
        (
            "[sim]\nepisode_frames = 10\n",
            &["model.global_slots = 32", "sim.episode_frames = 10"][..],
        ),
        ("[model]\nembed_dim = 0\n", &["embed_dim must be positive"]),
        ("[gail]\ncritic_lr = nan\n", &["gail.critic_lr"]),
    ] {
        std::fs::write(dir.path().join("refused.toml"), toml).expect("write");
        let o = magail(
            &[
                "train",
                "--algo",
                "ma-gail",
                "--preset",
                "tiny",
                "--config",
                "refused.toml",
                "--run-dir",
                "refused",
            ],
            dir.path(),
        );
        let t = text(&o);
        assert!(!o.status.success(), "{toml} was accepted: {t}");
        assert!(keys.iter().all(|k| t.contains(k)), "{keys:?}: {t}");
        assert!(!t.contains("panicked"), "{t}");
        assert!(
            !dir.path().join("refused").exists(),
            "no run directory on error"
        );
    }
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

/// Output that goes to a pipe or a file is plain text: no colour, no progress-bar escapes
/// (`magail eval … | tee f` must write a readable file).
#[test]
fn piped_output_has_no_escape_codes() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = magail(
        &[
            "train",
            "--algo",
            "bc",
            "--preset",
            "tiny",
            "--run-dir",
            "run",
        ],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let t = text(&out);
    assert!(
        t.contains("behavioural cloning"),
        "the log reached the pipe: {t}"
    );
    assert!(
        !t.contains('\u{1b}'),
        "an escape sequence in piped output: {:?}",
        t.lines().find(|l| l.contains('\u{1b}'))
    );
}

/// CI runs the README's test command, verbatim (.ci/run checks this too, before running it).
#[test]
fn ci_runs_the_readme_test_command() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let block: Vec<&str> = readme
        .split("```sh\n")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .expect("the README starts with a sh block")
        .lines()
        .collect();
    assert!(
        block[0].starts_with("cargo run --release -p magail -- launch"),
        "{block:?}"
    );
    let test_command = block[1].split('#').next().unwrap_or_default().trim();
    let ci = std::fs::read_to_string(root.join(".ci/run")).expect(".ci/run");
    assert!(
        ci.contains(&format!("test_command='{test_command}'")),
        ".ci/run does not run the README's test command {test_command:?}"
    );
    assert!(
        root.join(test_command.trim_start_matches("bash "))
            .is_file()
    );
}

/// Every method leaves a snapshot `magail eval --run` can load, the SG and MR baselines too.
#[test]
fn eval_loads_the_baselines_from_their_run_directories() {
    let dir = tempfile::tempdir().expect("tmp");
    for algo in ["sg", "mr"] {
        let out = magail(
            &[
                "train",
                "--algo",
                algo,
                "--preset",
                "tiny",
                "--run-dir",
                algo,
            ],
            dir.path(),
        );
        assert!(out.status.success(), "{algo}: {}", text(&out));
        let out = magail(
            &["eval", "--run", algo, "--episodes", "2", "--json", "e.json"],
            dir.path(),
        );
        let t = text(&out);
        assert!(out.status.success(), "{algo}: {t}");
        assert!(t.contains("distance"), "{algo}: {t}");
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("e.json")).expect("json"))
                .expect("eval json");
        assert_eq!(v["policy"]["episodes"], 2, "{algo}: {v}");
    }
}

/// `magail eval --run DIR --checkpoint FILE` scores any of a run's checkpoints in the run's
/// world (here 7 traffic cars, not the default 20); --checkpoint alone drives the default world.
#[test]
fn eval_scores_an_earlier_checkpoint_of_a_run_in_the_runs_world() {
    let dir = tempfile::tempdir().expect("tmp");
    std::fs::write(dir.path().join("t7.toml"), "[sim]\ntraffic_cars = 7\n").expect("toml");
    let out = magail(
        &[
            "train",
            "--algo",
            "info-gail",
            "--preset",
            "tiny",
            "--config",
            "t7.toml",
            "--run-dir",
            "r",
        ],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let first = "r/checkpoints/ckpt-000001.safetensors";
    let out = magail(
        &[
            "eval",
            "--run",
            "r",
            "--checkpoint",
            first,
            "--episodes",
            "1",
        ],
        dir.path(),
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(
        t.contains("7 traffic cars") && t.contains(first) && t.contains("v2 "),
        "{t}"
    );
    let out = magail(
        &["eval", "--checkpoint", first, "--episodes", "1"],
        dir.path(),
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(t.contains("20 traffic cars") && t.contains(first), "{t}");
}

/// `magail eval` drives any world — a scenario with --layout, --traffic-cars and
/// --speed-limit on top, and the action mode asked for — and its output describes the world
/// actually driven (not the training world's name).
#[test]
fn eval_drives_the_world_it_names_and_says_which() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = magail(
        &[
            "train",
            "--algo",
            "sg",
            "--preset",
            "tiny",
            "--run-dir",
            "sg",
        ],
        dir.path(),
    );
    assert!(out.status.success(), "{}", text(&out));
    let out = magail(
        &[
            "eval",
            "--run",
            "sg",
            "--episodes",
            "2",
            "--scenario",
            "dense",
            "--layout",
            "generated:11",
            "--traffic-cars",
            "7",
            "--actions",
            "mean",
            "--json",
            "e.json",
            "--frames",
            "f.csv",
        ],
        dir.path(),
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(
        t.contains("generated:11 layout, 7 traffic cars") && t.contains("mean actions"),
        "{t}"
    );
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("e.json")).expect("json"))
            .expect("eval json");
    assert_eq!(v["actions"], "mean", "{v}");
    // --frames: every frame of the episodes just scored, in a run's eval-frames.csv columns;
    // its off-road frames per episode are the report's.
    let csv = std::fs::read_to_string(dir.path().join("f.csv")).expect("frames csv");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (episode, offroad) = (col("episode"), col("offroad"));
    let mut per_episode = [0.0f64; 2];
    let mut rows = 0;
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let e: usize = f[episode].parse().expect("episode index");
        per_episode[e] += f[offroad].parse::<f64>().expect("offroad flag");
        rows += 1;
    }
    assert!(rows > 2, "{rows} frames");
    let mean = (per_episode[0] + per_episode[1]) / 2.0;
    let reported = v["policy"]["emergent"]["offroad_frames"]
        .as_f64()
        .expect("off-road");
    assert!(
        (mean - reported).abs() < 1e-9,
        "csv {mean} vs report {reported}"
    );
    let out = magail(
        &[
            "eval",
            "--run",
            "sg",
            "--layout",
            "atlantis",
            "--episodes",
            "1",
        ],
        dir.path(),
    );
    let t = text(&out);
    assert!(
        !out.status.success() && t.contains("unknown track layout"),
        "{t}"
    );
}

/// A training start distribution (`[sim] start = "anywhere"`) changes the demos, never the
/// evaluation: the run is evaluated before the merge against the same expert reference as a
/// default run; `eval --start` drives another start and says so; a bad start is named.
#[test]
fn evaluation_starts_before_the_merge_whatever_the_training_start() {
    let dir = tempfile::tempdir().expect("tmp");
    std::fs::write(
        dir.path().join("anywhere.toml"),
        "[sim]\nstart = \"anywhere\"\n",
    )
    .expect("toml");
    let train = |run: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--algo",
            "sg",
            "--preset",
            "tiny",
            "--run-dir",
            run,
        ];
        args.extend_from_slice(extra);
        let out = magail(&args, dir.path());
        assert!(out.status.success(), "{}", text(&out));
        let v: serde_json::Value = serde_json::from_slice(
            &std::fs::read(dir.path().join(run).join("eval.json")).expect("eval.json"),
        )
        .expect("eval json");
        v
    };
    let plain = train("plain", &[]);
    let anywhere = train("anywhere", &["--config", "anywhere.toml"]);
    assert_eq!(
        plain["experts"], anywhere["experts"],
        "one expert reference"
    );
    assert_eq!(plain["world"], anywhere["world"]);
    assert!(
        !anywhere["world"]
            .as_str()
            .expect("world")
            .contains("anywhere")
    );
    let demos = |run: &str| std::fs::read(dir.path().join(run).join("demos.bin")).expect("demos");
    assert_ne!(
        demos("plain"),
        demos("anywhere"),
        "the demos start elsewhere"
    );
    let eval = |start: &str| {
        magail(
            &[
                "eval",
                "--run",
                "plain",
                "--episodes",
                "2",
                "--start",
                start,
            ],
            dir.path(),
        )
    };
    let out = eval("anywhere");
    let t = text(&out);
    assert!(
        out.status.success() && t.contains("starting anywhere on the loop"),
        "{t}"
    );
    let out = eval("pit-lane");
    let t = text(&out);
    assert!(
        !out.status.success() && t.contains("unknown start position \"pit-lane\""),
        "{t}"
    );
}

/// `magail report --seeds`: one report per seed, then the tables over seeds (mean [min, max]),
/// per-seed CSVs, each GAIL method beside its own BC start, the seed figure; and a second
/// invocation reuses every (method, seed) instead of training again.
#[test]
fn a_multi_seed_report_aggregates_each_seed_and_is_resumable() {
    let dir = tempfile::tempdir().expect("tmp");
    let args = [
        "report",
        "--preset",
        "tiny",
        "--methods",
        "bc,ma-gail",
        "--seeds",
        "1,2",
        "--out",
        "r",
    ];
    let out = magail(&args, dir.path());
    assert!(out.status.success(), "{}", text(&out));
    let r = dir.path().join("r");
    let md = std::fs::read_to_string(r.join("report.md")).expect("report.md");
    assert!(md.contains("over 2 seeds"), "{md}");
    assert!(md.contains("| MA-GAIL (features) — its BC start |"), "{md}");
    assert!(md.contains("beats its own BC start"), "{md}");
    let per_seed = std::fs::read_to_string(r.join("per-seed/emergent.csv")).expect("csv");
    for seed in ["1", "2"] {
        assert!(
            per_seed
                .lines()
                .any(|l| l.starts_with(&format!("{seed},BC"))),
            "{per_seed}"
        );
        assert!(r.join(format!("seed-{seed}/report.md")).is_file());
    }
    assert!(r.join("figures/seeds.png").is_file());
    let again = magail(&args, dir.path());
    let t = text(&again);
    assert!(again.status.success(), "{t}");
    assert!(t.contains("0 trained now, 2 reused"), "{t}");
    assert!(!md.contains("chosen on validation episodes"), "{md}");

    // With model selection, the report names the iterate each seed's result is.
    std::fs::write(
        dir.path().join("sel.toml"),
        "[selection]\nevery = 1\nepisodes = 2\n",
    )
    .expect("toml");
    let mut args = args.to_vec();
    args.extend(["--config", "sel.toml"]);
    let at = args.iter().position(|a| *a == "r").expect("out");
    args[at] = "s";
    let out = magail(&args, dir.path());
    assert!(out.status.success(), "{}", text(&out));
    let s = dir.path().join("s");
    let md = std::fs::read_to_string(s.join("report.md")).expect("report.md");
    let chosen: Vec<String> = ["1", "2"]
        .iter()
        .map(|seed| {
            let eval =
                std::fs::read(s.join(format!("seed-{seed}/ma-gail/eval.json"))).expect("eval.json");
            let v: serde_json::Value = serde_json::from_slice(&eval).expect("json");
            format!("seed {seed}: {}", v["selection"]["chosen"]["iteration"])
        })
        .collect();
    let line = format!("- MA-GAIL (features): {}", chosen.join(", "));
    assert!(
        md.contains("chosen on validation episodes") && md.contains(&line),
        "{line}\n{md}"
    );

    // `magail compare` pairs the two configurations' real run directories seed by seed.
    let cmp = magail(
        &[
            "compare",
            "r/seed-{seed}/ma-gail",
            "s/seed-{seed}/ma-gail",
            "--seeds",
            "1,2",
            "--names",
            "plain,selection",
        ],
        dir.path(),
    );
    let t = text(&cmp);
    assert!(cmp.status.success(), "{t}");
    assert!(t.contains("Paired over 2 seeds (1, 2)"), "{t}");
    for row in [
        "| distance (% of the experts') |",
        "| off-road frames |",
        "| mean KL |",
    ] {
        assert!(t.contains(row), "{row}: {t}");
    }
    // Both arms' MA-GAIL runs have a BC start; the selection arm names its chosen iterates.
    assert!(t.contains("| BC start: off-road frames |"), "{t}");
    let seed_1 = t
        .lines()
        .find(|l| l.starts_with("| 1 |"))
        .expect("seed 1 row");
    let chosen_1 = chosen[0].trim_start_matches("seed 1: ");
    assert!(seed_1.contains(&format!("| {chosen_1}, ")), "{seed_1}");
    // BC (an MLP, no GAIL stage) has no BC start: those rows are left out, with a note.
    let cmp = magail(
        &[
            "compare",
            "r/seed-{seed}/bc",
            "r/seed-{seed}/ma-gail",
            "--seeds",
            "1,2",
        ],
        dir.path(),
    );
    let t = text(&cmp);
    assert!(cmp.status.success(), "{t}");
    assert!(
        !t.contains("| BC start: off-road frames |")
            && t.contains("not in every run of both arms, left out"),
        "{t}"
    );
    let missing = magail(
        &[
            "compare",
            "r/seed-{seed}/bc",
            "r/seed-{seed}/ma-gail",
            "--seeds",
            "1,3",
        ],
        dir.path(),
    );
    let t = text(&missing);
    assert!(
        !missing.status.success() && t.contains("arm A, seed 3") && t.contains("seed-3/bc"),
        "{t}"
    );
}

/// `[eval] layout`: a run trained on a mix (`[sim] layouts`) is measured on the one track it
/// names — `eval.json` says so, `magail eval --run` drives that track by default and
/// reproduces the run's own scores, and its scenarios start from it.
#[test]
fn an_eval_layout_is_the_world_a_run_is_measured_in_and_eval_drives_it() {
    let dir = tempfile::tempdir().expect("tmp");
    std::fs::write(
        dir.path().join("mix.toml"),
        "[sim]\nlayouts = [\"oval\"]\n[eval]\nlayout = \"technical\"\n",
    )
    .expect("toml");
    let train = |run: &str, config: &str| {
        magail(
            &[
                "train",
                "--algo",
                "sg",
                "--preset",
                "tiny",
                "--run-dir",
                run,
                "--config",
                config,
            ],
            dir.path(),
        )
    };
    let out = train("r", "mix.toml");
    assert!(out.status.success(), "{}", text(&out));
    let json = |path: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.path().join(path)).expect(path)).expect(path)
    };
    let run = json("r/eval.json");
    let world = run["world"].as_str().expect("world");
    assert!(world.starts_with("technical layout"), "{world}");
    let out = magail(
        &["eval", "--run", "r", "--episodes", "3", "--json", "e.json"],
        dir.path(),
    );
    let t = text(&out);
    assert!(
        out.status.success() && t.contains("technical layout"),
        "{t}"
    );
    let again = json("e.json");
    assert_eq!(
        again["experts"], run["experts"],
        "the same expert reference"
    );
    assert_eq!(again["policy"]["emergent"], run["eval"]["emergent"]);
    let out = magail(
        &[
            "eval",
            "--run",
            "r",
            "--episodes",
            "1",
            "--scenario",
            "dense",
        ],
        dir.path(),
    );
    let t = text(&out);
    assert!(
        out.status.success() && t.contains("technical layout, 40 traffic cars"),
        "{t}"
    );
    std::fs::write(
        dir.path().join("bad.toml"),
        "[eval]\nlayout = \"atlantis\"\n",
    )
    .expect("toml");
    let out = train("b", "bad.toml");
    let t = text(&out);
    assert!(
        !out.status.success() && t.contains("eval.layout") && t.contains("atlantis"),
        "{t}"
    );
}

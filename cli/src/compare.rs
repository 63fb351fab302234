//! `magail compare A B --seeds …`: two configurations' runs paired seed by seed — each
//! measure's mean [min, max] in either arm and the mean paired difference B − A with a 95 %
//! bootstrap interval over the seeds, read against the experts as the report reads its
//! tables (closest to the experts is best). One run decides nothing here: two runs of one
//! configuration have differed 5× in off-road frames, so an option is chosen from the paired
//! differences of several seeds.

use anyhow::{Context, Result, bail};
use magail_learner::eval::EvalReport;
use magail_learner::train::{BC_START_EVAL, TrainSummary};
use magail_model::rng::Rng;
use serde::Deserialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Where a seed goes in a run-directory template.
const SEED: &str = "{seed}";

#[derive(Debug, clap::Args)]
pub struct CompareArgs {
    /// Arm A's run directories, `{seed}` standing for the seed (e.g.
    /// `runs/q/default/seed-{seed}`). Each holds a finished `magail train` run (`eval.json`).
    pub a: String,
    /// Arm B's run directories, the same way.
    pub b: String,
    /// The seeds to pair (comma-separated); every one needs a finished run in both arms.
    #[arg(long, value_delimiter = ',', required = true)]
    pub seeds: Vec<u64>,
    /// A held-out evaluation to pair as well: NAME=FILE, FILE a `magail eval --json` output
    /// inside each run directory (e.g. `technical=held-technical.json`). Repeatable.
    #[arg(long = "held-out", value_name = "NAME=FILE")]
    pub held_out: Vec<String>,
    /// Bootstrap resamples of the seeds.
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub resamples: u64,
    /// Seed of the bootstrap's resampling.
    #[arg(long, default_value_t = 0)]
    pub bootstrap_seed: u64,
    /// Names of the two arms in the tables: `--names default,option`.
    #[arg(long, value_delimiter = ',', default_values = ["A", "B"])]
    pub names: Vec<String>,
}

/// Which way a measure is better.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Better {
    /// Less is better (the experts' value is 0 or the measure is a divergence from them).
    Lower,
    /// Closer to the experts' value on the same episodes is better.
    Closer(f64),
}

impl Better {
    fn gap(self, v: f64) -> f64 {
        match self {
            Better::Lower => v,
            Better::Closer(x) => (v - x).abs(),
        }
    }
}

/// One measure of one run.
#[derive(Clone, Debug)]
struct Scored {
    name: String,
    value: f64,
    better: Better,
}

/// One run's measures, in table order, and what the per-seed table shows of it.
#[derive(Debug)]
struct RunScores {
    measures: Vec<Scored>,
    chosen_iteration: Option<usize>,
    experts_km: f64,
}

impl RunScores {
    fn get(&self, name: &str) -> Option<&Scored> {
        self.measures.iter().find(|m| m.name == name)
    }
}

/// A `magail eval --json` file: the policy and the experts on the same episodes.
#[derive(Deserialize)]
struct HeldOutEval {
    policy: EvalReport,
    experts: EvalReport,
}

fn share(policy_km: f64, experts_km: f64) -> f64 {
    100.0 * policy_km / experts_km
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not what it should be", path.display()))
}

fn distance_name(prefix: &str) -> String {
    format!("{prefix}distance (% of the experts')")
}

fn run_scores(dir: &Path, held_out: &[(String, String)]) -> Result<RunScores> {
    let summary: TrainSummary = read_json(&dir.join("eval.json"))
        .with_context(|| format!("{} is not a finished run", dir.display()))?;
    let (e, x) = (&summary.eval.emergent, &summary.experts.emergent);
    if x.distance_km.is_nan() || x.distance_km <= 0.0 {
        bail!(
            "{}: the experts' distance is {} km, so no share of it can be taken",
            dir.join("eval.json").display(),
            x.distance_km
        );
    }
    let mean_kl = summary.eval.kl.values().sum::<f64>() / summary.eval.kl.len().max(1) as f64;
    let mut measures = vec![
        Scored {
            name: distance_name(""),
            value: share(e.distance_km, x.distance_km),
            better: Better::Closer(100.0),
        },
        Scored {
            name: "off-road frames".into(),
            value: e.offroad_frames,
            better: Better::Lower,
        },
        Scored {
            name: "collisions".into(),
            value: e.collisions,
            better: Better::Lower,
        },
        Scored {
            name: "lane changes".into(),
            value: e.lane_changes,
            better: Better::Closer(x.lane_changes),
        },
        Scored {
            name: "hard brakes".into(),
            value: e.hard_brakes,
            better: Better::Closer(x.hard_brakes),
        },
        Scored {
            name: "mean KL".into(),
            value: mean_kl,
            better: Better::Lower,
        },
    ];
    // The BC start is evaluated on the run's own episodes, so the run's experts are its
    // reference too. Older runs and non-GAIL methods have none.
    let start_path = dir.join(BC_START_EVAL);
    if start_path.exists() {
        let start: EvalReport = read_json(&start_path)?;
        measures.push(Scored {
            name: distance_name("BC start: "),
            value: share(start.emergent.distance_km, x.distance_km),
            better: Better::Closer(100.0),
        });
        measures.push(Scored {
            name: "BC start: off-road frames".into(),
            value: start.emergent.offroad_frames,
            better: Better::Lower,
        });
    }
    for (name, file) in held_out {
        let path = dir.join(file);
        let h: HeldOutEval = read_json(&path)
            .with_context(|| format!("held-out evaluation `{name}` of {}", dir.display()))?;
        if h.experts.emergent.distance_km.is_nan() || h.experts.emergent.distance_km <= 0.0 {
            bail!("{}: the experts' distance is not positive", path.display());
        }
        measures.push(Scored {
            name: distance_name(&format!("{name}: ")),
            value: share(
                h.policy.emergent.distance_km,
                h.experts.emergent.distance_km,
            ),
            better: Better::Closer(100.0),
        });
        measures.push(Scored {
            name: format!("{name}: off-road frames"),
            value: h.policy.emergent.offroad_frames,
            better: Better::Lower,
        });
    }
    Ok(RunScores {
        measures,
        chosen_iteration: summary.selection.map(|s| s.chosen.iteration),
        experts_km: x.distance_km,
    })
}

/// The mean of `d` and the 95 % percentile interval of that mean over `resamples` resamplings
/// of `d`'s entries with replacement (the seeds resampled, each keeping its pair).
pub fn bootstrap_mean(d: &[f64], resamples: usize, seed: u64) -> (f64, f64, f64) {
    let n = d.len();
    let mean = d.iter().sum::<f64>() / n as f64;
    let mut rng = Rng::new(seed);
    let mut means: Vec<f64> = (0..resamples.max(1))
        .map(|_| (0..n).map(|_| d[rng.below(n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((means.len() - 1) as f64 * q).round() as usize];
    (mean, at(0.025), at(0.975))
}

fn template_dir(template: &str, seed: u64) -> PathBuf {
    PathBuf::from(template.replace(SEED, &seed.to_string()))
}

/// The whole comparison as Markdown (what `magail compare` prints).
fn compare(args: &CompareArgs) -> Result<String> {
    let [name_a, name_b] = match args.names.as_slice() {
        [a, b] => [a, b],
        other => bail!(
            "--names takes two names, A's and B's (e.g. default,option), not {}",
            other.len()
        ),
    };
    for (arm, t) in [(name_a, &args.a), (name_b, &args.b)] {
        if !t.contains(SEED) {
            bail!(
                "arm {arm} (`{t}`) has no `{SEED}`: each seed's run directory is the template \
                 with `{SEED}` replaced by the seed, e.g. `runs/q/default/seed-{SEED}`"
            );
        }
    }
    let mut seeds = args.seeds.clone();
    seeds.sort_unstable();
    if let Some(w) = seeds.windows(2).find(|w| w[0] == w[1]) {
        bail!("seed {} is listed twice in --seeds", w[0]);
    }
    let held_out: Vec<(String, String)> = args
        .held_out
        .iter()
        .map(|h| match h.split_once('=') {
            Some((n, f)) if !n.is_empty() && !f.is_empty() => Ok((n.to_string(), f.to_string())),
            _ => bail!("--held-out `{h}` is not NAME=FILE (e.g. technical=held-technical.json)"),
        })
        .collect::<Result<_>>()?;
    let mut pairs = Vec::with_capacity(args.seeds.len());
    let mut notes = String::new();
    for &seed in &args.seeds {
        let a = run_scores(&template_dir(&args.a, seed), &held_out)
            .with_context(|| format!("arm {name_a}, seed {seed}"))?;
        let b = run_scores(&template_dir(&args.b, seed), &held_out)
            .with_context(|| format!("arm {name_b}, seed {seed}"))?;
        if (a.experts_km - b.experts_km).abs() > 1e-9 * a.experts_km.abs().max(1.0) {
            let _ = writeln!(
                notes,
                "- seed {seed}: the experts drove {:.4} km in {name_a}'s evaluation and {:.4} km \
                 in {name_b}'s, so the two were not evaluated on the same episodes and this pair \
                 is not like for like.",
                a.experts_km, b.experts_km
            );
        }
        pairs.push((seed, a, b));
    }
    let n = pairs.len();
    let mut out = String::new();
    let seed_list: Vec<String> = args.seeds.iter().map(u64::to_string).collect();
    let _ = writeln!(
        out,
        "Paired over {n} seeds ({}): {name_a} = `{}`, {name_b} = `{}`.\n",
        seed_list.join(", "),
        args.a,
        args.b
    );
    let _ = writeln!(
        out,
        "| seed | {name_a}: chosen iteration, distance, off-road, collisions | {name_b}: the same |"
    );
    let _ = writeln!(out, "|---:|---|---|");
    let cell = |r: &RunScores| {
        let v = |k: &str| r.get(k).map_or(f64::NAN, |m| m.value);
        format!(
            "{}{:.1} %, {:.1}, {:.2}",
            r.chosen_iteration
                .map_or(String::new(), |i| format!("{i}, ")),
            v(&distance_name("")),
            v("off-road frames"),
            v("collisions")
        )
    };
    for (seed, a, b) in &pairs {
        let _ = writeln!(out, "| {seed} | {} | {} |", cell(a), cell(b));
    }
    let _ = writeln!(
        out,
        "\n| measure | {name_a} mean [min, max] | {name_b} mean [min, max] | {name_b} − {name_a} \
         [95 % bootstrap] | closer to the experts: {name_b} / {name_a} / tie |"
    );
    let _ = writeln!(out, "|---|---:|---:|---:|---:|");
    // Every measure any run has, in the order they first appear; a measure is paired only
    // where every run of both arms has it.
    let mut names: Vec<&str> = Vec::new();
    for r in pairs.iter().flat_map(|(_, a, b)| [a, b]) {
        for m in &r.measures {
            if !names.contains(&m.name.as_str()) {
                names.push(&m.name);
            }
        }
    }
    let mut left_out = Vec::new();
    for name in names {
        let both: Option<Vec<(&Scored, &Scored)>> = pairs
            .iter()
            .map(|(_, a, b)| Some((a.get(name)?, b.get(name)?)))
            .collect();
        let Some(both) = both else {
            left_out.push(name);
            continue;
        };
        let stats = |v: Vec<f64>| {
            let (mean, lo, hi) = crate::seeds::mean_min_max(&v);
            format!("{mean:.2} [{lo:.2}, {hi:.2}]")
        };
        let diffs: Vec<f64> = both.iter().map(|(a, b)| b.value - a.value).collect();
        let (mean, lo, hi) = bootstrap_mean(&diffs, args.resamples as usize, args.bootstrap_seed);
        let (mut b_closer, mut a_closer) = (0, 0);
        for (a, b) in &both {
            let (ga, gb) = (a.better.gap(a.value), b.better.gap(b.value));
            if gb < ga {
                b_closer += 1;
            } else if ga < gb {
                a_closer += 1;
            }
        }
        let _ = writeln!(
            out,
            "| {name} | {} | {} | {mean:+.2} [{lo:+.2}, {hi:+.2}] | {b_closer} / {a_closer} / {} |",
            stats(both.iter().map(|(a, _)| a.value).collect()),
            stats(both.iter().map(|(_, b)| b.value).collect()),
            n - b_closer - a_closer
        );
    }
    for name in left_out {
        let _ = writeln!(notes, "- {name}: not in every run of both arms, left out.");
    }
    if !notes.is_empty() {
        let _ = write!(out, "\n{notes}");
    }
    Ok(out)
}

pub fn run(args: CompareArgs) -> Result<()> {
    print!("{}", compare(&args)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_sim::metrics::Emergent;
    use std::collections::BTreeMap;

    #[test]
    fn two_seeds_give_the_interval_between_their_differences() {
        // Resampling two values: each extreme mean has probability 1/4 > 2.5 %, so the
        // percentile interval is exactly [min, max].
        let (mean, lo, hi) = bootstrap_mean(&[-1.0, 3.0], 10_000, 7);
        assert_eq!((mean, lo, hi), (1.0, -1.0, 3.0));
        assert_eq!(bootstrap_mean(&[2.5; 6], 1000, 1), (2.5, 2.5, 2.5));
    }

    #[test]
    fn the_interval_matches_the_exact_bootstrap_distribution() {
        // All 4^4 = 256 equally likely resamples of four values enumerated: their means'
        // 2.5 % and 97.5 % quantiles against 20 000 random resamples.
        let d = [0.0, 1.0, 2.0, 9.0];
        let mut exact = Vec::new();
        for i in 0..256usize {
            exact.push((0..4).map(|k| d[(i >> (2 * k)) & 3]).sum::<f64>() / 4.0);
        }
        exact.sort_by(f64::total_cmp);
        let cdf = |x: f64| exact.iter().filter(|&&m| m <= x).count() as f64 / 256.0;
        let quantile = |q: f64| {
            let atom = *exact.iter().find(|&&m| cdf(m) >= q).unwrap();
            // The atoms either side are far enough from q (≥ 4 standard errors at 20 000
            // resamples) for the random resamples to land on the same atom.
            let below = exact
                .iter()
                .rev()
                .find(|&&m| m < atom)
                .map_or(0.0, |&m| cdf(m));
            assert!(
                below < q - 0.005 && cdf(atom) > q + 0.005,
                "q {q}: {below} {}",
                cdf(atom)
            );
            atom
        };
        let (lo_exact, hi_exact) = (quantile(0.025), quantile(0.975));
        assert_eq!((lo_exact, hi_exact), (0.5, 7.0));
        let (mean, lo, hi) = bootstrap_mean(&d, 20_000, 3);
        assert_eq!(mean, 3.0);
        assert_eq!((lo, hi), (lo_exact, hi_exact));
        assert_eq!(bootstrap_mean(&d, 20_000, 3), (mean, lo, hi), "seeded");
    }

    fn report(km: f64, off: f64) -> EvalReport {
        EvalReport {
            agent: "ma-gail".into(),
            episodes: 20,
            kl: BTreeMap::from([("speed".to_string(), 0.1), ("accel".to_string(), 0.3)]),
            emergent: Emergent {
                lane_changes: 1.0,
                offroad_frames: off,
                collisions: 0.1,
                hard_brakes: 2.0,
                distance_km: km,
            },
        }
    }

    fn write_run(dir: &Path, km: f64, off: f64, experts_km: f64) {
        std::fs::create_dir_all(dir).unwrap();
        let summary = TrainSummary {
            algo: "ma-gail".into(),
            variant: "ma-gail".into(),
            bc: None,
            iterations: 20,
            eval: report(km, off),
            experts: report(experts_km, 0.0),
            world: String::new(),
            selection: None,
            seconds: 1.0,
        };
        std::fs::write(
            dir.join("eval.json"),
            serde_json::to_string(&summary).unwrap(),
        )
        .unwrap();
        let held = serde_json::json!({ "policy": report(km / 2.0, off + 10.0), "experts": report(1.0, 0.0) });
        std::fs::write(dir.join("held.json"), held.to_string()).unwrap();
    }

    fn args(root: &Path, seeds: &[u64]) -> CompareArgs {
        CompareArgs {
            a: root.join("a/seed-{seed}").display().to_string(),
            b: root.join("b/seed-{seed}").display().to_string(),
            seeds: seeds.to_vec(),
            held_out: vec!["technical=held.json".into()],
            resamples: 1000,
            bootstrap_seed: 0,
            names: vec!["default".into(), "option".into()],
        }
    }

    #[test]
    fn compare_pairs_each_seed_and_reads_every_measure_against_the_experts() {
        let root = tempfile::tempdir().unwrap();
        for (s, km) in [(0u64, 0.8), (1, 0.9), (2, 1.0)] {
            write_run(&root.path().join(format!("a/seed-{s}")), km, 4.0, 1.0);
            // B: 0.1 km further — closer to the experts' 1.0 km on seeds 0 and 1, past it on
            // seed 2 where A drove exactly as far — and one off-road frame fewer.
            write_run(&root.path().join(format!("b/seed-{s}")), km + 0.1, 3.0, 1.0);
        }
        let out = compare(&args(root.path(), &[0, 1, 2])).unwrap();
        let line = |start: &str| {
            out.lines()
                .find(|l| l.starts_with(start))
                .unwrap_or_else(|| panic!("no `{start}` row in\n{out}"))
                .to_string()
        };
        let distance = line("| distance (% of the experts')");
        assert!(distance.contains("| 90.00 [80.00, 100.00] | 100.00 [90.00, 110.00] | +10.00 [+10.00, +10.00] | 2 / 1 / 0 |"), "{distance}");
        let off = line("| off-road frames");
        assert!(
            off.contains("| -1.00 [-1.00, -1.00] | 3 / 0 / 0 |"),
            "{off}"
        );
        let kl = line("| mean KL");
        assert!(
            kl.contains("| 0.20 [0.20, 0.20] |") && kl.contains("| 0 / 0 / 3 |"),
            "{kl}"
        );
        let held = line("| technical: off-road frames");
        assert!(
            held.contains("| 14.00 [14.00, 14.00] | 13.00 [13.00, 13.00] |"),
            "{held}"
        );
        assert!(
            out.contains("| 1 | 90.0 %, 4.0, 0.10 | 100.0 %, 3.0, 0.10 |"),
            "{out}"
        );
        assert!(
            !out.contains("BC start"),
            "no run has a BC start evaluation"
        );
    }

    #[test]
    fn bad_arguments_and_missing_runs_are_named() {
        let root = tempfile::tempdir().unwrap();
        for s in [0u64, 1] {
            write_run(&root.path().join(format!("a/seed-{s}")), 0.9, 1.0, 1.0);
        }
        write_run(&root.path().join("b/seed-0"), 0.9, 1.0, 1.02);
        let err = |a: CompareArgs| format!("{:#}", compare(&a).unwrap_err());
        let e = err(args(root.path(), &[0, 1]));
        assert!(
            e.contains("arm option, seed 1") && e.contains("b/seed-1/eval.json"),
            "{e}"
        );
        let mut three = args(root.path(), &[0]);
        three.names.push("third".into());
        assert!(err(three).contains("--names takes two names"));
        let e = err(args(root.path(), &[0, 0]));
        assert!(e.contains("seed 0 is listed twice"), "{e}");
        let mut no_seed = args(root.path(), &[0]);
        no_seed.b = root.path().join("b").display().to_string();
        assert!(err(no_seed).contains("has no `{seed}`"));
        let mut bad_held = args(root.path(), &[0]);
        bad_held.held_out = vec!["technical".into()];
        assert!(err(bad_held).contains("is not NAME=FILE"));
        let mut missing_held = args(root.path(), &[0]);
        missing_held.held_out = vec!["dense=held-dense.json".into()];
        let e = err(missing_held);
        assert!(
            e.contains("held-out evaluation `dense`") && e.contains("held-dense.json"),
            "{e}"
        );
        std::fs::write(root.path().join("b/seed-0/eval.json"), "{\"algo\": 3}").unwrap();
        let e = err(args(root.path(), &[0]));
        assert!(
            e.contains("b/seed-0/eval.json is not what it should be"),
            "{e}"
        );
    }

    #[test]
    fn pairs_evaluated_on_other_episodes_are_flagged() {
        let root = tempfile::tempdir().unwrap();
        write_run(&root.path().join("a/seed-0"), 0.9, 1.0, 1.0);
        write_run(&root.path().join("b/seed-0"), 0.9, 1.0, 1.02);
        let out = compare(&args(root.path(), &[0])).unwrap();
        assert!(out.contains("- seed 0: the experts drove 1.0000 km in default's evaluation and 1.0200 km in option's"), "{out}");
    }
}

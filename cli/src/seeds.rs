//! `magail report --seeds`: one report per seed, then what holds over seeds — every table as
//! mean and [min, max], per-seed CSVs, a dot per seed per method, each GAIL method beside its
//! own BC start, and the paper's closeness claims counted seed by seed.

use crate::methods::MethodResult;
use crate::tables::{Better, Table, Tables};
use anyhow::{Result, anyhow};
use magail_learner::config::TrainConfig;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// One seed's report: its seed, its methods' results and its tables.
pub type SeedReport = (u64, Vec<MethodResult>, Tables);

/// A table's rows over seeds: per row label, one value vector per seed (in seed order).
pub struct SeedTable {
    pub title: String,
    pub columns: Vec<(&'static str, Better, usize)>,
    pub rows: Vec<(String, Vec<Vec<f64>>)>,
    pub reference_rows: usize,
}

/// Mean, min and max of `v` (NaN for none).
pub fn mean_min_max(v: &[f64]) -> (f64, f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (mean, lo, hi)
}

/// Suffix of the row that holds a GAIL method's BC start.
const BC_START: &str = " — its BC start";

/// `table` of one seed with a "BC start" row under each GAIL method that has one.
fn with_bc_starts(table: &Table, results: &[MethodResult], kl: bool) -> Table {
    let mut rows = Vec::with_capacity(table.rows.len() * 2);
    for (label, vals) in &table.rows {
        rows.push((label.clone(), vals.clone()));
        let start = results
            .iter()
            .find(|r| r.method.label == label)
            .and_then(|r| r.bc_start.as_ref());
        if let Some(s) = start {
            let v = if kl {
                crate::tables::kl_row(&s.kl)
            } else {
                crate::tables::emergent_row(&s.emergent)
            };
            rows.push((format!("{label}{BC_START}"), v));
        }
    }
    Table {
        title: table.title.clone(),
        columns: table.columns.clone(),
        rows,
        reference_rows: table.reference_rows,
    }
}

impl SeedTable {
    /// The same table of every seed, row by row (a row missing in a seed is left out there).
    pub fn of(tables: &[Table]) -> SeedTable {
        let first = &tables[0];
        let rows = first
            .rows
            .iter()
            .map(|(label, _)| {
                let per_seed = tables
                    .iter()
                    .filter_map(|t| t.rows.iter().find(|r| &r.0 == label).map(|r| r.1.clone()))
                    .collect();
                (label.clone(), per_seed)
            })
            .collect();
        SeedTable {
            title: first.title.clone(),
            columns: first.columns.clone(),
            rows,
            reference_rows: first.reference_rows,
        }
    }

    /// Mean, min and max of column `j` of row `i` over seeds (finite values only).
    pub fn stats(&self, i: usize, j: usize) -> (f64, f64, f64) {
        let v: Vec<f64> = self.rows[i]
            .1
            .iter()
            .map(|s| s[j])
            .filter(|x| x.is_finite())
            .collect();
        mean_min_max(&v)
    }

    /// `method,seeds,<col>_mean,<col>_min,<col>_max,...`
    pub fn to_csv(&self) -> String {
        let mut s = String::from("method,seeds");
        for (c, _, _) in &self.columns {
            let _ = write!(s, ",{c} mean,{c} min,{c} max");
        }
        s.push('\n');
        for (i, (label, per_seed)) in self.rows.iter().enumerate() {
            let _ = write!(s, "{label},{}", per_seed.len());
            for j in 0..self.columns.len() {
                let (m, lo, hi) = self.stats(i, j);
                let _ = write!(s, ",{m},{lo},{hi}");
            }
            s.push('\n');
        }
        s
    }

    /// The table in Markdown, each cell "mean [min, max]"; bold = the best mean (lowest, or
    /// closest to the experts' mean), BC-start rows not competing.
    pub fn to_markdown(&self) -> String {
        let competing: Vec<usize> = (0..self.rows.len() - self.reference_rows)
            .filter(|&i| !self.rows[i].0.ends_with(BC_START))
            .collect();
        let reference = self.rows.len() - self.reference_rows;
        let best: Vec<Option<usize>> = (0..self.columns.len())
            .map(|j| {
                let key = |i: usize| {
                    let m = self.stats(i, j).0;
                    match self.columns[j].1 {
                        Better::Lower => m,
                        Better::ClosestToReference => (m - self.stats(reference, j).0).abs(),
                    }
                };
                competing
                    .iter()
                    .copied()
                    .filter(|&i| key(i).is_finite())
                    .min_by(|&a, &b| key(a).total_cmp(&key(b)))
            })
            .collect();
        let seeds = self.rows.first().map_or(0, |r| r.1.len());
        let mut s = format!(
            "**{}** — mean [min, max] over {seeds} seeds\n\n| Method |",
            self.title
        );
        for (c, b, _) in &self.columns {
            let arrow = match b {
                Better::Lower => "↓",
                Better::ClosestToReference => "≈",
            };
            let _ = write!(s, " {c} {arrow} |");
        }
        s.push_str("\n|---|");
        s.push_str(&"---:|".repeat(self.columns.len()));
        s.push('\n');
        for (i, (label, _)) in self.rows.iter().enumerate() {
            let _ = write!(s, "| {label} |");
            for (j, (_, _, prec)) in self.columns.iter().enumerate() {
                let (m, lo, hi) = self.stats(i, j);
                let cell = format!("{m:.prec$} [{lo:.prec$}, {hi:.prec$}]");
                if best[j] == Some(i) {
                    let _ = write!(s, " **{cell}** |");
                } else {
                    let _ = write!(s, " {cell} |");
                }
            }
            s.push('\n');
        }
        s
    }

    /// `seed,method,<cols>`: every seed's row as it was measured.
    pub fn per_seed_csv(&self, seeds: &[u64]) -> String {
        let mut s = String::from("seed,method");
        for (c, _, _) in &self.columns {
            let _ = write!(s, ",{c}");
        }
        s.push('\n');
        for (label, per_seed) in &self.rows {
            for (seed, vals) in seeds.iter().zip(per_seed) {
                let _ = write!(s, "{seed},{label}");
                for v in vals {
                    let _ = write!(s, ",{v}");
                }
                s.push('\n');
            }
        }
        s
    }
}

/// Writes the multi-seed tables, per-seed CSVs, the seed figure and report.md into `out`.
pub fn write_multi_seed(
    out: &Path,
    preset: &str,
    commit: &str,
    cfg: &TrainConfig,
    per_seed: &[SeedReport],
) -> Result<()> {
    if per_seed.is_empty() {
        return Err(anyhow!("no seeds to report"));
    }
    let seeds: Vec<u64> = per_seed.iter().map(|p| p.0).collect();
    let pick = |f: &dyn Fn(&SeedReport) -> Table| -> SeedTable {
        SeedTable::of(&per_seed.iter().map(f).collect::<Vec<_>>())
    };
    let kl = pick(&|p| with_bc_starts(&p.2.kl, &p.1, true));
    let emergent = pick(&|p| with_bc_starts(&p.2.emergent, &p.1, false));
    let ablation = pick(&|p| p.2.ablation.clone());
    let write = |name: &str, text: &str| {
        magail_learner::train::write_atomic(&out.join(name), text.as_bytes())
            .map_err(|e| anyhow!(e))
    };
    std::fs::create_dir_all(out.join("per-seed"))?;
    std::fs::create_dir_all(out.join("figures"))?;
    for (name, t) in [
        ("kl", &kl),
        ("emergent", &emergent),
        ("ablation", &ablation),
    ] {
        write(&format!("{name}.csv"), &t.to_csv())?;
        write(&format!("per-seed/{name}.csv"), &t.per_seed_csv(&seeds))?;
    }
    seed_dots(&out.join("figures").join("seeds.png"), &emergent)
        .map_err(|e| anyhow!("drawing figures/seeds.png: {e}"))?;

    let command: Vec<String> = std::env::args().collect();
    let mut md = format!(
        "# MA-GAIL comparison report over {} seeds\n\n\
         - command: `{}`\n- commit: `{commit}`\n- preset: `{preset}`, seeds {}, {} demos per \
         expert style, {} GAIL iterations of {} episodes, {} held-out episodes per seed, {} \
         actions for every method\n- each seed's own report: `seed-S/report.md`; the values \
         of every seed: `per-seed/*.csv`\n\n",
        seeds.len(),
        command.join(" "),
        seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        cfg.demos_per_style,
        cfg.gail.iterations,
        cfg.gail.batch_episodes,
        cfg.eval_episodes,
        cfg.eval_actions.name(),
    );
    md.push_str(&kl.to_markdown());
    md.push('\n');
    md.push_str(&emergent.to_markdown());
    md.push('\n');
    if ablation.rows.len() > ablation.reference_rows {
        md.push_str(&ablation.to_markdown());
        md.push('\n');
    }
    md.push_str("![one dot per seed](figures/seeds.png)\n\n## What holds over seeds\n\n");
    md.push_str(&claims(&kl, &emergent));
    md.push_str(&chosen_iterates(per_seed));
    write("report.md", &md)
}

/// Which iterate model selection chose for each GAIL method on each seed (`[selection]`);
/// empty when no run used it.
pub fn chosen_iterates(per_seed: &[SeedReport]) -> String {
    let mut by_method: Vec<(&str, Vec<String>)> = Vec::new();
    for (seed, results, _) in per_seed {
        for r in results {
            let Some(sel) = &r.summary.selection else {
                continue;
            };
            let entry = format!("seed {seed}: {}", sel.chosen.iteration);
            match by_method.iter_mut().find(|(l, _)| *l == r.method.label) {
                Some((_, v)) => v.push(entry),
                None => by_method.push((r.method.label, vec![entry])),
            }
        }
    }
    let mut s = String::new();
    if by_method.is_empty() {
        return s;
    }
    let iterations = per_seed
        .iter()
        .flat_map(|p| &p.1)
        .find(|r| r.summary.selection.is_some())
        .map_or(0, |r| r.summary.iterations);
    let _ = writeln!(
        s,
        "\nThe iterate each GAIL method's result is (of {iterations}; 0 = its BC start), chosen \
         on validation episodes — never the held-out ones above:\n"
    );
    for (label, entries) in by_method {
        let _ = writeln!(s, "- {label}: {}", entries.join(", "));
    }
    s
}

/// Row index of `label`.
fn row(t: &SeedTable, label: &str) -> Option<usize> {
    t.rows.iter().position(|r| r.0 == label)
}

/// The paper's claims, counted: MA-GAIL's mean KL against each other method's per quantity;
/// and on how many seeds each GAIL method beat its own BC start: further, with no more
/// off-road frames.
pub fn claims(kl: &SeedTable, emergent: &SeedTable) -> String {
    let mut s = String::new();
    let ours = kl
        .rows
        .iter()
        .position(|r| r.0.starts_with("MA-GAIL") && !r.0.ends_with(BC_START));
    if let Some(m) = ours {
        let _ = writeln!(
            s,
            "KL to the experts, {} against each method (mean over seeds; lower is closer):\n",
            kl.rows[m].0
        );
        for (i, (label, _)) in kl.rows.iter().enumerate() {
            if i == m || label.ends_with(BC_START) {
                continue;
            }
            let wins: Vec<&str> = (0..kl.columns.len())
                .filter(|&j| kl.stats(m, j).0 < kl.stats(i, j).0)
                .map(|j| kl.columns[j].0)
                .collect();
            let _ = writeln!(
                s,
                "- vs {label}: closer on {}/{} quantities{}",
                wins.len(),
                kl.columns.len(),
                if wins.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", wins.join(", "))
                }
            );
        }
        s.push('\n');
    }
    let col = |name: &str| emergent.columns.iter().position(|c| c.0 == name);
    if let (Some(km), Some(off)) = (col("Traverse km"), col("Off-road frames")) {
        for (i, (label, per_seed)) in emergent.rows.iter().enumerate() {
            let Some(start) = row(emergent, &format!("{label}{BC_START}")) else {
                continue;
            };
            let starts = &emergent.rows[start].1;
            let better = per_seed
                .iter()
                .zip(starts)
                .filter(|(f, b)| f[km] > b[km] && f[off] <= b[off])
                .count();
            let _ = writeln!(
                s,
                "- {label} beats its own BC start (further, and no more off-road frames) on {better} of {} seeds (mean km {:.3} vs {:.3}, off-road frames {:.1} vs {:.1})",
                per_seed.len(),
                emergent.stats(i, km).0,
                emergent.stats(start, km).0,
                emergent.stats(i, off).0,
                emergent.stats(start, off).0,
            );
        }
    }
    s
}

/// Distance and off-road frames, one dot per seed per method, the experts' mean as a line.
/// Methods run down the vertical axis so their names stay horizontal and legible (the
/// bitmap backend's font cannot rotate text).
fn seed_dots(path: &Path, t: &SeedTable) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    crate::figures::ensure_font().map_err(|e| e.to_string())?;
    let panels = [
        ("Traverse km", "distance per trajectory (km)"),
        ("Off-road frames", "off-road frames per trajectory"),
    ];
    let methods: Vec<usize> = (0..t.rows.len() - t.reference_rows).collect();
    let n = methods.len();
    // The first method on top: row k of `methods` is drawn at height n - 1 - k.
    let height_of = |k: usize| (n - 1 - k) as f64;
    let image_height = (90 + 34 * n.max(1)) as u32;
    let root = BitMapBackend::new(path, (1200, image_height)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((1, 2));
    let reference = t.rows.len() - t.reference_rows;
    let colours: BTreeMap<&str, RGBColor> = crate::methods::METHODS
        .iter()
        .map(|m| {
            let (r, g, b) = crate::methods::colour_of(m.variant);
            (m.label, RGBColor(r, g, b))
        })
        .collect();
    for (area, (col, caption)) in areas.iter().zip(panels) {
        let Some(j) = t.columns.iter().position(|c| c.0 == col) else {
            continue;
        };
        let vals = t
            .rows
            .iter()
            .flat_map(|r| r.1.iter().map(move |s| s[j]))
            .filter(|v| v.is_finite());
        let (lo, hi) = vals.fold((0.0f64, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
        let hi = if hi > lo { hi * 1.08 } else { lo + 1.0 };
        let mut chart = ChartBuilder::on(area)
            .caption(caption, (crate::figures::FONT, 18))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(215)
            .build_cartesian_2d(lo..hi, -0.5..(n as f64 - 0.5))?;
        let labels: Vec<String> = methods.iter().map(|&i| t.rows[i].0.clone()).collect();
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(n.max(1))
            .y_label_formatter(&|y| {
                let h = y.round();
                if (y - h).abs() < 1e-6 && h >= 0.0 && (h as usize) < n {
                    labels[n - 1 - h as usize].clone()
                } else {
                    String::new()
                }
            })
            .label_style((crate::figures::FONT, 12))
            .draw()?;
        if reference < t.rows.len() {
            let e = t.stats(reference, j).0;
            chart.draw_series(LineSeries::new(
                [(e, -0.5), (e, n as f64 - 0.5)],
                BLACK.stroke_width(1),
            ))?;
        }
        for (k, &i) in methods.iter().enumerate() {
            let base = t.rows[i].0.trim_end_matches(BC_START);
            let c = colours.get(base).copied().unwrap_or(RGBColor(128, 128, 0));
            let seeds = t.rows[i].1.len().max(1) as f64;
            chart.draw_series(
                t.rows[i]
                    .1
                    .iter()
                    .enumerate()
                    .filter(|(_, s)| s[j].is_finite())
                    .map(|(q, s)| {
                        let y = height_of(k) + 0.3 * (q as f64 / seeds - 0.5);
                        Circle::new((s[j], y), 4, c.filled())
                    }),
            )?;
        }
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(rows: Vec<(&str, Vec<f64>)>) -> Table {
        Table {
            title: "t".into(),
            columns: vec![
                ("km", Better::ClosestToReference, 2),
                ("kl", Better::Lower, 2),
            ],
            rows: rows.into_iter().map(|(l, v)| (l.to_string(), v)).collect(),
            reference_rows: 1,
        }
    }

    /// Means and ranges over seeds are those of the per-seed values; bold goes to the best
    /// mean (closest to the experts' mean, or lowest), never to a BC-start row.
    #[test]
    fn seed_tables_aggregate_each_row_and_bold_the_best_mean() {
        let t = SeedTable::of(&[
            table(vec![
                ("A", vec![0.9, 1.0]),
                ("A — its BC start", vec![1.0, 0.0]),
                ("B", vec![0.5, 2.0]),
                ("Experts", vec![1.0, f64::NAN]),
            ]),
            table(vec![
                ("A", vec![0.7, 3.0]),
                ("A — its BC start", vec![1.0, 0.0]),
                ("B", vec![0.6, 1.0]),
                ("Experts", vec![1.2, f64::NAN]),
            ]),
        ]);
        let (m, lo, hi) = t.stats(0, 0);
        assert!((m - 0.8).abs() < 1e-12 && lo == 0.7 && hi == 0.9);
        let md = t.to_markdown();
        assert!(
            md.contains("| A | **0.80 [0.70, 0.90]** | 2.00 [1.00, 3.00] |"),
            "{md}"
        );
        assert!(
            md.contains("| B | 0.55 [0.50, 0.60] | **1.50 [1.00, 2.00]** |"),
            "{md}"
        );
        assert!(md.contains("over 2 seeds"), "{md}");
        let csv = t.per_seed_csv(&[3, 8]);
        assert!(csv.contains("3,A,0.9,1\n8,A,0.7,3\n"), "{csv}");
        assert!(t.to_csv().contains("A,2,0.8"), "{}", t.to_csv());
    }
}

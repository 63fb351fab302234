//! The paper's three tables (KL divergences, emergent behaviour, ablations) built from the
//! methods' results, as CSV and Markdown; the single-seed report and the multi-seed summary
//! both write them.

use crate::methods::MethodResult;
use magail_learner::config::Algo;

/// Which value of a column is best (set in bold).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Better {
    Lower,
    /// Closest to the first reference row (the experts): the paper's Table 3 reads its
    /// emergent measures against the human row, so neither fewer lane changes nor more
    /// distance is better in itself.
    ClosestToReference,
}

/// One table of the report.
#[derive(Clone, Debug)]
pub struct Table {
    pub title: String,
    pub columns: Vec<(&'static str, Better, usize)>,
    pub rows: Vec<(String, Vec<f64>)>,
    /// Rows shown for reference but not competing for the bold (the experts).
    pub reference_rows: usize,
}

impl Table {
    /// CSV with every value in its shortest exact form.
    pub fn to_csv(&self) -> String {
        let mut s = String::from("method");
        for (c, _, _) in &self.columns {
            s.push(',');
            s.push_str(c);
        }
        s.push('\n');
        for (label, vals) in &self.rows {
            s.push_str(label);
            for v in vals {
                s.push_str(&format!(",{v}"));
            }
            s.push('\n');
        }
        s
    }

    pub fn to_markdown(&self) -> String {
        let competing = self.rows.len() - self.reference_rows;
        let best: Vec<Option<f64>> = (0..self.columns.len())
            .map(|j| {
                let vals = self.rows[..competing]
                    .iter()
                    .map(|r| r.1[j])
                    .filter(|v| v.is_finite());
                match self.columns[j].1 {
                    Better::Lower => vals.reduce(f64::min),
                    Better::ClosestToReference => {
                        let target = self.rows.get(competing).map(|r| r.1[j])?;
                        vals.min_by(|a, b| (a - target).abs().total_cmp(&(b - target).abs()))
                    }
                }
            })
            .collect();
        let mut s = format!("**{}**\n\n| Method |", self.title);
        for (c, b, _) in &self.columns {
            let arrow = match b {
                Better::Lower => "↓",
                Better::ClosestToReference => "≈",
            };
            s.push_str(&format!(" {c} {arrow} |"));
        }
        s.push_str("\n|---|");
        s.push_str(&"---:|".repeat(self.columns.len()));
        s.push('\n');
        for (i, (label, vals)) in self.rows.iter().enumerate() {
            s.push_str(&format!("| {label} |"));
            for (j, v) in vals.iter().enumerate() {
                let text = format!("{v:.*}", self.columns[j].2);
                let bold = i < competing
                    && competing > 1
                    && best[j].is_some_and(|b| format!("{b:.*}", self.columns[j].2) == text);
                if bold {
                    s.push_str(&format!(" **{text}** |"));
                } else {
                    s.push_str(&format!(" {text} |"));
                }
            }
            s.push('\n');
        }
        s
    }
}

/// The paper's three tables.
#[derive(Debug)]
pub struct Tables {
    pub kl: Table,
    pub emergent: Table,
    pub ablation: Table,
}

const KL_COLUMNS: [(&str, &str); 5] = [
    ("speed", "Speed"),
    ("accel", "Acceleration"),
    ("turn_rate", "Turn rate"),
    ("jerk", "Jerk"),
    ("ittc", "iTTC"),
];

fn emergent_columns() -> Vec<(&'static str, Better, usize)> {
    vec![
        ("Lane changes", Better::ClosestToReference, 2),
        ("Off-road frames", Better::ClosestToReference, 1),
        ("Hard brakes", Better::ClosestToReference, 2),
        ("Traverse km", Better::ClosestToReference, 3),
        ("Collisions", Better::ClosestToReference, 2),
    ]
}

pub fn emergent_row(e: &magail_sim::metrics::Emergent) -> Vec<f64> {
    vec![
        e.lane_changes,
        e.offroad_frames,
        e.hard_brakes,
        e.distance_km,
        e.collisions,
    ]
}

/// The KL table's values of an evaluation, in column order (NaN where undefined).
pub fn kl_row(kl: &std::collections::BTreeMap<String, f64>) -> Vec<f64> {
    KL_COLUMNS
        .iter()
        .map(|(k, _)| kl.get(*k).copied().unwrap_or(f64::NAN))
        .collect()
}

impl Tables {
    pub fn of(results: &[MethodResult], frames: usize) -> Tables {
        let main: Vec<&MethodResult> = results.iter().filter(|r| !r.method.is_ablation()).collect();
        let kl = Table {
            title: "KL divergence between each method and the experts (lower is closer)".into(),
            columns: KL_COLUMNS
                .iter()
                .map(|(_, c)| (*c, Better::Lower, 3))
                .collect(),
            rows: main
                .iter()
                .map(|r| (r.method.label.to_string(), kl_row(&r.summary.eval.kl)))
                .collect(),
            reference_rows: 0,
        };
        let mut rows: Vec<(String, Vec<f64>)> = main
            .iter()
            .map(|r| {
                (
                    r.method.label.to_string(),
                    emergent_row(&r.summary.eval.emergent),
                )
            })
            .collect();
        let experts = results.first().map(|r| &r.summary.experts);
        if let Some(x) = experts {
            rows.push(("Experts (human row)".into(), emergent_row(&x.emergent)));
        }
        let emergent = Table {
            title: format!(
                "Emergent behaviour per {frames}-frame trajectory (mean of the evaluation episodes; bold = closest to the experts)"
            ),
            columns: emergent_columns(),
            rows,
            reference_rows: usize::from(experts.is_some()),
        };
        // Ablations first, the full model last, as in the paper; camera, then features.
        let mut abl: Vec<&MethodResult> = Vec::new();
        for camera in [true, false] {
            let start = abl.len();
            abl.extend(
                results
                    .iter()
                    .filter(|r| r.method.is_ablation() && r.method.camera == camera),
            );
            if abl.len() > start {
                abl.extend(results.iter().filter(|r| {
                    r.method.algo == Algo::MaGail
                        && !r.method.is_ablation()
                        && r.method.camera == camera
                }));
            }
        }
        let mut ablation_rows: Vec<(String, Vec<f64>)> = abl
            .iter()
            .map(|r| {
                let label = match (r.method.is_ablation(), r.method.camera) {
                    (true, _) => r.method.label.to_string(),
                    (false, true) => "MA-GAIL (full)".to_string(),
                    (false, false) => "MA-GAIL full (features)".to_string(),
                };
                (label, emergent_row(&r.summary.eval.emergent))
            })
            .collect();
        // The experts' row is what every ablation is read against (closest is best).
        let experts = abl
            .first()
            .map(|r| emergent_row(&r.summary.experts.emergent));
        let reference_rows = usize::from(experts.is_some());
        ablation_rows.extend(experts.map(|e| ("Experts".to_string(), e)));
        let ablation = Table {
            title: "Ablations of MA-GAIL (emergent behaviour; bold = closest to the experts)"
                .into(),
            columns: emergent_columns(),
            rows: ablation_rows,
            reference_rows,
        };
        Tables {
            kl,
            emergent,
            ablation,
        }
    }

    pub fn all(&self) -> [(&'static str, &Table); 3] {
        [
            ("kl", &self.kl),
            ("emergent", &self.emergent),
            ("ablation", &self.ablation),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table() -> Table {
        Table {
            title: "t".into(),
            columns: vec![
                ("a", Better::Lower, 2),
                ("b", Better::ClosestToReference, 1),
            ],
            rows: vec![
                ("x".into(), vec![0.5, 1.0]),
                ("y".into(), vec![0.25, 3.0]),
                ("ref".into(), vec![0.0, 9.0]),
            ],
            reference_rows: 1,
        }
    }

    #[test]
    fn markdown_bolds_the_best_competing_value_per_column() {
        let md = table().to_markdown();
        assert!(md.contains("| y | **0.25** | **3.0** |"), "{md}");
        assert!(md.contains("| x | 0.50 | 1.0 |"), "{md}");
        // The reference row is better in both columns but never bold.
        assert!(md.contains("| ref | 0.00 | 9.0 |"), "{md}");
        assert!(md.contains("a ↓") && md.contains("b ≈"), "{md}");
    }

    /// An emergent column's best value is the one closest to the experts' row, whether the
    /// experts have more or less of it (issue #20: the paper's Table 3 reads against the
    /// human row).
    #[test]
    fn emergent_columns_bold_the_value_closest_to_the_experts() {
        let t = Table {
            title: "t".into(),
            columns: vec![
                ("lanes", Better::ClosestToReference, 2),
                ("km", Better::ClosestToReference, 3),
            ],
            rows: vec![
                ("fewest".into(), vec![0.10, 1.200]),
                ("closest".into(), vec![1.30, 0.950]),
                ("most".into(), vec![3.00, 0.500]),
                ("experts".into(), vec![1.38, 1.021]),
            ],
            reference_rows: 1,
        };
        let md = t.to_markdown();
        assert!(md.contains("| closest | **1.30** | **0.950** |"), "{md}");
        assert!(md.contains("| fewest | 0.10 | 1.200 |"), "{md}");
        assert!(md.contains("| experts | 1.38 | 1.021 |"), "{md}");
        assert!(md.contains("lanes ≈"), "{md}");
        assert!(
            emergent_columns()
                .iter()
                .all(|c| c.1 == Better::ClosestToReference)
        );
    }

    #[test]
    fn csv_keeps_exact_values() {
        let csv = table().to_csv();
        assert_eq!(csv, "method,a,b\nx,0.5,1\ny,0.25,3\nref,0,9\n");
    }
}

//! The worlds a policy can be evaluated in: one vocabulary for the CLI, the gRPC Evaluate call
//! and the docs. A [`World`] is a named scenario (derived from the training world) with any of
//! its settings then overridden; [`describe`] says what world a config actually is, so a label
//! never names one world while another is driven.

use crate::env::{SimConfig, StartPosition};

/// The named scenarios and what each changes in the training world.
pub const SCENARIOS: [(&str, &str); 5] = [
    ("default", "the training world"),
    ("oval", "the oval layout, same traffic"),
    ("technical", "a layout with tighter corners, same traffic"),
    ("dense", "the training layout with 40 traffic cars"),
    (
        "fast-traffic",
        "the training layout with traffic at 80-100% of the limit",
    ),
];

/// The simulator config of scenario `name`, derived from the training world `base` as the
/// evaluation protocol drives it (episodes start before the merge).
pub fn scenario(base: &SimConfig, name: &str) -> Result<SimConfig, String> {
    let mut s = base.evaluation_world();
    match name {
        "default" | "" => {}
        "oval" | "technical" => s.set_layout(name),
        "dense" => s.traffic_cars = 40,
        "fast-traffic" => {
            s.traffic_speed_min = 0.8;
            s.traffic_speed_max = 1.0;
        }
        _ => {
            return Err(format!(
                "unknown scenario {name:?}; known scenarios: {} (a track layout is set with \
                 layout, e.g. generated:7)",
                SCENARIOS.map(|s| s.0).join(", ")
            ));
        }
    }
    Ok(s)
}

/// A world to evaluate in: a scenario, then any of these settings overridden.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct World {
    /// A name from [`SCENARIOS`]; `None` = `default`.
    pub scenario: Option<String>,
    /// Track layout: `circuit`, `oval`, `technical` `generated:SEED` or `tight:SEED`.
    pub layout: Option<String>,
    pub traffic_cars: Option<usize>,
    /// Speed limit, m/s.
    pub speed_limit: Option<f64>,
    /// Frames per episode.
    pub frames: Option<usize>,
    /// Where episodes start; `None` = before the merge, as the protocol does.
    pub start: Option<StartPosition>,
}

impl World {
    /// The world's simulator config, derived from the training world `base`; an unknown
    /// scenario or layout, or a setting out of range, is an error naming it.
    pub fn apply(&self, base: &SimConfig) -> Result<SimConfig, String> {
        let mut s = scenario(base, self.scenario.as_deref().unwrap_or("default"))?;
        if let Some(layout) = &self.layout {
            s.set_layout(layout);
        }
        if let Some(n) = self.traffic_cars {
            s.traffic_cars = n;
            s.ramp_cars = s.ramp_cars.min(n);
        }
        if let Some(v) = self.speed_limit {
            s.speed_limit = v;
        }
        if let Some(f) = self.frames {
            s.episode_frames = f;
        }
        if let Some(start) = self.start {
            s.start = start;
        }
        s.validate().map_err(|e| e.to_string())?;
        crate::track::Track::check_layout(&s.layout)?;
        Ok(s)
    }
}

/// What world `sim` is, in a few words: layout, traffic and its speeds, the limit, the length.
pub fn describe(sim: &SimConfig) -> String {
    let layout = if sim.layouts.is_empty() {
        format!("{} layout", sim.layout)
    } else {
        format!(
            "layouts {} (one per episode)",
            sim.all_layouts().collect::<Vec<_>>().join(", ")
        )
    };
    let start = match sim.start {
        StartPosition::BeforeMerge => String::new(),
        StartPosition::Anywhere => ", starting anywhere on the loop".into(),
        StartPosition::NearMerge => format!(
            ", starting up to {} m before or {} m after the protocol's start",
            crate::env::NEAR_MERGE_BEFORE,
            crate::env::NEAR_MERGE_AFTER
        ),
    };
    format!(
        "{layout}, {} traffic cars at {:.0}-{:.0}% of the {:.1} m/s limit, {} frames{start}",
        sim.traffic_cars,
        100.0 * sim.traffic_speed_min,
        100.0 * sim.traffic_speed_max,
        sim.speed_limit,
        sim.episode_frames
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenarios_change_only_what_they_name() {
        let base = SimConfig::default();
        assert_eq!(scenario(&base, "default").expect("default"), base);
        assert_eq!(scenario(&base, "dense").expect("dense").traffic_cars, 40);
        assert_eq!(scenario(&base, "oval").expect("oval").layout, "oval");
        let e = scenario(&base, "mars").expect_err("unknown");
        assert!(e.contains("mars") && e.contains("dense"), "{e}");
    }

    /// A world is its scenario with the overrides on top, and its description names what is
    /// driven (not the scenario's canned text).
    #[test]
    fn a_world_is_a_scenario_with_overrides_and_is_described_as_driven() {
        let base = SimConfig::default();
        let w = World {
            scenario: Some("dense".into()),
            layout: Some("generated:7".into()),
            speed_limit: Some(20.0),
            ..World::default()
        };
        let sim = w.apply(&base).expect("world");
        assert_eq!(
            (sim.layout.as_str(), sim.traffic_cars, sim.speed_limit),
            ("generated:7", 40, 20.0)
        );
        let d = describe(&sim);
        assert!(d.starts_with("generated:7 layout, 40 traffic cars"), "{d}");
        assert!(d.contains("20.0 m/s"), "{d}");
        // A layout named for the world replaces a training mix; other scenarios keep it.
        let mixed = SimConfig {
            layouts: vec!["generated:1".into(), "oval".into()],
            ..SimConfig::default()
        };
        let d = describe(&mixed);
        assert!(
            d.starts_with("layouts circuit, generated:1, oval (one per episode), 20 traffic"),
            "{d}"
        );
        let technical = scenario(&mixed, "technical").expect("technical");
        assert_eq!(
            (technical.layout.as_str(), technical.layouts.len()),
            ("technical", 0)
        );
        let generated = World {
            layout: Some("generated:9".into()),
            ..World::default()
        };
        let g = generated.apply(&mixed).expect("generated");
        assert_eq!((g.layout.as_str(), g.layouts.len()), ("generated:9", 0));
        assert!(describe(&g).starts_with("generated:9 layout"));
        assert_eq!(scenario(&mixed, "dense").expect("dense").layouts.len(), 2);
        // A training start distribution is not the protocol: every scenario starts before
        // the merge unless the world says otherwise, and the label says which.
        let anywhere = SimConfig {
            start: StartPosition::Anywhere,
            ..SimConfig::default()
        };
        assert_eq!(scenario(&anywhere, "default").expect("default"), base);
        assert!(describe(&anywhere).ends_with("500 frames, starting anywhere on the loop"));
        let w = World {
            start: Some(StartPosition::Anywhere),
            ..World::default()
        };
        assert_eq!(w.apply(&base).expect("anywhere"), anywhere);
        let near = SimConfig {
            start: StartPosition::NearMerge,
            ..SimConfig::default()
        };
        assert_eq!(scenario(&near, "default").expect("default"), base);
        assert!(
            describe(&near).ends_with("up to 250 m before or 400 m after the protocol's start"),
            "{}",
            describe(&near)
        );
        let few = World {
            traffic_cars: Some(0),
            ..World::default()
        };
        assert_eq!(few.apply(&base).expect("no traffic").ramp_cars, 0);
        for bad in [
            World {
                layout: Some("nowhere".into()),
                ..World::default()
            },
            World {
                traffic_cars: Some(10_000),
                ..World::default()
            },
            World {
                speed_limit: Some(f64::NAN),
                ..World::default()
            },
        ] {
            assert!(bad.apply(&base).is_err(), "{bad:?}");
        }
    }
}

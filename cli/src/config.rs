//! Run configuration: named presets plus an optional TOML override file.

use anyhow::{Context, Result, bail};
use magail_sim::SimConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How many demonstrations to record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoConfig {
    /// Demos per expert style.
    pub per_style: usize,
}

impl Default for DemoConfig {
    fn default() -> Self {
        DemoConfig { per_style: 50 }
    }
}

/// Everything a run is configured by.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    pub sim: SimConfig,
    pub demos: DemoConfig,
}

pub const PRESETS: [&str; 3] = ["tiny", "quick", "paper"];

impl RunConfig {
    /// The values of a named preset.
    pub fn preset(name: &str) -> Result<RunConfig> {
        let mut cfg = RunConfig::default();
        match name {
            "tiny" => {
                cfg.sim.episode_frames = 100;
                cfg.demos.per_style = 2;
            }
            "quick" | "paper" => {}
            _ => bail!(
                "unknown preset {name:?}; known presets: {}",
                PRESETS.join(", ")
            ),
        }
        Ok(cfg)
    }

    /// A preset with the values of a TOML file laid over it.
    pub fn load(preset: &str, file: Option<&Path>) -> Result<RunConfig> {
        let base = RunConfig::preset(preset)?;
        let Some(path) = file else {
            base.sim.validate()?;
            return Ok(base);
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        let overrides: toml::Table = text
            .parse()
            .with_context(|| format!("{} is not valid TOML", path.display()))?;
        let mut merged = toml::Table::try_from(&base)?;
        merge(&mut merged, overrides);
        let cfg: RunConfig = toml::Value::Table(merged)
            .try_into()
            .with_context(|| format!("invalid configuration in {}", path.display()))?;
        cfg.sim
            .validate()
            .with_context(|| format!("invalid configuration in {}", path.display()))?;
        Ok(cfg)
    }
}

/// Deep-merges `over` into `base`: tables merge key by key, everything else is replaced.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_merge_over_the_preset() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[sim]\ntraffic_cars = 40\n[demos]\nper_style = 3\n").expect("write");
        let cfg = RunConfig::load("tiny", Some(&p)).expect("load");
        assert_eq!(cfg.sim.traffic_cars, 40);
        assert_eq!(cfg.sim.episode_frames, 100, "preset value kept");
        assert_eq!(cfg.demos.per_style, 3);
    }

    #[test]
    fn bad_configs_are_named() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[sim]\ntraffic_kars = 40\n").expect("write");
        let e = format!(
            "{:#}",
            RunConfig::load("quick", Some(&p)).expect_err("unknown key")
        );
        assert!(e.contains("traffic_kars"), "{e}");
        std::fs::write(&p, "[sim]\nlanes = 0\n").expect("write");
        let e = format!(
            "{:#}",
            RunConfig::load("quick", Some(&p)).expect_err("zero lanes")
        );
        assert!(e.contains("lanes"), "{e}");
        assert!(RunConfig::preset("huge").is_err());
    }
}

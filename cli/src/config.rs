//! Run configuration: named presets plus an optional TOML override file.

use anyhow::{Context, Result, bail};
use magail_learner::config::TrainConfig;
use std::path::Path;

/// Everything a run is configured by (the learner's training config).
pub type RunConfig = TrainConfig;

pub use magail_learner::config::PRESETS;

/// A preset with the values of a TOML file laid over it.
pub fn load(preset: &str, file: Option<&Path>) -> Result<RunConfig> {
    let base = TrainConfig::preset(preset).ok_or_else(|| {
        anyhow::anyhow!(
            "unknown preset {preset:?}; known presets: {}",
            PRESETS.join(", ")
        )
    })?;
    let Some(path) = file else {
        base.validate().map_err(|e| anyhow::anyhow!(e))?;
        return Ok(base);
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read config {}", path.display()))?;
    let overrides: toml::Table = text
        .parse()
        .with_context(|| format!("{} is not valid TOML", path.display()))?;
    let mut merged = toml::Table::try_from(&base)?;
    // A `[camera]` table switches to the camera observation; keys it leaves out take the
    // preset's camera values.
    if overrides.contains_key("camera") && !merged.contains_key("camera") {
        let cam = magail_learner::config::CameraConfig::preset(preset);
        merged.insert(
            "camera".into(),
            toml::Value::Table(toml::Table::try_from(&cam)?),
        );
    }
    one_named_track(&mut merged, &overrides);
    merge(&mut merged, overrides);
    let cfg: RunConfig = toml::Value::Table(merged)
        .try_into()
        .with_context(|| format!("invalid configuration in {}", path.display()))?;
    if let Err(e) = cfg.validate() {
        bail!("invalid configuration in {}: {e}", path.display());
    }
    Ok(cfg)
}

/// A file that names `[sim] layout` means that track: the preset's training mix (`[sim]
/// layouts`) and evaluation track (`[eval] layout`) give way unless the file sets them too, so
/// `layout = "oval"` over the quick preset trains on the oval alone and is measured there.
fn one_named_track(base: &mut toml::Table, over: &toml::Table) {
    let sets = |table: &str, key: &str| {
        over.get(table)
            .and_then(toml::Value::as_table)
            .is_some_and(|t| t.contains_key(key))
    };
    if !sets("sim", "layout") {
        return;
    }
    if !sets("sim", "layouts")
        && let Some(toml::Value::Table(sim)) = base.get_mut("sim")
    {
        sim.insert("layouts".into(), toml::Value::Array(Vec::new()));
    }
    if !sets("eval", "layout") {
        base.remove("eval");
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
        std::fs::write(&p, "demos_per_style = 3\n[sim]\ntraffic_cars = 40\n").expect("write");
        let cfg = load("tiny", Some(&p)).expect("load");
        assert_eq!(cfg.sim.traffic_cars, 40);
        assert_eq!(cfg.sim.episode_frames, 16, "preset value kept");
        assert_eq!(cfg.demos_per_style, 3);
    }

    /// The README's example config is a config this build loads, with the values it shows
    /// (so the docs cannot drift from the keys the code accepts).
    #[test]
    fn the_readme_example_config_loads() {
        let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md"))
            .expect("README.md");
        let block = readme
            .split("```toml\n")
            .nth(1)
            .and_then(|rest| rest.split("```").next())
            .expect("a toml block in the README");
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("readme.toml");
        std::fs::write(&p, block).expect("write");
        let cfg = load("quick", Some(&p)).expect("the README's config loads");
        assert_eq!(cfg.sim.layout, "generated:12");
        assert!(cfg.sim.layouts.is_empty(), "that track alone");
        assert_eq!(cfg.eval.layout.as_deref(), Some("circuit"));
        assert_eq!(cfg.gail.bc_steps, Some(20));
        assert_eq!(cfg.model.global_demos, Some(8));
        assert_eq!((cfg.bc.patience, cfg.bc.min_epochs), (2, Some(4)));
        assert_eq!(cfg.bc.global_build_reuse, 1);
        assert_eq!(cfg.bc.global_read_dropout, 0.0);
        assert_eq!(
            cfg.model.global_read,
            magail_model::config::GlobalRead::Recurrent
        );
        assert_eq!(cfg.gail.bc_batch_episodes, Some(4));
        assert_eq!(
            cfg.selection.start,
            Some(magail_sim::StartPosition::BeforeMerge)
        );
        assert!(cfg.global_memory.is_unset());
        // and a user who copies it can train MA-GAIL with it
        let resolved = cfg.for_algo(magail_learner::config::Algo::MaGail, false, false, false);
        assert_eq!(resolved.validate_resolved(), Ok(()));
    }

    #[test]
    fn the_tight_mix_example_trains_half_its_episodes_on_the_circuit_and_is_measured_there() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/examples/tight-mix.toml"
        );
        let cfg = load("quick", Some(Path::new(path))).expect("docs/examples/tight-mix.toml loads");
        let layouts: Vec<&str> = cfg.sim.all_layouts().collect();
        assert_eq!(layouts.len(), 10, "{layouts:?}");
        assert_eq!(layouts.iter().filter(|l| **l == "circuit").count(), 5);
        assert!(
            layouts
                .iter()
                .all(|l| *l == "circuit" || l.starts_with("tight:"))
        );
        assert!(
            !layouts.contains(&"technical"),
            "technical must stay held out"
        );
        assert_eq!(
            cfg.evaluation_world().all_layouts().collect::<Vec<_>>(),
            ["circuit"],
            "measured on the circuit alone"
        );
        let tracks = cfg.sim.build_tracks().expect("every listed track builds");
        let on_circuit = (0..2000u64)
            .filter(|&seed| tracks.for_episode(seed).name == "circuit")
            .count();
        assert!(
            (900..1100).contains(&on_circuit),
            "{on_circuit} of 2000 on the circuit"
        );
        assert_eq!(
            cfg,
            load("quick", None).expect("quick"),
            "the example spells out the quick preset's world"
        );
        let resolved = cfg.for_algo(magail_learner::config::Algo::MaGail, false, false, false);
        assert_eq!(resolved.validate_resolved(), Ok(()));
    }

    #[test]
    fn naming_a_track_trains_and_measures_on_that_track_alone() {
        let dir = tempfile::tempdir().expect("tmp");
        let with = |text: &str| {
            let p = dir.path().join("c.toml");
            std::fs::write(&p, text).expect("write");
            load("quick", Some(&p)).expect("load")
        };
        let oval = with("[sim]\nlayout = \"oval\"\n");
        assert_eq!(oval.sim.all_layouts().collect::<Vec<_>>(), ["oval"]);
        assert_eq!(
            oval.evaluation_world().all_layouts().collect::<Vec<_>>(),
            ["oval"]
        );
        let own_mix = with("[sim]\nlayout = \"oval\"\nlayouts = [\"tight:7\"]\n");
        assert_eq!(
            own_mix.sim.all_layouts().collect::<Vec<_>>(),
            ["oval", "tight:7"]
        );
        assert!(own_mix.eval.is_unset(), "measured on its own mix");
        let measured = with("[sim]\nlayout = \"oval\"\n[eval]\nlayout = \"technical\"\n");
        assert_eq!(measured.eval.layout.as_deref(), Some("technical"));
        let traffic_only = with("[sim]\ntraffic_cars = 30\n");
        assert_eq!(
            traffic_only.sim.all_layouts().count(),
            10,
            "the preset's mix stays"
        );
        assert_eq!(traffic_only.eval.layout.as_deref(), Some("circuit"));
        let tiny = {
            let p = dir.path().join("t.toml");
            std::fs::write(&p, "[sim]\nlayout = \"oval\"\n").expect("write");
            load("tiny", Some(&p)).expect("load")
        };
        assert_eq!(tiny.sim.all_layouts().collect::<Vec<_>>(), ["oval"]);
    }

    #[test]
    fn bad_configs_are_named() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[sim]\ntraffic_kars = 40\n").expect("write");
        let e = format!("{:#}", load("quick", Some(&p)).expect_err("unknown key"));
        assert!(e.contains("traffic_kars"), "{e}");
        std::fs::write(&p, "[bc]\nglobal_build_reuse = 0\n").expect("write");
        let e = format!(
            "{:#}",
            load("quick", Some(&p)).expect_err("no minibatch per build")
        );
        assert!(e.contains("bc.global_build_reuse"), "{e}");
        std::fs::write(&p, "[gail]\nbc_batch_episodes = 0\n").expect("write");
        let e = format!("{:#}", load("quick", Some(&p)).expect_err("empty BC steps"));
        assert!(e.contains("gail.bc_batch_episodes"), "{e}");
        std::fs::write(&p, "[sim]\nlanes = 0\n").expect("write");
        let e = format!("{:#}", load("quick", Some(&p)).expect_err("zero lanes"));
        assert!(e.contains("lanes"), "{e}");
        std::fs::write(&p, "[model]\nglobal_read = \"sometimes\"\n").expect("write");
        let e = format!("{:#}", load("quick", Some(&p)).expect_err("unknown read"));
        assert!(e.contains("global_read") || e.contains("sometimes"), "{e}");
        std::fs::write(&p, "[bc]\nglobal_read_dropout = 1.5\n").expect("write");
        let e = format!("{:#}", load("quick", Some(&p)).expect_err("not a share"));
        assert!(e.contains("bc.global_read_dropout"), "{e}");
        std::fs::write(&p, "[model]\nglobal_demo = 8\n").expect("write");
        let e = format!(
            "{:#}",
            load("quick", Some(&p)).expect_err("misspelt model key")
        );
        assert!(e.contains("global_demo"), "{e}");
        for (text, key) in [
            ("[model]\nglobal_slots = 0\n", "model: global_slots"),
            ("[gail]\ncritic_lr = nan\n", "gail.critic_lr"),
            ("[bc]\ngrad_clip = 0.0\n", "bc.grad_clip"),
        ] {
            std::fs::write(&p, text).expect("write");
            let e = format!("{:#}", load("quick", Some(&p)).expect_err(key));
            assert!(e.contains(key) && e.contains("c.toml"), "{e}");
        }
        assert!(load("huge", None).is_err());
    }

    #[test]
    fn a_camera_table_switches_to_the_camera_with_the_presets_values() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[camera]\npretrain_epochs = 2\n").expect("write");
        let cfg = load("tiny", Some(&p)).expect("load");
        let cam = cfg.camera.expect("camera on");
        let tiny = magail_learner::config::CameraConfig::preset("tiny");
        assert_eq!(cam.pretrain_epochs, 2);
        assert_eq!(
            (cam.conv, cam.pretrain_frames),
            (tiny.conv, tiny.pretrain_frames)
        );
        assert!(load("tiny", None).expect("plain").camera.is_none());
        std::fs::write(&p, "[camera]\nfilters = 3\n").expect("write");
        assert!(
            load("tiny", Some(&p)).is_err(),
            "unknown camera keys are errors"
        );
    }
}

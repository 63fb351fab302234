//! The flag groups `train`, `learner`, `launch` and `report` share, defined once: what to train
//! ([`MethodArgs`]) and how it is configured ([`ConfigArgs`]).

use anyhow::Result;
use magail_learner::config::{Algo, ObsChoice, TrainConfig};
use std::path::PathBuf;

/// The algorithm and its ablations.
#[derive(Clone, Debug, clap::Args)]
pub struct MethodArgs {
    /// Algorithm: a registered baseline (sg, mr, …), bc, gail-gru, info-gail or ma-gail; an
    /// unknown name lists every one (the learner and launch train the GAIL variants only).
    #[arg(long, default_value = "ma-gail", value_parser = parse_algo)]
    pub algo: Algo,
    /// Ablation: no memory-smoothness reward (λ0 = 0).
    #[arg(long)]
    pub no_reward_aug: bool,
    /// Ablation: no local memory (this also removes the smoothness reward, which is computed
    /// on local-memory reads).
    #[arg(long)]
    pub no_local_memory: bool,
    /// Ablation: no global memory.
    #[arg(long)]
    pub no_global_memory: bool,
}

impl MethodArgs {
    /// The flags as they are passed on to a child `magail learner` (launch).
    pub fn to_flags(&self) -> Vec<String> {
        let mut out = vec!["--algo".to_string(), self.algo.name().to_string()];
        for (on, flag) in [
            (self.no_reward_aug, "--no-reward-aug"),
            (self.no_local_memory, "--no-local-memory"),
            (self.no_global_memory, "--no-global-memory"),
        ] {
            if on {
                out.push(flag.into());
            }
        }
        out
    }
}

/// The configuration: a preset, a TOML file laid over it, and the overrides every training
/// command takes.
#[derive(Clone, Debug, clap::Args)]
pub struct ConfigArgs {
    /// Configuration preset (`tiny`, `quick`, `paper`).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// TOML file overriding preset values.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Base seed (demos, initialisation, rollouts, evaluation); default: the config's.
    #[arg(long)]
    pub seed: Option<u64>,
    /// GAIL iterations (overrides the config).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Observation of the neural methods: `features`, or `camera` (the camera raster through
    /// a conv trunk pre-trained by BC and frozen, plus speed, damage and the last two
    /// actions; over gRPC the actors run the trunk the snapshots carry). Overrides the config
    /// file's `[camera]` table.
    #[arg(long, value_parser = parse_obs)]
    pub obs: Option<ObsChoice>,
}

impl ConfigArgs {
    /// The preset, the file over it, then the command-line overrides.
    pub fn load(&self) -> Result<TrainConfig> {
        let mut cfg = crate::config::load(&self.preset, self.config.as_deref())?;
        if let Some(seed) = self.seed {
            cfg.seed = seed;
        }
        if let Some(n) = self.iterations {
            cfg.gail.iterations = n;
        }
        if let Some(obs) = self.obs {
            cfg = cfg.with_obs(obs, &self.preset);
        }
        Ok(cfg)
    }

    /// The flags as they are passed on to a child `magail learner` (launch).
    pub fn to_flags(&self) -> Vec<String> {
        let mut out = vec!["--preset".to_string(), self.preset.clone()];
        if let Some(c) = &self.config {
            out.extend(["--config".into(), c.display().to_string()]);
        }
        if let Some(s) = self.seed {
            out.extend(["--seed".into(), s.to_string()]);
        }
        if let Some(n) = self.iterations {
            out.extend(["--iterations".into(), n.to_string()]);
        }
        if let Some(o) = self.obs {
            out.extend(["--obs".into(), o.name().into()]);
        }
        out
    }
}

pub fn parse_algo(s: &str) -> Result<Algo, String> {
    s.parse()
}

pub fn parse_obs(s: &str) -> Result<ObsChoice, String> {
    s.parse()
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Both {
        #[command(flatten)]
        method: MethodArgs,
        #[command(flatten)]
        config: ConfigArgs,
    }

    /// What launch passes to its learner parses back to the same flags.
    #[test]
    fn flags_passed_on_to_a_child_parse_back_the_same() {
        let a = Both::parse_from([
            "x",
            "--algo",
            "info-gail",
            "--no-global-memory",
            "--preset",
            "tiny",
            "--seed",
            "7",
            "--iterations",
            "3",
            "--obs",
            "camera",
        ]);
        let mut argv = vec!["x".to_string()];
        argv.extend(a.method.to_flags());
        argv.extend(a.config.to_flags());
        let b = Both::parse_from(argv);
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        assert!(b.method.no_global_memory && !b.method.no_reward_aug);
        let cfg = b.config.load().expect("tiny config");
        assert_eq!((cfg.seed, cfg.gail.iterations), (7, 3));
        assert!(cfg.camera.is_some());
    }
}

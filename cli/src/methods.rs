//! The methods of the comparison, each one value: its run name, table label, algorithm,
//! ablation switches, observation and figure colour. `magail report` trains them and
//! `figures` draws them; adding a row to the paper's tables is adding one entry here.

use magail_learner::config::{Algo, ObsChoice, TrainConfig};
use magail_learner::eval::EvalEpisode;
use magail_learner::gail::IterationStats;
use magail_learner::train::{TrainOptions, TrainSummary};
use std::path::PathBuf;

/// One row of the comparison: an algorithm plus its ablation switches.
#[derive(Debug)]
pub struct Method {
    /// The run directory's name (`run_name` of the training options and config).
    pub variant: &'static str,
    /// The row label in the paper's tables.
    pub label: &'static str,
    pub algo: Algo,
    pub no_reward_aug: bool,
    pub no_local_memory: bool,
    pub no_global_memory: bool,
    /// Learns from the camera observation (the frozen conv trunk) instead of the features.
    pub camera: bool,
    /// Its colour in every figure (a camera run shares its features twin's).
    pub colour: (u8, u8, u8),
}

impl Method {
    const fn new(
        variant: &'static str,
        label: &'static str,
        algo: Algo,
        colour: (u8, u8, u8),
    ) -> Method {
        Method {
            variant,
            label,
            algo,
            colour,
            no_reward_aug: false,
            no_local_memory: false,
            no_global_memory: false,
            camera: false,
        }
    }

    /// The method's training config: the report's, with its observation.
    pub fn config(&self, cfg: &TrainConfig, preset: &str) -> TrainConfig {
        let obs = if self.camera {
            ObsChoice::Camera
        } else {
            ObsChoice::Features
        };
        cfg.clone().with_obs(obs, preset)
    }

    pub fn is_ablation(&self) -> bool {
        self.no_reward_aug || self.no_local_memory || self.no_global_memory
    }

    pub fn options(&self, run_dir: PathBuf, demos: PathBuf) -> TrainOptions {
        TrainOptions {
            algo: self.algo,
            run_dir,
            demos: Some(demos),
            no_reward_aug: self.no_reward_aug,
            no_local_memory: self.no_local_memory,
            no_global_memory: self.no_global_memory,
            resume: false,
        }
    }
}

/// Every method, in the order of the paper's tables (ablations last, as in its Table 4): first
/// the paper's assignment of inputs (camera for BC, InfoGAIL and MA-GAIL; features for SG, MR
/// and GAIL-GRU), then every camera method again on features, so the effect of the visual
/// state shows row against row.
pub const METHODS: [Method; 15] = [
    Method::new("sg", "SG", Algo::SG, (140, 86, 75)),
    Method::new("mr", "MR", Algo::MR, (127, 127, 127)),
    Method::new("gail-gru", "GAIL-GRU", Algo::GailGru, (31, 119, 180)),
    Method {
        camera: true,
        ..Method::new("bc-camera", "BC", Algo::Bc, (44, 160, 44))
    },
    Method {
        camera: true,
        ..Method::new(
            "info-gail-camera",
            "InfoGAIL",
            Algo::InfoGail,
            (148, 103, 189),
        )
    },
    Method {
        camera: true,
        ..Method::new("ma-gail-camera", "MA-GAIL", Algo::MaGail, (214, 39, 40))
    },
    Method::new("bc", "BC (features)", Algo::Bc, (44, 160, 44)),
    Method::new(
        "info-gail",
        "InfoGAIL (features)",
        Algo::InfoGail,
        (148, 103, 189),
    ),
    Method::new("ma-gail", "MA-GAIL (features)", Algo::MaGail, (214, 39, 40)),
    Method {
        no_local_memory: true,
        camera: true,
        ..Method::new(
            "ma-gail-no-local-camera",
            "MA-GAIL / M^L",
            Algo::MaGail,
            (255, 127, 14),
        )
    },
    Method {
        no_global_memory: true,
        camera: true,
        ..Method::new(
            "ma-gail-no-global-camera",
            "MA-GAIL / M^G",
            Algo::MaGail,
            (23, 190, 207),
        )
    },
    Method {
        no_reward_aug: true,
        camera: true,
        ..Method::new(
            "ma-gail-no-ra-camera",
            "MA-GAIL / RA",
            Algo::MaGail,
            (188, 189, 34),
        )
    },
    Method {
        no_local_memory: true,
        ..Method::new(
            "ma-gail-no-local",
            "MA-GAIL / M^L (features)",
            Algo::MaGail,
            (255, 127, 14),
        )
    },
    Method {
        no_global_memory: true,
        ..Method::new(
            "ma-gail-no-global",
            "MA-GAIL / M^G (features)",
            Algo::MaGail,
            (23, 190, 207),
        )
    },
    Method {
        no_reward_aug: true,
        ..Method::new(
            "ma-gail-no-ra",
            "MA-GAIL / RA (features)",
            Algo::MaGail,
            (188, 189, 34),
        )
    },
];

/// A trained method's results, read back from its run directory.
#[derive(Debug)]
pub struct MethodResult {
    pub method: &'static Method,
    pub summary: TrainSummary,
    /// Every frame of the held-out evaluation.
    pub episodes: Vec<EvalEpisode>,
    /// The GAIL iterations (empty for SG, MR and BC).
    pub curve: Vec<IterationStats>,
    /// Whether this invocation reused an earlier training run.
    pub reused: bool,
    /// GAIL methods: the held-out evaluation of their BC start (iteration 0), when the run
    /// wrote one.
    pub bc_start: Option<magail_learner::eval::EvalReport>,
}

/// A method's colour by run name (`experts` is black; an unknown name gets a neutral olive).
pub fn colour_of(variant: &str) -> (u8, u8, u8) {
    if variant == "experts" {
        return (0, 0, 0);
    }
    METHODS
        .iter()
        .find(|m| m.variant == variant)
        .map_or((188, 189, 34), |m| m.colour)
}

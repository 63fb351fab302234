//! Model configuration and the named size presets (`tiny`, `quick`, `paper`).

use crate::layers::Act;
use serde::{Deserialize, Serialize};

/// Which policy network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// MA-GAIL: encoder + local/global memory + FC augmented state + Gaussian MLP head.
    Magail,
    /// GAIL-GRU: encoder + GRU + Gaussian MLP head.
    Gru,
    /// BC / GAIL-MLP: Gaussian MLP on the observation.
    Mlp,
}

/// Observation layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum ObsSpec {
    /// A flat feature vector (the sim's 73-dim TORCS-like layout by default).
    Features {
        /// Width.
        dim: usize,
    },
    /// A `[C, H, W]` raster, flattened channel-major.
    Camera {
        /// Channels.
        channels: usize,
        /// Height.
        height: usize,
        /// Width.
        width: usize,
    },
}

impl ObsSpec {
    /// Flattened observation width.
    pub fn dim(&self) -> usize {
        match *self {
            ObsSpec::Features { dim } => dim,
            ObsSpec::Camera {
                channels,
                height,
                width,
            } => channels * height * width,
        }
    }
}

/// Default observation width: the sim's "features" vector.
pub const FEATURES_DIM: usize = 73;
/// Action width: [steer, accel, brake].
pub const ACT_DIM: usize = 3;

/// How the policy's global read controller forms its query q_t into M^G.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GlobalRead {
    /// The paper's: an LSTM carried across the episode, q_t = h_t(s_1..s_t). Its state can
    /// count frames since the start, so the read can look up "the demo frame at this time".
    #[default]
    Recurrent,
    /// The same LSTM cell restarted from zero state at every frame, q_t = f(s_t): the read
    /// retrieves by what the car observes now, never by how long it has been driving.
    Stateless,
}

impl GlobalRead {
    fn is_recurrent(&self) -> bool {
        *self == GlobalRead::Recurrent
    }
}

/// Everything needed to rebuild a model (stored as JSON in snapshots). Unknown keys are
/// refused, so a misspelt `[model]` key in a config file is an error, not a silent default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Preset name this came from (informational).
    pub name: String,
    /// Policy network.
    pub kind: PolicyKind,
    /// Observation layout.
    pub obs: ObsSpec,
    /// Action width.
    pub act_dim: usize,
    /// State embedding width l (also the memory slot width).
    pub embed_dim: usize,
    /// Hidden widths of the feature encoder MLP.
    pub enc_hidden: Vec<usize>,
    /// Local memory slots k_L (episode length in the paper).
    pub local_slots: usize,
    /// Global memory slots k_G (500 × demos in the paper).
    pub global_slots: usize,
    /// How many demonstrations M^G is written from, streamed in lockstep, each contributing a
    /// window of `global_slots / global_demos` consecutive frames. Absent (and then not
    /// serialised) = as many whole demos as fill `global_slots`, the paper's construction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub global_demos: Option<usize>,
    /// How the policy queries M^G (the build that writes it is unchanged). Absent (and then
    /// not serialised) = recurrent, the paper's.
    #[serde(default, skip_serializing_if = "GlobalRead::is_recurrent")]
    pub global_read: GlobalRead,
    /// Width of the augmented state s̀.
    pub aug_dim: usize,
    /// Hidden widths of the policy head.
    pub head_hidden: Vec<usize>,
    /// Use the local memory (false = the "/M^L" ablation).
    pub use_local: bool,
    /// Use the global memory (false = the "/M^G" ablation).
    pub use_global: bool,
    /// Width of the one-hot latent code (InfoGAIL); 0 = no code.
    pub code_dim: usize,
    /// GRU hidden width (GAIL-GRU).
    pub gru_hidden: usize,
    /// Truncated BPTT window W (≥ episode length = exact).
    pub bptt_window: usize,
    /// Initial log-std of the Gaussian policy.
    pub init_log_std: f64,
    /// Hidden activation of MLPs.
    pub act: Act,
    /// Hidden widths of the WGAN critic.
    pub critic_hidden: Vec<usize>,
    /// Hidden widths of the value net.
    pub value_hidden: Vec<usize>,
    /// Hidden widths of the InfoGAIL posterior.
    pub posterior_hidden: Vec<usize>,
    /// Seed for every initialisation.
    pub seed: u64,
    /// The frozen camera trunk in front of the policy (the `camera` observation); `obs` is then
    /// `Features { dim: trunk.out_dim() }`, the trunk output plus its auxiliary inputs. Absent
    /// (and not serialised) for the features observation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trunk: Option<crate::trunk::TrunkSpec>,
}

impl ModelConfig {
    /// Tiny sizes for tests: l = 8, k_L = episode length 16, k_G = 32.
    pub fn tiny() -> Self {
        ModelConfig {
            name: "tiny".into(),
            kind: PolicyKind::Magail,
            obs: ObsSpec::Features { dim: FEATURES_DIM },
            act_dim: ACT_DIM,
            embed_dim: 8,
            enc_hidden: vec![16],
            local_slots: 16,
            global_slots: 32,
            global_demos: None,
            global_read: GlobalRead::Recurrent,
            aug_dim: 8,
            head_hidden: vec![16],
            use_local: true,
            use_global: true,
            code_dim: 0,
            gru_hidden: 8,
            bptt_window: 16,
            init_log_std: -0.5,
            act: Act::Tanh,
            critic_hidden: vec![16],
            value_hidden: vec![16],
            posterior_hidden: vec![16],
            seed: 1,
            trunk: None,
        }
    }
    /// Default run: l = 64, k_L = 500, k_G = 2 000.
    pub fn quick() -> Self {
        ModelConfig {
            name: "quick".into(),
            embed_dim: 64,
            enc_hidden: vec![128],
            local_slots: 500,
            global_slots: 2_000,
            global_demos: None,
            global_read: GlobalRead::Recurrent,
            aug_dim: 64,
            head_hidden: vec![64],
            gru_hidden: 64,
            bptt_window: 50,
            critic_hidden: vec![128, 64],
            value_hidden: vec![128, 64],
            posterior_hidden: vec![128, 64],
            ..Self::tiny()
        }
    }
    /// The paper's sizes: l = 256, k_L = 500, k_G = 25 000.
    pub fn paper() -> Self {
        ModelConfig {
            name: "paper".into(),
            embed_dim: 256,
            enc_hidden: vec![256],
            local_slots: 500,
            global_slots: 25_000,
            global_demos: None,
            global_read: GlobalRead::Recurrent,
            aug_dim: 256,
            head_hidden: vec![128],
            gru_hidden: 256,
            bptt_window: 50,
            critic_hidden: vec![256, 128],
            value_hidden: vec![256, 128],
            posterior_hidden: vec![256, 128],
            ..Self::tiny()
        }
    }
    /// Look a preset up by name.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "tiny" => Some(Self::tiny()),
            "quick" => Some(Self::quick()),
            "paper" => Some(Self::paper()),
            _ => None,
        }
    }
    /// Same sizes, another policy kind.
    pub fn with_kind(mut self, kind: PolicyKind) -> Self {
        self.kind = kind;
        self
    }
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs.dim()
    }
    /// Width of [s; m^L; m^G] before the FC.
    pub fn concat_dim(&self) -> usize {
        self.embed_dim * (1 + usize::from(self.use_local) + usize::from(self.use_global))
    }

    /// Check the sizes are usable (non-zero where needed, camera large enough for the conv
    /// encoder). Returns a person-readable reason on failure.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: usize, what: &str| {
            if v == 0 {
                Err(format!("{what} must be positive"))
            } else {
                Ok(())
            }
        };
        pos(self.obs_dim(), "observation width")?;
        pos(self.act_dim, "act_dim")?;
        pos(self.embed_dim, "embed_dim")?;
        pos(self.bptt_window, "bptt_window")?;
        if self.kind == PolicyKind::Magail {
            pos(self.aug_dim, "aug_dim")?;
            if self.use_local {
                pos(self.local_slots, "local_slots")?;
            }
            if self.use_global {
                pos(self.global_slots, "global_slots")?;
                if let Some(n) = self.global_demos {
                    pos(n, "global_demos")?;
                    if !self.global_slots.is_multiple_of(n) {
                        return Err(format!(
                            "global_slots = {} is not a multiple of global_demos = {n}: every \
                             demo writes the same number of slots",
                            self.global_slots
                        ));
                    }
                }
            }
        }
        if self.global_read != GlobalRead::Recurrent
            && !(self.kind == PolicyKind::Magail && self.use_global)
        {
            return Err(
                "global_read = \"stateless\" needs the MA-GAIL policy with its global memory \
                 (it says how that memory is read)"
                    .into(),
            );
        }
        if self.kind == PolicyKind::Gru {
            pos(self.gru_hidden, "gru_hidden")?;
        }
        if let Some(t) = &self.trunk {
            t.validate()?;
            if self.obs != (ObsSpec::Features { dim: t.out_dim() }) {
                return Err(format!(
                    "a camera trunk needs the features observation of its output width {}",
                    t.out_dim()
                ));
            }
        }
        if let ObsSpec::Camera { height, width, .. } = self.obs
            && (height < 4 || width < 4)
        {
            return Err(format!(
                "camera {height}x{width} is too small for the conv encoder (min 4x4)"
            ));
        }
        for (key, widths) in [
            ("enc_hidden", &self.enc_hidden),
            ("head_hidden", &self.head_hidden),
            ("critic_hidden", &self.critic_hidden),
            ("value_hidden", &self.value_hidden),
            ("posterior_hidden", &self.posterior_hidden),
        ] {
            if widths.contains(&0) {
                return Err(format!(
                    "{key}: hidden widths must be positive (got {widths:?})"
                ));
            }
        }
        if !self.init_log_std.is_finite() {
            return Err(format!(
                "init_log_std must be finite (got {})",
                self.init_log_std
            ));
        }
        match self.num_params() {
            Some(_) => Ok(()),
            None => Err("sizes overflow".into()),
        }
    }

    /// Number of policy parameters this config implies, computed without allocating (None on
    /// overflow). Snapshot loading compares it with the stored tensors before building.
    pub fn num_params(&self) -> Option<usize> {
        fn mlp(sizes: &[usize]) -> Option<usize> {
            sizes.windows(2).try_fold(0usize, |acc, w| {
                acc.checked_add(w[0].checked_mul(w[1])?.checked_add(w[1])?)
            })
        }
        fn chain(first: usize, hidden: &[usize], last: usize) -> Vec<usize> {
            let mut v = vec![first];
            v.extend(hidden);
            v.push(last);
            v
        }
        let lstm = |i: usize, h: usize| -> Option<usize> {
            (4 * h).checked_mul(i.checked_add(h)?.checked_add(1)?)
        };
        let l = self.embed_dim;
        let enc = || -> Option<usize> {
            match self.obs {
                ObsSpec::Features { dim } => mlp(&chain(dim, &self.enc_hidden, l)),
                ObsSpec::Camera {
                    channels,
                    height,
                    width,
                } => {
                    let (h1, w1) = (
                        (height + 2).saturating_sub(4) / 2 + 1,
                        (width + 2).saturating_sub(4) / 2 + 1,
                    );
                    let (h2, w2) = (
                        (h1 + 2).saturating_sub(4) / 2 + 1,
                        (w1 + 2).saturating_sub(4) / 2 + 1,
                    );
                    let conv = (channels.checked_mul(16)?.checked_mul(8)?)
                        .checked_add(8 + 128 * 16 + 16)?;
                    conv.checked_add(mlp(&[16usize.checked_mul(h2)?.checked_mul(w2)?, l])?)
                }
            }
        };
        let body = match self.kind {
            PolicyKind::Magail => {
                let mut n = enc()?;
                if self.use_local {
                    n = n
                        .checked_add(2 * lstm(l, l)?)?
                        .checked_add(l.checked_mul(self.local_slots)?)?;
                }
                if self.use_global {
                    n = n.checked_add(2 * lstm(l, l)?)?;
                }
                n.checked_add(mlp(&[self.concat_dim(), self.aug_dim])?)?
                    .checked_add(mlp(&chain(
                        self.aug_dim + self.code_dim,
                        &self.head_hidden,
                        self.act_dim,
                    ))?)?
            }
            PolicyKind::Gru => {
                let g = self.gru_hidden;
                enc()?
                    .checked_add((3 * g).checked_mul(l.checked_add(g)?.checked_add(2)?)?)?
                    .checked_add(mlp(&chain(
                        g + self.code_dim,
                        &self.head_hidden,
                        self.act_dim,
                    ))?)?
            }
            PolicyKind::Mlp => {
                let mut hidden = self.enc_hidden.clone();
                hidden.extend(&self.head_hidden);
                mlp(&chain(
                    self.obs_dim() + self.code_dim,
                    &hidden,
                    self.act_dim,
                ))?
            }
        };
        body.checked_add(self.act_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::Policy;
    use crate::params::ModuleExt;

    #[test]
    fn parameter_count_formula_matches_built_models() {
        let mut cfgs = Vec::new();
        for kind in [PolicyKind::Magail, PolicyKind::Gru, PolicyKind::Mlp] {
            for (ul, ug, code) in [
                (true, true, 0),
                (false, true, 2),
                (true, false, 0),
                (false, false, 3),
            ] {
                let mut c = ModelConfig::tiny().with_kind(kind);
                c.use_local = ul;
                c.use_global = ug;
                c.code_dim = code;
                cfgs.push(c.clone());
                c.obs = ObsSpec::Camera {
                    channels: 3,
                    height: 9,
                    width: 12,
                };
                cfgs.push(c);
            }
        }
        for c in cfgs {
            assert!(c.validate().is_ok());
            let p = Policy::<f32>::new(&c);
            assert_eq!(
                c.num_params(),
                Some(p.num_params()),
                "{:?} {:?}",
                c.kind,
                c.obs
            );
        }
        for name in ["tiny", "quick", "paper"] {
            let c = ModelConfig::preset(name).expect("preset");
            assert!(c.validate().is_ok(), "{name}");
            let json = serde_json::to_string(&c).expect("json");
            assert_eq!(serde_json::from_str::<ModelConfig>(&json).expect("back"), c);
        }
        assert_eq!(ModelConfig::paper().embed_dim, 256);
        assert_eq!(
            (
                ModelConfig::paper().local_slots,
                ModelConfig::paper().global_slots
            ),
            (500, 25_000)
        );
        let mut bad = ModelConfig::tiny();
        bad.obs = ObsSpec::Camera {
            channels: 1,
            height: 2,
            width: 8,
        };
        assert!(bad.validate().is_err());
    }

    /// `global_demos` is absent from the JSON unless set (snapshots written before it existed,
    /// and today's default, read and write the same bytes), and must divide the slots.
    #[test]
    fn global_read_is_written_only_when_stateless_and_needs_a_global_memory() {
        let mut c = ModelConfig::tiny();
        let json = serde_json::to_string(&c).expect("json");
        assert!(!json.contains("global_read"), "{json}");
        c.global_read = GlobalRead::Stateless;
        let json = serde_json::to_string(&c).expect("json");
        assert!(json.contains(r#""global_read":"stateless""#), "{json}");
        assert_eq!(serde_json::from_str::<ModelConfig>(&json).expect("read"), c);
        assert_eq!(c.validate(), Ok(()));
        let e = serde_json::from_str::<ModelConfig>(&json.replace("stateless", "sometimes"))
            .expect_err("unknown read");
        assert!(e.to_string().contains("sometimes"), "{e}");
        c.use_global = false;
        let e = c.validate().expect_err("no global memory to read");
        assert!(e.contains("global_read"), "{e}");
        let mut g = ModelConfig::tiny().with_kind(PolicyKind::Gru);
        g.global_read = GlobalRead::Stateless;
        assert!(g.validate().is_err());
    }

    #[test]
    fn global_demos_is_optional_and_divides_the_slots() {
        let mut c = ModelConfig::tiny();
        let json = serde_json::to_string(&c).expect("json");
        assert!(!json.contains("global_demos"), "{json}");
        assert_eq!(serde_json::from_str::<ModelConfig>(&json).expect("read"), c);
        c.global_demos = Some(4);
        let json = serde_json::to_string(&c).expect("json");
        assert_eq!(serde_json::from_str::<ModelConfig>(&json).expect("read"), c);
        assert_eq!(c.validate(), Ok(()));
        c.global_demos = Some(5);
        let e = c.validate().expect_err("32 slots over 5 demos");
        assert!(e.contains("global_demos = 5"), "{e}");
        c.global_demos = Some(0);
        assert!(c.validate().is_err());
    }
}

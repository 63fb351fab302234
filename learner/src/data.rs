//! Expert demonstrations as training matrices.

use magail_model::Rng;
use magail_sim::demo::DemoSet;
use nalgebra::DMatrix;

/// One expert episode: observations (obs_dim × T), actions (3 × T), and its style index.
#[derive(Clone, Debug)]
pub struct ExpertEpisode {
    pub obs: DMatrix<f64>,
    pub actions: DMatrix<f64>,
    pub style: usize,
}

/// All expert episodes used for training.
#[derive(Clone, Debug)]
pub struct ExpertData {
    pub episodes: Vec<ExpertEpisode>,
}

impl ExpertData {
    pub fn from_demos(set: &DemoSet) -> ExpertData {
        let episodes = set
            .episodes
            .iter()
            .map(|e| {
                let n = e.frames();
                let dim = e.obs.len() / n.max(1);
                ExpertEpisode {
                    obs: DMatrix::from_iterator(dim, n, e.obs.iter().map(|v| *v as f64)),
                    actions: DMatrix::from_iterator(3, n, e.actions.iter().map(|v| *v as f64)),
                    style: e.style.index() as usize,
                }
            })
            .collect();
        ExpertData { episodes }
    }

    /// Every observation as one matrix (obs_dim × all frames).
    pub fn all_obs(&self) -> DMatrix<f64> {
        hcat(self.episodes.iter().map(|e| &e.obs))
    }

    pub fn all_actions(&self) -> DMatrix<f64> {
        hcat(self.episodes.iter().map(|e| &e.actions))
    }

    /// A seeded split of episode indices into (train, validation).
    pub fn split(&self, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
        let mut idx: Vec<usize> = (0..self.episodes.len()).collect();
        shuffle(&mut idx, &mut Rng::new(seed ^ 0x5B11_7000));
        let n_val = validation_count(self.episodes.len(), val_fraction);
        let val = idx.split_off(idx.len() - n_val);
        (idx, val)
    }

    /// The frames the global memory is built from: `slots` frames taken as the first
    /// `slots / n` frames of `n` sampled demos, `n = max(1, slots / episode_length)`.
    pub fn global_batch(&self, slots: usize, rng: &mut Rng) -> (DMatrix<f64>, usize) {
        let every: Vec<usize> = (0..self.episodes.len()).collect();
        self.global_batch_of(&every, slots, rng)
    }

    /// [`ExpertData::global_batch`] drawing its demos from `pool` only (episode indices):
    /// behavioural cloning builds M^G from its training split, so the demos it validates on
    /// never sit in the memory the policy reads.
    pub fn global_batch_of(
        &self,
        pool: &[usize],
        slots: usize,
        rng: &mut Rng,
    ) -> (DMatrix<f64>, usize) {
        let len = self.episodes.first().map_or(1, |e| e.obs.ncols()).max(1);
        let n = (slots / len).clamp(1, pool.len().max(1));
        let per = slots / n;
        let mut picks = pool.to_vec();
        shuffle(&mut picks, rng);
        let dim = self.episodes.first().map_or(0, |e| e.obs.nrows());
        let mut out = DMatrix::zeros(dim, per * n);
        for (k, &i) in picks.iter().take(n).enumerate() {
            let e = &self.episodes[i].obs;
            for t in 0..per.min(e.ncols()) {
                out.column_mut(k * per + t).copy_from(&e.column(t));
            }
        }
        (out, n)
    }
}

/// How many of `episodes` demos [`ExpertData::split`] holds out at `val_fraction` (at least
/// one demo is always left to train on).
pub fn validation_count(episodes: usize, val_fraction: f64) -> usize {
    ((episodes as f64 * val_fraction).round() as usize).min(episodes.saturating_sub(1))
}

/// Concatenates matrices with the same row count side by side.
pub fn hcat<'a>(parts: impl Iterator<Item = &'a DMatrix<f64>> + Clone) -> DMatrix<f64> {
    let rows = parts.clone().next().map_or(0, |m| m.nrows());
    let cols: usize = parts.clone().map(|m| m.ncols()).sum();
    let mut out = DMatrix::zeros(rows, cols);
    let mut c = 0;
    for m in parts {
        out.columns_mut(c, m.ncols()).copy_from(m);
        c += m.ncols();
    }
    out
}

/// Fisher–Yates shuffle with the model crate's seeded generator.
pub fn shuffle<T>(v: &mut [T], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.below(i + 1);
        v.swap(i, j);
    }
}

//! Expert demonstrations as training matrices.

use magail_model::{ModelConfig, Rng};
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
    /// Demonstrations MA-GAIL's global memory is written from instead of `episodes`
    /// (`[global_memory] layouts`: demos driven on other tracks). Empty (the default): M^G is
    /// written from the training demos. They are never trained or validated on.
    pub memory: Vec<ExpertEpisode>,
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
        ExpertData {
            episodes,
            memory: Vec::new(),
        }
    }

    /// The same data, with M^G written from `memory`'s demos instead of the training ones.
    pub fn with_memory_demos(mut self, memory: &DemoSet) -> ExpertData {
        self.memory = ExpertData::from_demos(memory).episodes;
        self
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

    /// The frames the global memory is written from and how many demos they come from
    /// (`model.global_slots` frames; [`ExpertData::global_batch_of`] over every demo).
    pub fn global_batch(&self, model: &ModelConfig, rng: &mut Rng) -> (DMatrix<f64>, usize) {
        let every: Vec<usize> = (0..self.episodes.len()).collect();
        self.global_batch_of(&every, model, rng)
    }

    /// `model.global_slots` frames from `n` demos drawn from `pool` (episode indices), laid out
    /// demo after demo for the lockstep build: a window of `global_slots / n` consecutive
    /// frames of each. By default `n` is as many whole demos as fill the slots (at least one,
    /// of which the first `global_slots` frames are used when it is longer: the paper's
    /// construction, drawing nothing but the demos). With `model.global_demos = n` a window
    /// shorter than its demo starts at a seeded random frame, so every part of a demo can
    /// reach the memory.
    /// Behavioural cloning passes its training split as `pool`, so the demos it validates on
    /// never sit in the memory the policy reads. With memory demos of their own
    /// ([`ExpertData::memory`]) the draw is from all of them and `pool` is not used.
    pub fn global_batch_of(
        &self,
        pool: &[usize],
        model: &ModelConfig,
        rng: &mut Rng,
    ) -> (DMatrix<f64>, usize) {
        let every_memory_demo: Vec<usize>;
        let (source, pool) = if self.memory.is_empty() {
            (&self.episodes, pool)
        } else {
            every_memory_demo = (0..self.memory.len()).collect();
            (&self.memory, every_memory_demo.as_slice())
        };
        let slots = model.global_slots;
        let len = source.first().map_or(1, |e| e.obs.ncols());
        let n = global_demos_for(model, len).clamp(1, pool.len().max(1));
        let random_windows = model.global_demos.is_some();
        let per = slots / n;
        let mut picks = pool.to_vec();
        shuffle(&mut picks, rng);
        let dim = source.first().map_or(0, |e| e.obs.nrows());
        let mut out = DMatrix::zeros(dim, per * n);
        for (k, &i) in picks.iter().take(n).enumerate() {
            let e = &source[i].obs;
            let start = if random_windows && e.ncols() > per {
                rng.below(e.ncols() - per + 1)
            } else {
                0
            };
            let window = per.min(e.ncols() - start);
            out.columns_mut(k * per, window)
                .copy_from(&e.columns(start, window));
        }
        (out, n)
    }
}

/// How many demos of `frames` frames a global memory of `model` is written from:
/// `model.global_demos`, or as many whole demos as fill its slots (at least one).
pub fn global_demos_for(model: &ModelConfig, frames: usize) -> usize {
    model
        .global_demos
        .unwrap_or((model.global_slots / frames.max(1)).max(1))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Demos whose observation row 0 names the frame: `1000 × demo + frame`.
    fn labelled(demos: usize, frames: usize) -> ExpertData {
        ExpertData {
            episodes: (0..demos)
                .map(|d| ExpertEpisode {
                    obs: DMatrix::from_fn(2, frames, |_, t| (1000 * d + t) as f64),
                    actions: DMatrix::zeros(3, frames),
                    style: d % 3,
                })
                .collect(),
            memory: Vec::new(),
        }
    }

    /// The (demo, first frame) of each window, checking that every window is consecutive
    /// frames of one demo.
    fn windows(gobs: &DMatrix<f64>, n: usize) -> Vec<(usize, usize)> {
        let per = gobs.ncols() / n;
        (0..n)
            .map(|k| {
                let first = gobs[(0, k * per)] as usize;
                for t in 0..per {
                    assert_eq!(gobs[(0, k * per + t)] as usize, first + t, "window {k}");
                }
                (first / 1000, first % 1000)
            })
            .collect()
    }

    #[test]
    fn by_default_the_memory_holds_whole_demos_from_their_first_frame() {
        let data = labelled(6, 10);
        let mut model = ModelConfig::tiny();
        model.global_slots = 30;
        let (gobs, n) = data.global_batch_of(&[0, 2, 3, 5], &model, &mut Rng::new(1));
        assert_eq!((n, gobs.ncols()), (3, 30));
        let w = windows(&gobs, n);
        assert!(
            w.iter()
                .all(|&(d, start)| start == 0 && [0, 2, 3, 5].contains(&d)),
            "{w:?}"
        );
        // a memory smaller than a demo is the prefix of one
        model.global_slots = 4;
        let (gobs, n) = data.global_batch_of(&[1, 4], &model, &mut Rng::new(1));
        assert_eq!((n, gobs.ncols()), (1, 4));
        assert_eq!(windows(&gobs, n)[0].1, 0);
    }

    #[test]
    fn global_demos_writes_seeded_random_windows_of_distinct_pool_demos() {
        let data = labelled(12, 10);
        let mut model = ModelConfig::tiny();
        model.global_slots = 20;
        model.global_demos = Some(5);
        let pool: Vec<usize> = (0..12).filter(|d| d % 2 == 1).chain([0, 4]).collect();
        let mut starts = std::collections::BTreeSet::new();
        for seed in 0..40 {
            let (gobs, n) = data.global_batch_of(&pool, &model, &mut Rng::new(seed));
            assert_eq!((n, gobs.ncols()), (5, 20));
            let w = windows(&gobs, n);
            let mut demos: Vec<usize> = w.iter().map(|&(d, _)| d).collect();
            demos.sort_unstable();
            demos.dedup();
            assert_eq!(demos.len(), 5, "distinct demos {w:?}");
            assert!(demos.iter().all(|d| pool.contains(d)), "{w:?}");
            starts.extend(w.iter().map(|&(_, s)| s));
            let again = data.global_batch_of(&pool, &model, &mut Rng::new(seed)).0;
            assert_eq!(gobs, again, "seed {seed}");
        }
        // 4-frame windows of 10-frame demos start anywhere in 0..=6, the last frames included
        assert_eq!(starts, (0..=6).collect(), "window starts");
    }

    /// With memory demos of their own, every global batch is drawn from them (all of them,
    /// whatever pool BC passes) and never from the training demos.
    #[test]
    fn memory_demos_replace_the_training_demos_in_every_global_batch() {
        let mut data = labelled(6, 10);
        data.memory = labelled(10, 10)
            .episodes
            .into_iter()
            .skip(6)
            .collect::<Vec<_>>();
        let mut model = ModelConfig::tiny();
        model.global_slots = 20;
        let mut drawn = std::collections::BTreeSet::new();
        for seed in 0..30 {
            let (gobs, n) = data.global_batch_of(&[0, 1], &model, &mut Rng::new(seed));
            assert_eq!((n, gobs.ncols()), (2, 20));
            drawn.extend(windows(&gobs, n).into_iter().map(|(d, _)| d));
            let (every, _) = data.global_batch(&model, &mut Rng::new(seed));
            assert_eq!(every, gobs, "the pool is not used");
        }
        // labelled demo d has frames 1000 d + t: memory demos are 6..=9
        assert_eq!(
            drawn,
            (6..=9).collect(),
            "every memory demo, no training demo"
        );
    }
}

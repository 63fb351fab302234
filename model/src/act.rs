//! Vectorised acting: a policy steps B environments in lockstep (observations obs_dim × B).
//!
//! All buffers are allocated once in [`ActState::new`]; a step allocates nothing in this crate
//! (matrixmultiply allocates its own packing buffer inside each large gemm; the camera
//! encoder's conv path allocates its im2col buffers). The local memories are per environment;
//! the global memory is shared by the batch, read-only, so its read is two gemms
//! (`A = M^Gᵀ Q`, `m = M^G α`).

use crate::attention::{FusedScratch, attend_shared_fused, softmax_slice};
use crate::config::GlobalRead;
use crate::layers::{Act, MlpBuf};
use crate::linalg::vstack_into;
use crate::memory::{slot_read, slot_scores, slot_write_then_scores};
use crate::nets::{Encoder, Policy};
use crate::real::Real;
use nalgebra::DMatrix;

/// Recurrent and scratch state for B environments.
#[derive(Clone, Debug)]
pub struct ActState<T: Real> {
    batch: usize,
    x: DMatrix<T>,
    enc: Option<MlpBuf<T>>,
    s: DMatrix<T>,
    // local memory: controller states, memories, α, read
    lh_r: DMatrix<T>,
    lc_r: DMatrix<T>,
    lh_w: DMatrix<T>,
    lc_w: DMatrix<T>,
    local_mems: Vec<DMatrix<T>>,
    /// Env b's memory still owes the write (α in `l_alpha`, m̀ in `lh_w`) of its last step.
    pending_write: Vec<bool>,
    l_alpha: DMatrix<T>,
    ml: DMatrix<T>,
    // global memory read controller
    gh_r: DMatrix<T>,
    gc_r: DMatrix<T>,
    g_scratch: FusedScratch<T>,
    mg: DMatrix<T>,
    // GRU
    gru_h: DMatrix<T>,
    gru_ax: DMatrix<T>,
    gru_ah: DMatrix<T>,
    // LSTM scratch
    z: DMatrix<T>,
    tc: DMatrix<T>,
    concat: DMatrix<T>,
    aug: DMatrix<T>,
    head_in: DMatrix<T>,
    head: MlpBuf<T>,
    /// Latent code per environment (code_dim × B), set by the caller for InfoGAIL.
    pub code: DMatrix<T>,
}

fn zero_col<T: Real>(m: &mut DMatrix<T>, b: usize) {
    if m.ncols() > b {
        m.column_mut(b).fill(T::c(0.0));
    }
}

impl<T: Real> ActState<T> {
    /// Buffers for `batch` environments, all at an episode start.
    pub fn new(policy: &Policy<T>, batch: usize) -> Self {
        let cfg = policy.config();
        let l = cfg.embed_dim;
        let z = |r: usize| DMatrix::zeros(r, batch);
        let e = || DMatrix::zeros(0, batch);
        let mut st = ActState {
            batch,
            x: z(cfg.obs_dim()),
            enc: None,
            s: e(),
            lh_r: e(),
            lc_r: e(),
            lh_w: e(),
            lc_w: e(),
            local_mems: Vec::new(),
            pending_write: vec![false; batch],
            l_alpha: e(),
            ml: e(),
            gh_r: e(),
            gc_r: e(),
            g_scratch: FusedScratch::new(l, batch),
            mg: e(),
            gru_h: e(),
            gru_ax: e(),
            gru_ah: e(),
            z: e(),
            tc: e(),
            concat: e(),
            aug: e(),
            head_in: e(),
            head: MlpBuf { hs: Vec::new() },
            code: z(cfg.code_dim),
        };
        match policy {
            Policy::Magail(p) => {
                if let Encoder::Mlp(m) = &p.enc {
                    st.enc = Some(m.buffers(batch));
                }
                st.s = z(l);
                st.z = z(4 * l);
                st.tc = z(l);
                if let Some(lm) = &p.local {
                    st.lh_r = z(l);
                    st.lc_r = z(l);
                    st.lh_w = z(l);
                    st.lc_w = z(l);
                    st.local_mems = vec![lm.init.value.clone(); batch];
                    st.l_alpha = z(lm.slots());
                    st.ml = z(l);
                }
                if p.global.is_some() {
                    st.gh_r = z(l);
                    st.gc_r = z(l);
                    st.mg = z(l);
                }
                st.concat = z(cfg.concat_dim());
                st.aug = z(cfg.aug_dim);
                st.head_in = z(cfg.aug_dim + cfg.code_dim);
                st.head = p.head.buffers(batch);
            }
            Policy::Gru(p) => {
                if let Encoder::Mlp(m) = &p.enc {
                    st.enc = Some(m.buffers(batch));
                }
                st.s = z(l);
                st.gru_h = z(cfg.gru_hidden);
                st.gru_ax = z(3 * cfg.gru_hidden);
                st.gru_ah = z(3 * cfg.gru_hidden);
                st.head_in = z(cfg.gru_hidden + cfg.code_dim);
                st.head = p.head.buffers(batch);
            }
            Policy::Mlp(p) => {
                st.head_in = z(cfg.obs_dim() + cfg.code_dim);
                st.head = p.mean.buffers(batch);
            }
        }
        st
    }

    /// Number of environments.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Reset environment `b` to an episode start (local memory ← initial content, recurrent
    /// states ← 0). The global memory is untouched (actors never write it).
    pub fn reset(&mut self, policy: &Policy<T>, b: usize) {
        for m in [
            &mut self.lh_r,
            &mut self.lc_r,
            &mut self.lh_w,
            &mut self.lc_w,
            &mut self.gh_r,
            &mut self.gc_r,
            &mut self.gru_h,
        ] {
            zero_col(m, b);
        }
        if let (Policy::Magail(p), Some(mem)) = (policy, self.local_mems.get_mut(b))
            && let Some(lm) = &p.local
        {
            mem.copy_from(&lm.init.value);
        }
        if let Some(p) = self.pending_write.get_mut(b) {
            *p = false;
        }
    }

    /// Local memory reads m^L of the last step (l × B); empty without a local memory.
    pub fn local_read(&self) -> &DMatrix<T> {
        &self.ml
    }
    /// Augmented states s̀ of the last step (aug_dim × B; MA-GAIL only).
    pub fn augmented(&self) -> &DMatrix<T> {
        &self.aug
    }
    /// Means of the last step (act_dim × B).
    pub fn means(&self) -> &DMatrix<T> {
        &self.head.hs[self.head.hs.len() - 1]
    }
}

impl<T: Real> Policy<T> {
    /// Acting state for `batch` environments.
    pub fn act_state(&self, batch: usize) -> ActState<T> {
        ActState::new(self, batch)
    }

    /// One lockstep step: observations (obs_dim × B) → action means (act_dim × B).
    /// The caller samples `a = μ + σ ε` (see [`crate::policy::sample_actions`]).
    pub fn act<'s>(&self, st: &'s mut ActState<T>, obs: &DMatrix<T>) -> &'s DMatrix<T> {
        st.x.copy_from(obs);
        let norm = self.normalizer();
        if norm.dim() == st.x.nrows() {
            norm.apply(&mut st.x);
        }
        match self {
            Policy::Mlp(p) => {
                if p.cfg.code_dim > 0 {
                    vstack_into(&[&st.x, &st.code], &mut st.head_in);
                    p.mean.forward_into(&st.head_in, &mut st.head);
                } else {
                    p.mean.forward_into(&st.x, &mut st.head);
                }
            }
            Policy::Gru(p) => {
                encode(&p.enc, &st.x, &mut st.enc, &mut st.s);
                p.gru
                    .step_inplace(&st.s, &mut st.gru_h, &mut st.gru_ax, &mut st.gru_ah);
                if p.cfg.code_dim > 0 {
                    vstack_into(&[&st.gru_h, &st.code], &mut st.head_in);
                    p.head.forward_into(&st.head_in, &mut st.head);
                } else {
                    p.head.forward_into(&st.gru_h, &mut st.head);
                }
            }
            Policy::Magail(p) => {
                let l = p.cfg.embed_dim;
                encode(&p.enc, &st.x, &mut st.enc, &mut st.s);
                if let Some(lm) = &p.local {
                    lm.module.read.step_inplace(
                        &st.s,
                        &mut st.lh_r,
                        &mut st.lc_r,
                        &mut st.z,
                        &mut st.tc,
                    );
                    let k = lm.slots();
                    // Step t's write is deferred into step t+1's scoring pass, so each slot is
                    // loaded twice per step (write+score, read) instead of three times.
                    for (b, mem) in st.local_mems.iter_mut().enumerate() {
                        let ab = &mut st.l_alpha.as_mut_slice()[b * k..(b + 1) * k];
                        let qb = &st.lh_r.as_slice()[b * l..(b + 1) * l];
                        if st.pending_write[b] {
                            slot_write_then_scores(
                                mem.as_mut_slice(),
                                l,
                                ab,
                                &st.lh_w.as_slice()[b * l..(b + 1) * l],
                                qb,
                            );
                        } else {
                            slot_scores(mem.as_slice(), l, qb, ab);
                        }
                        softmax_slice(ab);
                        slot_read(
                            mem.as_slice(),
                            l,
                            ab,
                            &mut st.ml.as_mut_slice()[b * l..(b + 1) * l],
                        );
                    }
                    lm.module.write.step_inplace(
                        &st.ml,
                        &mut st.lh_w,
                        &mut st.lc_w,
                        &mut st.z,
                        &mut st.tc,
                    );
                    st.pending_write.iter_mut().for_each(|p| *p = true);
                }
                if let Some(g) = &p.global {
                    if p.cfg.global_read == GlobalRead::Stateless {
                        st.gh_r.fill(T::c(0.0));
                        st.gc_r.fill(T::c(0.0));
                    }
                    g.read
                        .step_inplace(&st.s, &mut st.gh_r, &mut st.gc_r, &mut st.z, &mut st.tc);
                    attend_shared_fused(&p.global_mem, &st.gh_r, &mut st.mg, &mut st.g_scratch);
                }
                match (p.local.is_some(), p.global.is_some()) {
                    (true, true) => vstack_into(&[&st.s, &st.ml, &st.mg], &mut st.concat),
                    (true, false) => vstack_into(&[&st.s, &st.ml], &mut st.concat),
                    (false, true) => vstack_into(&[&st.s, &st.mg], &mut st.concat),
                    (false, false) => st.concat.copy_from(&st.s),
                }
                p.fc.forward_into(&st.concat, &mut st.aug);
                Act::Tanh.apply(&mut st.aug);
                if p.cfg.code_dim > 0 {
                    vstack_into(&[&st.aug, &st.code], &mut st.head_in);
                    p.head.forward_into(&st.head_in, &mut st.head);
                } else {
                    p.head.forward_into(&st.aug, &mut st.head);
                }
            }
        }
        st.means()
    }
}

fn encode<T: Real>(
    enc: &Encoder<T>,
    x: &DMatrix<T>,
    buf: &mut Option<MlpBuf<T>>,
    s: &mut DMatrix<T>,
) {
    match (enc, buf) {
        (Encoder::Mlp(m), Some(b)) => {
            m.forward_into(x, b);
            s.copy_from(&b.hs[b.hs.len() - 1]);
        }
        _ => s.copy_from(&enc.forward(x).0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ModelConfig, ObsSpec, PolicyKind};
    use crate::policy::{GaussianPolicy, SeqBatch, split_steps};
    use crate::rng::Rng;

    /// Stepping B envs in lockstep gives the same means as the training forward pass over
    /// the same sequences (which runs the memories through `forward_seq`), and reset works.
    #[test]
    fn lockstep_acting_matches_training_forward() {
        let mut variants = vec![
            ModelConfig::tiny(),
            ModelConfig::tiny().with_kind(PolicyKind::Gru),
            ModelConfig::tiny().with_kind(PolicyKind::Mlp),
        ];
        let mut c = ModelConfig::tiny();
        c.use_global = false;
        c.code_dim = 2;
        variants.push(c);
        let mut c = ModelConfig::tiny();
        c.global_read = GlobalRead::Stateless;
        variants.push(c);
        let mut c = ModelConfig::tiny();
        c.obs = ObsSpec::Camera {
            channels: 2,
            height: 8,
            width: 8,
        };
        variants.push(c);
        for cfg in variants {
            let mut p = Policy::<f64>::new(&cfg);
            let mut rng = Rng::new(2);
            if let Some(g) = p.global_memory_mut() {
                g.iter_mut().for_each(|v| *v = rng.normal());
            }
            let (steps, b) = (6, 3);
            let obs = DMatrix::from_fn(cfg.obs_dim(), steps * b, |_, _| rng.normal());
            let code = DMatrix::from_fn(cfg.code_dim, b, |i, j| if i == j % 2 { 1.0 } else { 0.0 });
            let mut batch = SeqBatch::new(obs.clone(), steps, b);
            if cfg.code_dim > 0 {
                batch = batch.with_code(code.clone());
            }
            let (means, _) = p.forward(&batch);
            let mut st = p.act_state(b);
            st.code.copy_from(&code);
            for (t, o) in split_steps(&obs, steps, b).iter().enumerate() {
                let m = p.act(&mut st, o).clone();
                let err = (&m - means.columns(t * b, b)).abs().max();
                assert!(err < 1e-10, "{} {:?} step {t}: {err}", cfg.name, cfg.kind);
            }
            // after resetting every env, the first step repeats
            for e in 0..b {
                st.reset(&p, e);
            }
            let m = p.act(&mut st, &obs.columns(0, b).into_owned()).clone();
            assert!((&m - means.columns(0, b)).abs().max() < 1e-10, "reset");
        }
    }
}

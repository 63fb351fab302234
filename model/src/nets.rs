//! The networks: encoders, the MA-GAIL / GRU / MLP Gaussian policies, WGAN critic, value net
//! and InfoGAIL posterior.

use crate::config::{GlobalRead, ModelConfig, ObsSpec, PolicyKind};
use crate::conv::{Conv2d, ConvCache, ConvShape};
use crate::layers::{Act, Linear, Mlp, MlpCache};
use crate::linalg::vstack;
use crate::lstm::{Gru, GruCache};
use crate::memory::{Ctrl, LocalMemory, MemMode, MemTrace, MemoryModule, build_global};
use crate::normalizer::Normalizer;
use crate::params::{Module, Param, Tangents, visit_child, visit_child_mut};
use crate::policy::{GaussianPolicy, SeqBatch, join_steps, split_steps};
use crate::real::Real;
use crate::rng::Rng;
use crate::trunk::Trunk;
use nalgebra::DMatrix;

fn rows<T: Real>(m: &DMatrix<T>, r0: usize, n: usize) -> DMatrix<T> {
    m.rows(r0, n).into_owned()
}

/// Small conv net for `[C, H, W]` camera rasters: conv(k4,s2,p1)→ReLU→conv(k4,s2,p1)→ReLU→
/// Linear→tanh.
#[derive(Clone, Debug)]
pub struct ConvEncoder<T: Real> {
    /// First convolution (C → 8).
    pub c1: Conv2d<T>,
    /// Second convolution (8 → 16).
    pub c2: Conv2d<T>,
    /// Projection to the embedding.
    pub fc: Linear<T>,
}

/// Conv encoder cache: conv caches, post-ReLU outputs and the tanh output.
#[derive(Clone, Debug)]
pub struct ConvEncCache<T: Real> {
    k1: ConvCache<T>,
    y1: DMatrix<T>,
    k2: ConvCache<T>,
    y2: DMatrix<T>,
    s: DMatrix<T>,
}

/// Encoder forward cache.
#[derive(Clone, Debug)]
pub enum EncCache<T: Real> {
    /// MLP encoder.
    Mlp(MlpCache<T>),
    /// Conv encoder.
    Conv(Box<ConvEncCache<T>>),
}

/// Observation encoder s_t = enc(o_t) (embedding in (−1, 1) via tanh).
#[derive(Clone, Debug)]
pub enum Encoder<T: Real> {
    /// MLP over feature vectors.
    Mlp(Mlp<T>),
    /// Conv net over camera rasters.
    Conv(Box<ConvEncoder<T>>),
}

impl<T: Real> Encoder<T> {
    /// Encoder for the config's observation layout, output width `out`.
    pub fn new(cfg: &ModelConfig, out: usize, rng: &mut Rng) -> Self {
        match cfg.obs {
            ObsSpec::Features { dim } => {
                let mut sizes = vec![dim];
                sizes.extend(&cfg.enc_hidden);
                sizes.push(out);
                Encoder::Mlp(Mlp::new(&sizes, cfg.act, Act::Tanh, 1.0, rng))
            }
            ObsSpec::Camera {
                channels,
                height,
                width,
            } => {
                let s1 = ConvShape {
                    c_in: channels,
                    h: height,
                    w: width,
                    c_out: 8,
                    k: 4,
                    stride: 2,
                    pad: 1,
                };
                let s2 = ConvShape {
                    c_in: 8,
                    h: s1.h_out(),
                    w: s1.w_out(),
                    c_out: 16,
                    k: 4,
                    stride: 2,
                    pad: 1,
                };
                let c1 = Conv2d::new(s1, rng);
                let c2 = Conv2d::new(s2, rng);
                let fc = Linear::new(s2.out_len(), out, 1.0, rng);
                Encoder::Conv(Box::new(ConvEncoder { c1, c2, fc }))
            }
        }
    }
    /// Encode a batch (obs_dim × N → out × N).
    pub fn forward(&self, x: &DMatrix<T>) -> (DMatrix<T>, EncCache<T>) {
        match self {
            Encoder::Mlp(m) => {
                let c = m.forward(x);
                (c.out().clone(), EncCache::Mlp(c))
            }
            Encoder::Conv(e) => {
                let (mut y1, k1) = e.c1.forward(x);
                Act::Relu.apply(&mut y1);
                let (mut y2, k2) = e.c2.forward(&y1);
                Act::Relu.apply(&mut y2);
                let mut s = e.fc.forward(&y2);
                Act::Tanh.apply(&mut s);
                (
                    s.clone(),
                    EncCache::Conv(Box::new(ConvEncCache { k1, y1, k2, y2, s })),
                )
            }
        }
    }
    /// Backward (parameter gradients only; observations are constants).
    pub fn backward(&mut self, cache: &EncCache<T>, ds: &DMatrix<T>) {
        match (self, cache) {
            (Encoder::Mlp(m), EncCache::Mlp(c)) => {
                m.backward(c, ds);
            }
            (Encoder::Conv(e), EncCache::Conv(b)) => {
                let ConvEncCache { k1, y1, k2, y2, s } = &**b;
                let mut d = ds.clone();
                Act::Tanh.backward_inplace(s, &mut d);
                let mut d2 = e.fc.backward(y2, &d);
                Act::Relu.backward_inplace(y2, &mut d2);
                let mut d1 = e.c2.backward(k2, &d2);
                Act::Relu.backward_inplace(y1, &mut d1);
                e.c1.backward(k1, &d1);
            }
            _ => debug_assert!(false, "encoder cache does not match the encoder"),
        }
    }
}

impl<T: Real> Module<T> for Encoder<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        match self {
            Encoder::Mlp(m) => m.visit(f),
            Encoder::Conv(e) => {
                visit_child(&e.c1, "c1", f);
                visit_child(&e.c2, "c2", f);
                visit_child(&e.fc, "fc", f);
            }
        }
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        match self {
            Encoder::Mlp(m) => m.visit_mut(f),
            Encoder::Conv(e) => {
                visit_child_mut(&mut e.c1, "c1", f);
                visit_child_mut(&mut e.c2, "c2", f);
                visit_child_mut(&mut e.fc, "fc", f);
            }
        }
    }
}

fn head_sizes(inp: usize, hidden: &[usize], out: usize) -> Vec<usize> {
    let mut s = vec![inp];
    s.extend(hidden);
    s.push(out);
    s
}

fn normalised<T: Real>(norm: &Normalizer<T>, obs: &DMatrix<T>) -> DMatrix<T> {
    let mut x = obs.clone();
    if norm.dim() == x.nrows() {
        norm.apply(&mut x);
    }
    x
}

fn with_code<T: Real>(x: DMatrix<T>, batch: &SeqBatch<T>, code_dim: usize) -> DMatrix<T> {
    if code_dim == 0 {
        return x;
    }
    let code = batch
        .code_per_column()
        .unwrap_or_else(|| DMatrix::zeros(code_dim, x.ncols()));
    vstack(&[&x, &code])
}

/// MA-GAIL policy: s = enc(o), m^L / m^G from the memories, s̀ = tanh(FC([s; m^L; m^G])),
/// μ = head([s̀; c]), learned log σ.
#[derive(Clone, Debug)]
pub struct MagailPolicy<T: Real> {
    /// Configuration.
    pub cfg: ModelConfig,
    /// Input normaliser (not trained).
    pub norm: Normalizer<T>,
    /// Observation encoder.
    pub enc: Encoder<T>,
    /// Local memory (None for the /M^L ablation).
    pub local: Option<LocalMemory<T>>,
    /// Global memory controllers (None for the /M^G ablation).
    pub global: Option<MemoryModule<T>>,
    /// Global memory content M^G (l × k_G); read-only while acting, rebuilt by the learner.
    pub global_mem: DMatrix<T>,
    /// Augmented-state FC.
    pub fc: Linear<T>,
    /// Mean head.
    pub head: Mlp<T>,
    /// log σ (act_dim × 1), last in visit order.
    pub log_std: Param<T>,
    /// Frozen camera trunk (the `camera` observation): not a trainable parameter, not visited.
    pub trunk: Option<Box<Trunk<T>>>,
}

/// Forward cache of [`MagailPolicy`].
#[derive(Clone, Debug)]
pub struct MagailCache<T: Real> {
    enc: EncCache<T>,
    local: Option<MemTrace<T>>,
    global: Option<MemTrace<T>>,
    concat: DMatrix<T>,
    aug: DMatrix<T>,
    head: MlpCache<T>,
    steps: usize,
    batch: usize,
    global_keep: Option<Vec<bool>>,
}

/// Zeroes the columns of `m` whose `keep` entry is false (the dropped global reads, or their
/// gradients and tangents).
fn drop_columns<T: Real>(m: &mut DMatrix<T>, keep: Option<&Vec<bool>>) {
    for (j, _) in keep.into_iter().flatten().enumerate().filter(|(_, k)| !**k) {
        m.column_mut(j).fill(T::c(0.0));
    }
}

impl<T: Real> MagailCache<T> {
    /// Augmented states s̀ (aug_dim × N): what the critic sees.
    pub fn augmented(&self) -> &DMatrix<T> {
        &self.aug
    }
    /// Local memory reads m^L_t (l × N), for the reward augmentation; None without M^L.
    pub fn local_reads(&self) -> Option<DMatrix<T>> {
        self.local.as_ref().map(|t| join_steps(&t.outputs))
    }
}

impl<T: Real> MagailPolicy<T> {
    /// Seeded construction from a config (global memory starts as seeded small noise until
    /// [`MagailPolicy::rebuild_global`] is called).
    pub fn new(cfg: &ModelConfig) -> Self {
        let mut rng = Rng::new(cfg.seed);
        let l = cfg.embed_dim;
        let enc = Encoder::new(cfg, l, &mut rng.fork());
        let local = cfg
            .use_local
            .then(|| LocalMemory::new(l, cfg.local_slots, &mut rng.fork()));
        let global = cfg
            .use_global
            .then(|| MemoryModule::new(l, &mut rng.fork()));
        let global_mem = if cfg.use_global {
            crate::params::randn(l, cfg.global_slots, 0.1, &mut rng.fork())
        } else {
            DMatrix::zeros(l, 0)
        };
        let fc = Linear::new(cfg.concat_dim(), cfg.aug_dim, 1.0, &mut rng.fork());
        let head = Mlp::new(
            &head_sizes(cfg.aug_dim + cfg.code_dim, &cfg.head_hidden, cfg.act_dim),
            cfg.act,
            Act::Identity,
            0.1,
            &mut rng.fork(),
        );
        let log_std = Param::new(DMatrix::from_element(
            cfg.act_dim,
            1,
            T::c(cfg.init_log_std),
        ));
        MagailPolicy {
            cfg: cfg.clone(),
            norm: Normalizer::identity(cfg.obs_dim()),
            enc,
            local,
            global,
            global_mem,
            fc,
            head,
            log_std,
            trunk: cfg
                .trunk
                .as_ref()
                .map(|t| Box::new(Trunk::new(t, cfg.seed))),
        }
    }

    /// Embeddings s = enc(normalised o) for a batch of observations (l × N).
    pub fn embed(&self, obs: &DMatrix<T>) -> DMatrix<T> {
        self.enc.forward(&normalised(&self.norm, obs)).0
    }

    /// Rebuild M^G from expert frames (obs_dim × k_G, laid out demo-major: `n_demos` demos of
    /// k_G / n_demos frames each, in time order). See [`build_global`].
    pub fn rebuild_global(&mut self, expert_obs: &DMatrix<T>, n_demos: usize) {
        if let Some(g) = &self.global {
            let e = self.embed(expert_obs);
            self.global_mem = build_global(g, &e, n_demos);
        }
    }
}

impl<T: Real> Module<T> for MagailPolicy<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        visit_child(&self.enc, "enc", f);
        if let Some(l) = &self.local {
            visit_child(l, "local", f);
        }
        if let Some(g) = &self.global {
            visit_child(g, "global", f);
        }
        visit_child(&self.fc, "fc", f);
        visit_child(&self.head, "head", f);
        f("log_std", &self.log_std);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        visit_child_mut(&mut self.enc, "enc", f);
        if let Some(l) = &mut self.local {
            visit_child_mut(l, "local", f);
        }
        if let Some(g) = &mut self.global {
            visit_child_mut(g, "global", f);
        }
        visit_child_mut(&mut self.fc, "fc", f);
        visit_child_mut(&mut self.head, "head", f);
        f("log_std", &mut self.log_std);
    }
}

impl<T: Real> GaussianPolicy<T> for MagailPolicy<T> {
    type Cache = MagailCache<T>;
    fn act_dim(&self) -> usize {
        self.cfg.act_dim
    }
    fn log_std(&self) -> &DMatrix<T> {
        &self.log_std.value
    }
    fn forward(&self, batch: &SeqBatch<T>) -> (DMatrix<T>, MagailCache<T>) {
        let (steps, bsz) = (batch.steps, batch.batch);
        let l = self.cfg.embed_dim;
        let w = self.cfg.bptt_window;
        let (s, enc) = self.enc.forward(&normalised(&self.norm, &batch.obs));
        let s_steps = split_steps(&s, steps, bsz);
        let local = self.local.as_ref().map(|lm| {
            lm.module.forward_seq(
                &s_steps,
                &Ctrl::zeros(l, bsz),
                MemMode::Write(vec![lm.init.value.clone(); bsz]),
                w,
            )
        });
        let global = self.global.as_ref().map(|g| {
            let mode = match self.cfg.global_read {
                GlobalRead::Recurrent => MemMode::Shared(&self.global_mem),
                GlobalRead::Stateless => MemMode::SharedStateless(&self.global_mem),
            };
            g.forward_seq(&s_steps, &Ctrl::zeros(l, bsz), mode, w)
        });
        let ml = local.as_ref().map(|t| join_steps(&t.outputs));
        let mut mg = global.as_ref().map(|t| join_steps(&t.outputs));
        if let Some(m) = mg.as_mut() {
            drop_columns(m, batch.global_keep.as_ref());
        }
        let mut parts = vec![&s];
        parts.extend(ml.as_ref());
        parts.extend(mg.as_ref());
        let concat = vstack(&parts);
        let mut aug = self.fc.forward(&concat);
        Act::Tanh.apply(&mut aug);
        let head_in = with_code(aug.clone(), batch, self.cfg.code_dim);
        let head = self.head.forward(&head_in);
        let means = head.out().clone();
        (
            means,
            MagailCache {
                enc,
                local,
                global,
                concat,
                aug,
                head,
                steps,
                batch: bsz,
                global_keep: batch.global_keep.clone(),
            },
        )
    }
    fn backward(&mut self, c: &MagailCache<T>, dmeans: &DMatrix<T>) {
        self.backward_inner(c, dmeans, false);
    }
    /// Exact forward-mode J v (truncated at the BPTT windows like the backward pass).
    /// The camera encoder has no tangent pass: it falls back to the central difference.
    fn jvp(&self, batch: &SeqBatch<T>, c: &MagailCache<T>, v: &[T]) -> DMatrix<T> {
        let (Encoder::Mlp(enc), EncCache::Mlp(ec)) = (&self.enc, &c.enc) else {
            return crate::policy::central_difference_jvp(self, batch, v);
        };
        let mut tg = Tangents::new(v);
        let te = tg.take_module(enc);
        let ds = enc.jvp(ec, None, &te);
        let ds_steps = split_steps(&ds, c.steps, c.batch);
        let mut parts = vec![ds];
        if let (Some(lm), Some(tr)) = (&self.local, &c.local) {
            let tm = tg.take_module(&lm.module);
            let ti = tg.take(lm.init.value.nrows(), lm.init.value.ncols());
            parts.push(join_steps(&lm.module.jvp_seq(
                tr,
                None,
                &ds_steps,
                &tm,
                Some(&ti),
            )));
        }
        if let (Some(g), Some(tr)) = (&self.global, &c.global) {
            let tm = tg.take_module(g);
            let mut dmg = join_steps(&g.jvp_seq(tr, Some(&self.global_mem), &ds_steps, &tm, None));
            drop_columns(&mut dmg, c.global_keep.as_ref());
            parts.push(dmg);
        }
        let dcat = vstack(&parts.iter().collect::<Vec<_>>());
        let tf = tg.take_module(&self.fc);
        let mut daug = self.fc.jvp(&c.concat, Some(&dcat), &tf[0], &tf[1]);
        Act::Tanh.backward_inplace(&c.aug, &mut daug);
        let din = if self.cfg.code_dim > 0 {
            vstack(&[&daug, &DMatrix::zeros(self.cfg.code_dim, daug.ncols())])
        } else {
            daug
        };
        let th = tg.take_module(&self.head);
        self.head.jvp(&c.head, Some(&din), &th)
    }
}

impl<T: Real> MagailPolicy<T> {
    /// Backward that also returns dL/dM^G (the gradient w.r.t. the global memory content), for
    /// training the global write controller through the build ([`crate::memory::build_backward`]).
    pub fn backward_with_global_grad(
        &mut self,
        c: &MagailCache<T>,
        dmeans: &DMatrix<T>,
    ) -> Option<DMatrix<T>> {
        self.backward_inner(c, dmeans, true)
    }

    fn backward_inner(
        &mut self,
        c: &MagailCache<T>,
        dmeans: &DMatrix<T>,
        want_dg: bool,
    ) -> Option<DMatrix<T>> {
        let l = self.cfg.embed_dim;
        let dhead = self.head.backward(&c.head, dmeans);
        let mut daug = rows(&dhead, 0, self.cfg.aug_dim);
        Act::Tanh.backward_inplace(&c.aug, &mut daug);
        let dcat = self.fc.backward(&c.concat, &daug);
        let mut ds = rows(&dcat, 0, l);
        let mut off = l;
        if let (Some(lm), Some(tr)) = (self.local.as_mut(), c.local.as_ref()) {
            let dms = split_steps(&rows(&dcat, off, l), c.steps, c.batch);
            let g = lm.module.backward_seq(tr, None, &dms, None, None);
            ds += join_steps(&g.dxs);
            for d in &g.dmem0 {
                lm.init.grad += d;
            }
            off += l;
        }
        let mut dg = None;
        if let (Some(gm), Some(tr)) = (self.global.as_mut(), c.global.as_ref()) {
            let mut dmg = rows(&dcat, off, l);
            drop_columns(&mut dmg, c.global_keep.as_ref());
            let dms = split_steps(&dmg, c.steps, c.batch);
            let mut d =
                want_dg.then(|| DMatrix::zeros(self.global_mem.nrows(), self.global_mem.ncols()));
            let g = gm.backward_seq(tr, Some(&self.global_mem), &dms, None, d.as_mut());
            ds += join_steps(&g.dxs);
            dg = d;
        }
        self.enc.backward(&c.enc, &ds);
        dg
    }

    /// Rebuilds M^G from `expert_obs` tracing its last `window` steps; returns the trace and
    /// the encoder cache of the expert frames (None without a global memory).
    fn rebuild_global_traced(
        &mut self,
        build: GlobalBuild<'_, T>,
    ) -> (
        Option<TracedBuild<T>>,
        Option<crate::memory::BuildPrefix<T>>,
    ) {
        let Some(g) = self.global.as_ref() else {
            return (None, None);
        };
        let (mem, tr, ec, prefix) = match build {
            GlobalBuild::Full {
                expert_obs,
                n_demos,
                window,
                keep_prefix,
            } => {
                let (e, ec) = self.enc.forward(&normalised(&self.norm, expert_obs));
                let (mem, tr, prefix) = if keep_prefix {
                    crate::memory::build_global_traced_with_prefix(g, &e, n_demos, window)
                } else {
                    let (mem, tr) = crate::memory::build_global_traced(g, &e, n_demos, window);
                    (mem, tr, None)
                };
                (mem, tr, ec, prefix)
            }
            GlobalBuild::FromPrefix { prefix, window_obs } => {
                let (e, ec) = self.enc.forward(&normalised(&self.norm, window_obs));
                let (mem, tr) = crate::memory::build_from_prefix_traced(g, prefix, &e);
                (mem, tr, ec, None)
            }
        };
        self.global_mem = mem;
        (Some((tr, ec)), prefix)
    }

    /// BC step that also trains the global controllers through the build: rebuilds M^G from
    /// `expert_obs` (see [`MagailPolicy::rebuild_global`]) tracing its last `window` lockstep
    /// steps, then returns the mean NLL of `actions` and the flat gradient, including the path
    /// NLL → m^G → M^G → last writes of the build → global read/write controllers.
    pub fn bc_nll_with_build(
        &mut self,
        batch: &SeqBatch<T>,
        actions: &DMatrix<T>,
        expert_obs: &DMatrix<T>,
        n_demos: usize,
        window: usize,
    ) -> (T, Vec<T>) {
        let build = GlobalBuild::Full {
            expert_obs,
            n_demos,
            window,
            keep_prefix: false,
        };
        let (nll, grad, _) = self.bc_nll_through_one_build(batch, actions, build);
        (nll, grad)
    }

    fn bc_nll_through_one_build(
        &mut self,
        batch: &SeqBatch<T>,
        actions: &DMatrix<T>,
        build: GlobalBuild<'_, T>,
    ) -> (T, Vec<T>, Option<crate::memory::BuildPrefix<T>>) {
        use crate::params::ModuleExt;
        let (trace, prefix) = self.rebuild_global_traced(build);
        let nf = T::c(batch.len().max(1) as f64);
        let (lp, dg) = self.nll_grad_and_global_grad(batch, actions, nf);
        if let (Some(g), Some((tr, ec)), Some(dg)) =
            (self.global.as_mut(), trace.as_ref(), dg.as_ref())
        {
            // through the last writes into both controllers, then into the encoder via the
            // embeddings the build consumed
            let de = crate::memory::build_backward(g, tr, dg);
            self.enc.backward(ec, &de);
        }

        (-lp / nf, self.flat_grad(), prefix)
    }

    /// Zeroes the gradients, then accumulates ∂(Σ NLL / `frames`)/∂θ over `batch` (M^G held
    /// fixed) and returns Σ log π and dL/dM^G: the per-sequence half of the BC-through-build
    /// losses.
    fn nll_grad_and_global_grad(
        &mut self,
        batch: &SeqBatch<T>,
        actions: &DMatrix<T>,
        frames: T,
    ) -> (T, Option<DMatrix<T>>) {
        use crate::params::ModuleExt;
        self.zero_grad();
        let (means, cache) = self.forward(batch);
        let w = vec![-T::c(1.0) / frames; batch.len()];
        let lp = crate::gaussian::log_prob(&means, &self.log_std.value, actions);
        let (dmean, dls) =
            crate::gaussian::log_prob_backward(&means, &self.log_std.value, actions, &w);
        let dg = self.backward_with_global_grad(&cache, &dmean);
        self.log_std.grad += dls;
        (lp.iter().fold(T::c(0.0), |s, v| s + *v), dg)
    }

    /// [`MagailPolicy::bc_nll_with_build`] over a minibatch given as `shards`, evaluated in
    /// parallel: the build runs once (it is one recurrent pass shared by every sequence), each
    /// shard returns its gradient and its dL/dM^G, and the summed dL/dM^G is carried back
    /// through the build once. Shards are summed in order (the result depends on the
    /// sharding, never on the thread count); one shard is exactly `bc_nll_with_build`.
    pub fn bc_nll_with_build_sharded(
        &mut self,
        shards: &[(SeqBatch<T>, DMatrix<T>)],
        expert_obs: &DMatrix<T>,
        n_demos: usize,
        window: usize,
    ) -> (T, Vec<T>) {
        let build = GlobalBuild::Full {
            expert_obs,
            n_demos,
            window,
            keep_prefix: false,
        };
        let (nll, grad, _) = self.bc_nll_through_build(shards, build);
        (nll, grad)
    }

    /// [`MagailPolicy::bc_nll_with_build_sharded`] with M^G from `build`: a full build (which
    /// can also hand back its untraced prefix, returned here) or the traced tail of an earlier
    /// build's prefix continued by the current controllers, whose gradient reaches the
    /// controllers and the encoder through that tail only, as a full build's does.
    pub fn bc_nll_through_build(
        &mut self,
        shards: &[(SeqBatch<T>, DMatrix<T>)],
        build: GlobalBuild<'_, T>,
    ) -> (T, Vec<T>, Option<crate::memory::BuildPrefix<T>>) {
        use crate::params::ModuleExt;
        if let [(batch, actions)] = shards {
            return self.bc_nll_through_one_build(batch, actions, build);
        }
        let (trace, prefix) = self.rebuild_global_traced(build);
        let frames = shards.iter().map(|(b, _)| b.len()).sum::<usize>();
        let nf = T::c(frames.max(1) as f64);
        let parts = crate::policy::par_shards(self, shards, |q, (batch, actions)| {
            let (lp, dg) = q.nll_grad_and_global_grad(batch, actions, nf);
            (lp, q.flat_grad(), dg)
        });
        let mut dg_total: Option<DMatrix<T>> = None;
        let mut sums = Vec::with_capacity(parts.len());
        for (lp, g, dg) in parts {
            if let Some(dg) = dg {
                match &mut dg_total {
                    Some(t) => *t += dg,
                    None => dg_total = Some(dg),
                }
            }
            sums.push((lp, g));
        }
        let (nll, mut grad) = crate::policy::sum_shard_grads(sums, self.num_params(), nf);
        if let (Some((tr, ec)), Some(dg)) = (trace.as_ref(), dg_total.as_ref()) {
            self.zero_grad();
            if let Some(g) = self.global.as_mut() {
                let de = crate::memory::build_backward(g, tr, dg);
                self.enc.backward(ec, &de);
            }
            for (o, x) in grad.iter_mut().zip(self.flat_grad()) {
                *o += x;
            }
        }
        (nll, grad, prefix)
    }
}

/// A differentiated build's trace and the encoder cache of the embeddings it consumed.
type TracedBuild<T> = (crate::memory::BuildTrace<T>, EncCache<T>);

/// Where a BC step's global memory comes from ([`MagailPolicy::bc_nll_through_build`]).
#[derive(Clone, Copy, Debug)]
pub enum GlobalBuild<'a, T: Real> {
    /// A whole build from `expert_obs` (`n_demos` demos side by side), its last `window`
    /// lockstep steps traced; with `keep_prefix` its untraced head is handed back for reuse.
    Full {
        expert_obs: &'a DMatrix<T>,
        n_demos: usize,
        window: usize,
        keep_prefix: bool,
    },
    /// The traced tail continued from `prefix` over `window_obs`, the observations of the
    /// frames the tail writes (demo `b`'s step `prefix.first() + t` in column `b · w + t`).
    FromPrefix {
        prefix: &'a crate::memory::BuildPrefix<T>,
        window_obs: &'a DMatrix<T>,
    },
}

/// GAIL-GRU policy: s = enc(o), h_t = GRU(s_t, h_{t−1}), μ = head([h; c]).
#[derive(Clone, Debug)]
pub struct GruPolicy<T: Real> {
    /// Configuration.
    pub cfg: ModelConfig,
    /// Input normaliser.
    pub norm: Normalizer<T>,
    /// Encoder.
    pub enc: Encoder<T>,
    /// Recurrent cell.
    pub gru: Gru<T>,
    /// Mean head.
    pub head: Mlp<T>,
    /// log σ, last in visit order.
    pub log_std: Param<T>,
    /// Frozen camera trunk (the `camera` observation): not a trainable parameter, not visited.
    pub trunk: Option<Box<Trunk<T>>>,
}

/// Forward cache of [`GruPolicy`].
#[derive(Clone, Debug)]
pub struct GruPolicyCache<T: Real> {
    enc: EncCache<T>,
    steps: Vec<GruCache<T>>,
    head: MlpCache<T>,
    batch: usize,
}

impl<T: Real> GruPolicy<T> {
    /// Seeded construction.
    pub fn new(cfg: &ModelConfig) -> Self {
        let mut rng = Rng::new(cfg.seed);
        let enc = Encoder::new(cfg, cfg.embed_dim, &mut rng.fork());
        let gru = Gru::new(cfg.embed_dim, cfg.gru_hidden, &mut rng.fork());
        let head = Mlp::new(
            &head_sizes(cfg.gru_hidden + cfg.code_dim, &cfg.head_hidden, cfg.act_dim),
            cfg.act,
            Act::Identity,
            0.1,
            &mut rng.fork(),
        );
        let log_std = Param::new(DMatrix::from_element(
            cfg.act_dim,
            1,
            T::c(cfg.init_log_std),
        ));
        GruPolicy {
            cfg: cfg.clone(),
            norm: Normalizer::identity(cfg.obs_dim()),
            enc,
            gru,
            head,
            log_std,
            trunk: cfg
                .trunk
                .as_ref()
                .map(|t| Box::new(Trunk::new(t, cfg.seed))),
        }
    }
}

impl<T: Real> Module<T> for GruPolicy<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        visit_child(&self.enc, "enc", f);
        visit_child(&self.gru, "gru", f);
        visit_child(&self.head, "head", f);
        f("log_std", &self.log_std);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        visit_child_mut(&mut self.enc, "enc", f);
        visit_child_mut(&mut self.gru, "gru", f);
        visit_child_mut(&mut self.head, "head", f);
        f("log_std", &mut self.log_std);
    }
}

impl<T: Real> GaussianPolicy<T> for GruPolicy<T> {
    type Cache = GruPolicyCache<T>;
    fn act_dim(&self) -> usize {
        self.cfg.act_dim
    }
    fn log_std(&self) -> &DMatrix<T> {
        &self.log_std.value
    }
    fn forward(&self, batch: &SeqBatch<T>) -> (DMatrix<T>, GruPolicyCache<T>) {
        let (s, enc) = self.enc.forward(&normalised(&self.norm, &batch.obs));
        let mut h = DMatrix::zeros(self.cfg.gru_hidden, batch.batch);
        let mut hs = Vec::with_capacity(batch.steps);
        let mut steps = Vec::with_capacity(batch.steps);
        // Input projections of all steps in one gemm; only W_h h is sequential.
        let ax_all = self.gru.input_proj(&s);
        let xs = split_steps(&s, batch.steps, batch.batch);
        for (t, x) in xs.iter().enumerate() {
            let ax = ax_all.columns(t * batch.batch, batch.batch).into_owned();
            let (hn, c) = self.gru.step_pre(ax, x, &h);
            h = hn;
            hs.push(h.clone());
            steps.push(c);
        }
        let head = self
            .head
            .forward(&with_code(join_steps(&hs), batch, self.cfg.code_dim));
        (
            head.out().clone(),
            GruPolicyCache {
                enc,
                steps,
                head,
                batch: batch.batch,
            },
        )
    }
    fn backward(&mut self, c: &GruPolicyCache<T>, dmeans: &DMatrix<T>) {
        let hd = self.cfg.gru_hidden;
        let w = self.cfg.bptt_window.max(1);
        let dhead = self.head.backward(&c.head, dmeans);
        let dhs = split_steps(&rows(&dhead, 0, hd), c.steps.len(), c.batch);
        let mut dh = DMatrix::zeros(hd, c.batch);
        let n = c.steps.len();
        let mut daxs = vec![DMatrix::zeros(0, 0); n];
        let mut dahs = vec![DMatrix::zeros(0, 0); n];
        for t in (0..n).rev() {
            if t + 1 < n && (t + 1) % w == 0 {
                dh.fill(T::c(0.0));
            }
            dh += &dhs[t];
            let (dax, dah, dhp) = self.gru.step_backward_gates(&c.steps[t], &dh);
            dh = dhp;
            daxs[t] = dax;
            dahs[t] = dah;
        }
        // Weight and input gradients batched over the sequence.
        let caches: Vec<&GruCache<T>> = c.steps.iter().collect();
        self.gru.accumulate_grads(
            &caches,
            &daxs.iter().collect::<Vec<_>>(),
            &dahs.iter().collect::<Vec<_>>(),
        );
        let dxs_all = self
            .gru
            .input_grad(&crate::lstm::hcat(&daxs.iter().collect::<Vec<_>>()));
        self.enc.backward(&c.enc, &dxs_all);
    }
    /// Exact forward-mode J v (truncated at the BPTT windows like the backward pass).
    fn jvp(&self, batch: &SeqBatch<T>, c: &GruPolicyCache<T>, v: &[T]) -> DMatrix<T> {
        let (Encoder::Mlp(enc), EncCache::Mlp(ec)) = (&self.enc, &c.enc) else {
            return crate::policy::central_difference_jvp(self, batch, v);
        };
        let mut tg = Tangents::new(v);
        let te = tg.take_module(enc);
        let ds = enc.jvp(ec, None, &te);
        let tgru = tg.take_module(&self.gru);
        let w = self.cfg.bptt_window.max(1);
        let mut dh = DMatrix::zeros(self.cfg.gru_hidden, c.batch);
        let mut dhs = Vec::with_capacity(c.steps.len());
        for (t, (st, dx)) in c
            .steps
            .iter()
            .zip(split_steps(&ds, c.steps.len(), c.batch))
            .enumerate()
        {
            if t > 0 && t % w == 0 {
                dh.fill(T::c(0.0));
            }
            dh = self.gru.step_jvp(st, Some(&dx), &dh, &tgru);
            dhs.push(dh.clone());
        }
        let dh_all = join_steps(&dhs);
        let din = if self.cfg.code_dim > 0 {
            vstack(&[&dh_all, &DMatrix::zeros(self.cfg.code_dim, dh_all.ncols())])
        } else {
            dh_all
        };
        let th = tg.take_module(&self.head);
        self.head.jvp(&c.head, Some(&din), &th)
    }
}

/// BC / GAIL-MLP policy: μ = MLP([normalised o; c]).
#[derive(Clone, Debug)]
pub struct MlpPolicy<T: Real> {
    /// Configuration.
    pub cfg: ModelConfig,
    /// Input normaliser.
    pub norm: Normalizer<T>,
    /// Mean network.
    pub mean: Mlp<T>,
    /// log σ, last in visit order.
    pub log_std: Param<T>,
    /// Frozen camera trunk (the `camera` observation): not a trainable parameter, not visited.
    pub trunk: Option<Box<Trunk<T>>>,
}

impl<T: Real> MlpPolicy<T> {
    /// Seeded construction; hidden widths are enc_hidden followed by head_hidden.
    pub fn new(cfg: &ModelConfig) -> Self {
        let mut rng = Rng::new(cfg.seed);
        let mut hidden = cfg.enc_hidden.clone();
        hidden.extend(&cfg.head_hidden);
        let mean = Mlp::new(
            &head_sizes(cfg.obs_dim() + cfg.code_dim, &hidden, cfg.act_dim),
            cfg.act,
            Act::Identity,
            0.1,
            &mut rng,
        );
        let log_std = Param::new(DMatrix::from_element(
            cfg.act_dim,
            1,
            T::c(cfg.init_log_std),
        ));
        MlpPolicy {
            cfg: cfg.clone(),
            norm: Normalizer::identity(cfg.obs_dim()),
            mean,
            log_std,
            trunk: cfg
                .trunk
                .as_ref()
                .map(|t| Box::new(Trunk::new(t, cfg.seed))),
        }
    }
    /// The network input: the normalised observation, with the code rows appended.
    pub fn input(&self, batch: &SeqBatch<T>) -> DMatrix<T> {
        with_code(normalised(&self.norm, &batch.obs), batch, self.cfg.code_dim)
    }
}

impl<T: Real> Module<T> for MlpPolicy<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        visit_child(&self.mean, "mean", f);
        f("log_std", &self.log_std);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        visit_child_mut(&mut self.mean, "mean", f);
        f("log_std", &mut self.log_std);
    }
}

impl<T: Real> GaussianPolicy<T> for MlpPolicy<T> {
    type Cache = MlpCache<T>;
    fn act_dim(&self) -> usize {
        self.cfg.act_dim
    }
    fn log_std(&self) -> &DMatrix<T> {
        &self.log_std.value
    }
    fn forward(&self, batch: &SeqBatch<T>) -> (DMatrix<T>, MlpCache<T>) {
        let c = self.mean.forward(&self.input(batch));
        (c.out().clone(), c)
    }
    fn backward(&mut self, cache: &MlpCache<T>, dmeans: &DMatrix<T>) {
        self.mean.backward(cache, dmeans);
    }
    /// Exact forward-mode tangent through the MLP.
    fn jvp(&self, _batch: &SeqBatch<T>, cache: &MlpCache<T>, v: &[T]) -> DMatrix<T> {
        let mut off = 0;
        let mut tangents = Vec::new();
        self.mean.visit(&mut |_, p| {
            let (r, c) = p.value.shape();
            tangents.push(DMatrix::from_column_slice(r, c, &v[off..off + r * c]));
            off += r * c;
        });
        self.mean.jvp(cache, None, &tangents)
    }
}

/// Any of the three policies, built from a config (what the learner and actors hold).
#[derive(Clone, Debug)]
#[allow(clippy::large_enum_variant)] // one policy per process; boxing buys nothing
pub enum Policy<T: Real> {
    /// MA-GAIL (and its ablations, InfoGAIL with a code).
    Magail(MagailPolicy<T>),
    /// GAIL-GRU.
    Gru(GruPolicy<T>),
    /// BC / MLP.
    Mlp(MlpPolicy<T>),
}

/// Forward cache of [`Policy`].
#[derive(Clone, Debug)]
pub enum PolicyCache<T: Real> {
    /// MA-GAIL.
    Magail(Box<MagailCache<T>>),
    /// GRU.
    Gru(Box<GruPolicyCache<T>>),
    /// MLP.
    Mlp(Box<MlpCache<T>>),
}

impl<T: Real> PolicyCache<T> {
    /// Augmented states s̀ for the critic (MA-GAIL); None for the other policies.
    pub fn augmented(&self) -> Option<&DMatrix<T>> {
        match self {
            PolicyCache::Magail(c) => Some(c.augmented()),
            _ => None,
        }
    }
    /// Local memory reads m^L (reward augmentation).
    pub fn local_reads(&self) -> Option<DMatrix<T>> {
        match self {
            PolicyCache::Magail(c) => c.local_reads(),
            _ => None,
        }
    }
}

impl<T: Real> Policy<T> {
    /// Build the policy the config names, seeded by `cfg.seed`.
    pub fn new(cfg: &ModelConfig) -> Self {
        match cfg.kind {
            PolicyKind::Magail => Policy::Magail(MagailPolicy::new(cfg)),
            PolicyKind::Gru => Policy::Gru(GruPolicy::new(cfg)),
            PolicyKind::Mlp => Policy::Mlp(MlpPolicy::new(cfg)),
        }
    }
    /// The config.
    pub fn config(&self) -> &ModelConfig {
        match self {
            Policy::Magail(p) => &p.cfg,
            Policy::Gru(p) => &p.cfg,
            Policy::Mlp(p) => &p.cfg,
        }
    }
    /// The input normaliser.
    pub fn normalizer(&self) -> &Normalizer<T> {
        match self {
            Policy::Magail(p) => &p.norm,
            Policy::Gru(p) => &p.norm,
            Policy::Mlp(p) => &p.norm,
        }
    }
    /// Replace the input normaliser (fit it on expert demos).
    pub fn set_normalizer(&mut self, n: Normalizer<T>) {
        match self {
            Policy::Magail(p) => p.norm = n,
            Policy::Gru(p) => p.norm = n,
            Policy::Mlp(p) => p.norm = n,
        }
    }
    /// Global memory content, if this policy has one.
    pub fn global_memory(&self) -> Option<&DMatrix<T>> {
        match self {
            Policy::Magail(p) if p.global.is_some() => Some(&p.global_mem),
            _ => None,
        }
    }
    /// Mutable global memory content.
    pub fn global_memory_mut(&mut self) -> Option<&mut DMatrix<T>> {
        match self {
            Policy::Magail(p) if p.global.is_some() => Some(&mut p.global_mem),
            _ => None,
        }
    }
    /// The frozen camera trunk, if the config has one.
    pub fn trunk(&self) -> Option<&Trunk<T>> {
        match self {
            Policy::Magail(p) => p.trunk.as_deref(),
            Policy::Gru(p) => p.trunk.as_deref(),
            Policy::Mlp(p) => p.trunk.as_deref(),
        }
    }
    /// Replace the camera trunk (the pre-trained one); ignored when the config has none.
    pub fn set_trunk(&mut self, t: Trunk<T>) {
        let slot = match self {
            Policy::Magail(p) => &mut p.trunk,
            Policy::Gru(p) => &mut p.trunk,
            Policy::Mlp(p) => &mut p.trunk,
        };
        if slot.is_some() {
            *slot = Some(Box::new(t));
        }
    }
    /// Rebuild M^G from expert frames (no-op without a global memory).
    pub fn rebuild_global(&mut self, expert_obs: &DMatrix<T>, n_demos: usize) {
        if let Policy::Magail(p) = self {
            p.rebuild_global(expert_obs, n_demos);
        }
    }
}

impl<T: Real> Module<T> for Policy<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        match self {
            Policy::Magail(p) => p.visit(f),
            Policy::Gru(p) => p.visit(f),
            Policy::Mlp(p) => p.visit(f),
        }
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        match self {
            Policy::Magail(p) => p.visit_mut(f),
            Policy::Gru(p) => p.visit_mut(f),
            Policy::Mlp(p) => p.visit_mut(f),
        }
    }
}

impl<T: Real> GaussianPolicy<T> for Policy<T> {
    type Cache = PolicyCache<T>;
    fn act_dim(&self) -> usize {
        self.config().act_dim
    }
    fn log_std(&self) -> &DMatrix<T> {
        match self {
            Policy::Magail(p) => p.log_std(),
            Policy::Gru(p) => p.log_std(),
            Policy::Mlp(p) => p.log_std(),
        }
    }
    fn forward(&self, batch: &SeqBatch<T>) -> (DMatrix<T>, PolicyCache<T>) {
        match self {
            Policy::Magail(p) => {
                let (m, c) = p.forward(batch);
                (m, PolicyCache::Magail(Box::new(c)))
            }
            Policy::Gru(p) => {
                let (m, c) = p.forward(batch);
                (m, PolicyCache::Gru(Box::new(c)))
            }
            Policy::Mlp(p) => {
                let (m, c) = p.forward(batch);
                (m, PolicyCache::Mlp(Box::new(c)))
            }
        }
    }
    fn backward(&mut self, cache: &PolicyCache<T>, dmeans: &DMatrix<T>) {
        match (self, cache) {
            (Policy::Magail(p), PolicyCache::Magail(c)) => p.backward(c, dmeans),
            (Policy::Gru(p), PolicyCache::Gru(c)) => p.backward(c, dmeans),
            (Policy::Mlp(p), PolicyCache::Mlp(c)) => p.backward(c, dmeans),
            _ => debug_assert!(false, "policy cache does not match the policy"),
        }
    }
    fn jvp(&self, batch: &SeqBatch<T>, cache: &PolicyCache<T>, v: &[T]) -> DMatrix<T> {
        match (self, cache) {
            (Policy::Mlp(p), PolicyCache::Mlp(c)) => p.jvp(batch, c, v),
            (Policy::Gru(p), PolicyCache::Gru(c)) => p.jvp(batch, c, v),
            (Policy::Magail(p), PolicyCache::Magail(c)) => p.jvp(batch, c, v),
            _ => crate::policy::central_difference_jvp(self, batch, v),
        }
    }
}

/// An MLP with one scalar-or-vector output used by the critic, value net and posterior.
fn mlp_net<T: Real>(inp: usize, hidden: &[usize], out: usize, act: Act, rng: &mut Rng) -> Mlp<T> {
    Mlp::new(&head_sizes(inp, hidden, out), act, Act::Identity, 1.0, rng)
}

/// WGAN critic D(s̀, a): MLP on [s̀; a] → unbounded score (expert high).
#[derive(Clone, Debug)]
pub struct Critic<T: Real> {
    /// Network on [s̀; a].
    pub net: Mlp<T>,
}

impl<T: Real> Critic<T> {
    /// Critic over inputs of width `state_dim + act_dim`.
    pub fn new(state_dim: usize, act_dim: usize, hidden: &[usize], act: Act, seed: u64) -> Self {
        Critic {
            net: mlp_net(state_dim + act_dim, hidden, 1, act, &mut Rng::new(seed)),
        }
    }
    /// Scores (1 × N) and cache.
    pub fn score(&self, s: &DMatrix<T>, a: &DMatrix<T>) -> (DMatrix<T>, MlpCache<T>) {
        let c = self.net.forward(&vstack(&[s, a]));
        (c.out().clone(), c)
    }
    /// WGAN critic loss `mean D(policy) − mean D(expert)`; clears and fills the gradients.
    pub fn wgan_loss_grad(
        &mut self,
        ps: &DMatrix<T>,
        pa: &DMatrix<T>,
        es: &DMatrix<T>,
        ea: &DMatrix<T>,
    ) -> T {
        use crate::params::ModuleExt;
        self.net.zero_grad();
        let (dp, cp) = self.score(ps, pa);
        let (de, ce) = self.score(es, ea);
        let (np, ne) = (
            T::c(dp.ncols().max(1) as f64),
            T::c(de.ncols().max(1) as f64),
        );
        self.net
            .backward(&cp, &DMatrix::from_element(1, dp.ncols(), T::c(1.0) / np));
        self.net
            .backward(&ce, &DMatrix::from_element(1, de.ncols(), -T::c(1.0) / ne));
        dp.sum() / np - de.sum() / ne
    }
}

impl<T: Real> Critic<T> {
    /// WGAN-GP option: accumulate ∂/∂w of `λ · mean (‖∇_[s̀;a] D‖ − 1)²` at the given points
    /// (usually random interpolates of expert and policy pairs) and return the penalty. Does
    /// not clear the gradients, so call it after [`Critic::wgan_loss_grad`].
    pub fn gradient_penalty_grad(&mut self, s: &DMatrix<T>, a: &DMatrix<T>, lambda: T) -> T {
        self.net.gradient_penalty_backward(&vstack(&[s, a]), lambda)
    }
}

impl<T: Real> Module<T> for Critic<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        visit_child(&self.net, "net", f);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        visit_child_mut(&mut self.net, "net", f);
    }
}

/// Value net V(x) for GAE, fitted by regression.
#[derive(Clone, Debug)]
pub struct ValueNet<T: Real> {
    /// Network.
    pub net: Mlp<T>,
}

impl<T: Real> ValueNet<T> {
    /// Value net over inputs of width `inp`.
    pub fn new(inp: usize, hidden: &[usize], act: Act, seed: u64) -> Self {
        ValueNet {
            net: mlp_net(inp, hidden, 1, act, &mut Rng::new(seed)),
        }
    }
    /// Predictions (length N).
    pub fn predict(&self, x: &DMatrix<T>) -> Vec<T> {
        self.net.forward(x).out().iter().copied().collect()
    }
    /// Mean squared error to `targets`; clears and fills the gradients.
    pub fn mse_grad(&mut self, x: &DMatrix<T>, targets: &[T]) -> T {
        use crate::params::ModuleExt;
        self.net.zero_grad();
        let c = self.net.forward(x);
        let n = T::c(targets.len().max(1) as f64);
        let d = DMatrix::from_fn(1, targets.len(), |_, j| {
            T::c(2.0) * (c.out()[(0, j)] - targets[j]) / n
        });
        let loss = (0..targets.len()).fold(T::c(0.0), |s, j| {
            let e = c.out()[(0, j)] - targets[j];
            s + e * e
        }) / n;
        self.net.backward(&c, &d);
        loss
    }
}

impl<T: Real> Module<T> for ValueNet<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        visit_child(&self.net, "net", f);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        visit_child_mut(&mut self.net, "net", f);
    }
}

/// InfoGAIL posterior Q(c | s, a): MLP on [s; a] → softmax over `n_codes` codes.
#[derive(Clone, Debug)]
pub struct Posterior<T: Real> {
    /// Network producing logits.
    pub net: Mlp<T>,
}

impl<T: Real> Posterior<T> {
    /// Posterior over inputs of width `state_dim + act_dim`.
    pub fn new(
        state_dim: usize,
        act_dim: usize,
        n_codes: usize,
        hidden: &[usize],
        act: Act,
        seed: u64,
    ) -> Self {
        Posterior {
            net: mlp_net(
                state_dim + act_dim,
                hidden,
                n_codes,
                act,
                &mut Rng::new(seed),
            ),
        }
    }
    /// log Q(· | s, a) for every code (n_codes × N).
    pub fn log_probs(&self, s: &DMatrix<T>, a: &DMatrix<T>) -> DMatrix<T> {
        let mut lg = self.net.forward(&vstack(&[s, a])).out().clone();
        log_softmax_cols(&mut lg);
        lg
    }
    /// Mean cross-entropy −mean log Q(c_n | s_n, a_n); clears and fills the gradients.
    pub fn nll_grad(&mut self, s: &DMatrix<T>, a: &DMatrix<T>, codes: &[usize]) -> T {
        use crate::params::ModuleExt;
        self.net.zero_grad();
        let c = self.net.forward(&vstack(&[s, a]));
        let mut lp = c.out().clone();
        log_softmax_cols(&mut lp);
        let n = T::c(codes.len().max(1) as f64);
        let mut d = lp.map(|v| v.exp() / n);
        let mut loss = T::c(0.0);
        for (j, &cj) in codes.iter().enumerate() {
            let cj = cj.min(lp.nrows().saturating_sub(1));
            d[(cj, j)] -= T::c(1.0) / n;
            loss -= lp[(cj, j)] / n;
        }
        self.net.backward(&c, &d);
        loss
    }
}

impl<T: Real> Module<T> for Posterior<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        visit_child(&self.net, "net", f);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        visit_child_mut(&mut self.net, "net", f);
    }
}

/// Column-wise log-softmax in place.
pub fn log_softmax_cols<T: Real>(m: &mut DMatrix<T>) {
    let r = m.nrows();
    if r == 0 {
        return;
    }
    for col in m.as_mut_slice().chunks_exact_mut(r) {
        let mx = col
            .iter()
            .copied()
            .fold(col[0], |a, b| if b > a { b } else { a });
        let lse = col.iter().fold(T::c(0.0), |s, v| s + (*v - mx).exp()).ln() + mx;
        col.iter_mut().for_each(|v| *v -= lse);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PolicyKind;
    use crate::layers::gradcheck::*;
    use crate::params::ModuleExt;
    use crate::policy::{bc_nll, fisher_vector_product, log_prob, weighted_log_prob_grad};

    fn micro(kind: PolicyKind) -> ModelConfig {
        ModelConfig {
            name: "micro".into(),
            kind,
            obs: ObsSpec::Features { dim: 6 },
            act_dim: 3,
            embed_dim: 4,
            enc_hidden: vec![5],
            local_slots: 5,
            global_slots: 7,
            global_demos: None,
            global_read: crate::config::GlobalRead::Recurrent,
            aug_dim: 4,
            head_hidden: vec![5],
            use_local: true,
            use_global: true,
            code_dim: 0,
            gru_hidden: 4,
            bptt_window: 5,
            init_log_std: -0.3,
            act: Act::Tanh,
            critic_hidden: vec![5],
            value_hidden: vec![5],
            posterior_hidden: vec![5],
            seed: 9,
            trunk: None,
        }
    }

    fn data(
        cfg: &ModelConfig,
        steps: usize,
        batch: usize,
        seed: u64,
    ) -> (SeqBatch<f64>, DMatrix<f64>, Vec<f64>) {
        let mut rng = Rng::new(seed);
        let n = steps * batch;
        let obs = DMatrix::from_fn(cfg.obs_dim(), n, |_, _| rng.normal());
        let mut b = SeqBatch::new(obs, steps, batch);
        if cfg.code_dim > 0 {
            b = b.with_code(DMatrix::from_fn(cfg.code_dim, batch, |i, j| {
                if i == j % cfg.code_dim { 1.0 } else { 0.0 }
            }));
        }
        let act = DMatrix::from_fn(cfg.act_dim, n, |_, _| rng.normal());
        let w = (0..n).map(|_| rng.normal()).collect();
        (b, act, w)
    }

    /// FD check of Σ w log π over every parameter (exact BPTT since W = steps).
    fn logp_gradcheck(p: &Policy<f64>, steps: usize, batch: usize) -> f64 {
        let (b, act, w) = data(p.config(), steps, batch, 77);
        logp_gradcheck_on(p, &b, &act, &w)
    }

    /// [`logp_gradcheck`] on a given batch, actions and weights.
    fn logp_gradcheck_on(p: &Policy<f64>, b: &SeqBatch<f64>, act: &DMatrix<f64>, w: &[f64]) -> f64 {
        let mut a = p.clone();
        let (_, g) = weighted_log_prob_grad(&mut a, b, act, w);
        let theta = p.flat_params();
        let mut probe = p.clone();
        let num = numeric(&theta, 1e-5, |t| {
            probe.set_flat_params(t).expect("len");
            log_prob(&probe, b, act)
                .iter()
                .zip(w)
                .map(|(l, wi)| l * wi)
                .sum()
        });
        rel_err(&g, &num)
    }

    fn nonzero_global(p: &mut Policy<f64>) {
        if let Some(gm) = p.global_memory_mut() {
            let mut rng = Rng::new(5);
            gm.iter_mut().for_each(|v| *v = rng.normal());
        }
    }

    #[test]
    fn magail_policy_log_likelihood_gradient_exact_bptt() {
        let cfg = micro(PolicyKind::Magail);
        let mut p = Policy::<f64>::new(&cfg);
        nonzero_global(&mut p);
        let mut rng = Rng::new(3);
        let x = DMatrix::from_fn(6, 50, |_, _| 2.0 + 3.0 * rng.normal());
        p.set_normalizer(Normalizer::fit(&x));
        let err = logp_gradcheck(&p, 5, 2);
        eprintln!("GRADCHECK MA-GAIL policy log-likelihood (exact BPTT, T=5, B=2): {err:e}");
        assert!(err < 1e-6, "MA-GAIL policy rel err {err:e}");
    }

    #[test]
    fn magail_variants_ablations_code_camera() {
        let mut variants = Vec::new();
        let mut c = micro(PolicyKind::Magail);
        c.use_local = false;
        variants.push(("no local", c));
        let mut c = micro(PolicyKind::Magail);
        c.use_global = false;
        variants.push(("no global", c));
        let mut c = micro(PolicyKind::Magail);
        c.code_dim = 2;
        variants.push(("infogail code", c));
        let mut c = micro(PolicyKind::Magail);
        c.global_read = GlobalRead::Stateless;
        variants.push(("stateless global read", c));
        let mut c = micro(PolicyKind::Magail);
        c.obs = ObsSpec::Camera {
            channels: 2,
            height: 8,
            width: 8,
        };
        variants.push(("camera", c));
        for (name, cfg) in variants {
            let mut p = Policy::<f64>::new(&cfg);
            nonzero_global(&mut p);
            let err = logp_gradcheck(&p, 4, 2);
            eprintln!("GRADCHECK MA-GAIL {name}: {err:e}");
            assert!(err < 1e-6, "{name}: rel err {err:e}");
        }
    }

    /// BC's global-read dropout: a frame whose read is dropped acts as if M^G were all zeros
    /// (a read of zero slots is zero), the others as without dropout; the gradient and the
    /// tangents of the dropped-read forward match finite differences.
    #[test]
    fn dropped_global_reads_enter_as_zeros_and_keep_exact_gradients() {
        let cfg = micro(PolicyKind::Magail);
        let mut p = Policy::<f64>::new(&cfg);
        nonzero_global(&mut p);
        let (steps, batch) = (4, 2);
        let (b, act, w) = data(&cfg, steps, batch, 31);
        let keep: Vec<bool> = (0..steps * batch).map(|j| j % 3 != 1).collect();
        let dropped = b.clone().with_global_keep(keep.clone());
        let (full, _) = p.forward(&b);
        let (part, cache) = p.forward(&dropped);
        let mut blank = p.clone();
        if let Some(g) = blank.global_memory_mut() {
            g.fill(0.0);
        }
        let (zero, _) = blank.forward(&b);
        for (j, k) in keep.iter().enumerate() {
            let want = if *k { full.column(j) } else { zero.column(j) };
            assert_eq!(part.column(j), want, "column {j} (kept: {k})");
        }
        assert_ne!(full, zero, "the read matters in this fixture");
        let err = logp_gradcheck_on(&p, &dropped, &act, &w);
        let mut rng = Rng::new(4);
        let v: Vec<f64> = (0..p.num_params()).map(|_| rng.normal()).collect();
        let exact = p.jvp(&dropped, &cache, &v);
        let cd = crate::policy::central_difference_jvp(&p, &dropped, &v);
        let e_jvp = rel_err(exact.as_slice(), cd.as_slice());
        eprintln!("GRADCHECK MA-GAIL with dropped global reads: grad {err:e} J v {e_jvp:e}");
        assert!(err < 1e-6 && e_jvp < 1e-6, "grad {err:e} jvp {e_jvp:e}");
    }

    #[test]
    fn gru_and_mlp_policy_gradients() {
        for kind in [PolicyKind::Gru, PolicyKind::Mlp] {
            let mut cfg = micro(kind);
            cfg.code_dim = 2;
            let p = Policy::<f64>::new(&cfg);
            let err = logp_gradcheck(&p, 5, 2);
            eprintln!("GRADCHECK {kind:?} policy: {err:e}");
            assert!(err < 1e-6, "{kind:?}: rel err {err:e}");
        }
    }

    #[test]
    fn bc_loss_is_mean_nll() {
        let cfg = micro(PolicyKind::Mlp);
        let mut p = Policy::<f64>::new(&cfg);
        let (b, act, _) = data(&cfg, 4, 3, 1);
        let (loss, g) = bc_nll(&mut p, &b, &act);
        let lp = log_prob(&p, &b, &act);
        assert!((loss + lp.iter().sum::<f64>() / 12.0).abs() < 1e-12);
        assert_eq!(g.len(), p.num_params());
    }

    /// Explicit Fisher from the full Jacobian (one backward pass per mean output).
    fn explicit_fisher_times(p: &Policy<f64>, b: &SeqBatch<f64>, v: &[f64]) -> Vec<f64> {
        let (means, cache) = p.forward(b);
        let (a, n) = means.shape();
        let np = p.num_params();
        let ls = p.log_std().clone();
        let mut out = vec![0.0; np];
        for col in 0..n {
            for i in 0..a {
                let mut q = p.clone();
                q.zero_grad();
                let mut e = DMatrix::zeros(a, n);
                e[(i, col)] = 1.0;
                q.backward(&cache, &e);
                let row = q.flat_grad();
                let jv: f64 = row.iter().zip(v).map(|(x, y)| x * y).sum();
                let s = (-2.0 * ls[(i, 0)]).exp() / n as f64;
                for (o, r) in out.iter_mut().zip(&row) {
                    *o += s * r * jv;
                }
            }
        }
        for i in 0..a {
            out[np - a + i] += 2.0 * v[np - a + i];
        }
        out
    }

    #[test]
    fn exact_tangents_match_central_differences() {
        let mut cases: Vec<ModelConfig> = [PolicyKind::Mlp, PolicyKind::Gru, PolicyKind::Magail]
            .into_iter()
            .map(micro)
            .collect();
        let mut c = micro(PolicyKind::Magail);
        c.global_read = GlobalRead::Stateless;
        cases.push(c);
        for mut cfg in cases {
            let kind = cfg.kind;
            cfg.code_dim = 2;
            let mut p = Policy::<f64>::new(&cfg);
            nonzero_global(&mut p);
            let (b, _, _) = data(&cfg, 5, 2, 6);
            let mut rng = Rng::new(9);
            let v: Vec<f64> = (0..p.num_params()).map(|_| rng.normal()).collect();
            let (_, cache) = p.forward(&b);
            let exact = p.jvp(&b, &cache, &v);
            let cd = crate::policy::central_difference_jvp(&p, &b, &v);
            let err = rel_err(exact.as_slice(), cd.as_slice());
            let read = cfg.global_read;
            eprintln!("TANGENT {kind:?} ({read:?}) J v exact vs central difference: {err:e}");
            assert!(err < 1e-6, "{kind:?} {read:?} jvp rel err {err:e}");
        }
    }

    #[test]
    fn fisher_vector_product_matches_explicit_fisher() {
        let mut cases: Vec<ModelConfig> = [PolicyKind::Mlp, PolicyKind::Gru, PolicyKind::Magail]
            .into_iter()
            .map(micro)
            .collect();
        // truncated BPTT (W = 2 < T = 4): J̃ v and J̃ᵀ u must be transposes of each other
        for kind in [PolicyKind::Gru, PolicyKind::Magail] {
            let mut c = micro(kind);
            c.bptt_window = 2;
            c.name = "micro-truncated".into();
            cases.push(c);
        }
        for cfg in cases {
            let kind = cfg.kind;
            let mut p = Policy::<f64>::new(&cfg);
            nonzero_global(&mut p);
            let (b, _, _) = data(&cfg, 4, 2, 5);
            let mut rng = Rng::new(8);
            let v: Vec<f64> = (0..p.num_params()).map(|_| rng.normal()).collect();
            let (_, cache) = p.forward(&b);
            let fv = fisher_vector_product(&mut p, &b, &cache, &v, 0.0);
            let ex = explicit_fisher_times(&p, &b, &v);
            let norm = ex.iter().map(|x| x * x).sum::<f64>().sqrt();
            let err = fv
                .iter()
                .zip(&ex)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                .sqrt()
                / norm;
            eprintln!(
                "FISHER {kind:?} {}: ‖Fv − F_explicit v‖/‖F_explicit v‖ = {err:e}",
                cfg.name
            );
            let tol = 1e-10;
            assert!(err < tol, "{kind:?}: FVP rel err {err:e}");
            // damping adds λv
            let fd = fisher_vector_product(&mut p, &b, &cache, &v, 0.1);
            assert!((fd[0] - fv[0] - 0.1 * v[0]).abs() < 1e-12);
        }
    }

    #[test]
    fn critic_value_posterior_gradients() {
        let mut rng = Rng::new(4);
        let (sd, ad, n) = (4, 3, 6);
        let r = |r: usize, c: usize, rng: &mut Rng| DMatrix::from_fn(r, c, |_, _| rng.normal());
        let (ps, pa, es, ea) = (
            r(sd, n, &mut rng),
            r(ad, n, &mut rng),
            r(sd, n + 2, &mut rng),
            r(ad, n + 2, &mut rng),
        );
        let critic = Critic::<f64>::new(sd, ad, &[5], Act::Relu, 1);
        let loss = |c: &Critic<f64>| c.score(&ps, &pa).0.mean() - c.score(&es, &ea).0.mean();
        let err = check_params(&critic, loss, |c| {
            let g0 = c.clone();
            c.wgan_loss_grad(&ps, &pa, &es, &ea);
            let _ = g0;
        });
        eprintln!("GRADCHECK critic WGAN loss: {err:e}");
        assert!(err < 1e-6, "critic {err:e}");
        let targets: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let v = ValueNet::<f64>::new(sd, &[5], Act::Tanh, 2);
        let err = check_params(
            &v,
            |m| {
                m.predict(&ps)
                    .iter()
                    .zip(&targets)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>()
                    / n as f64
            },
            |m| {
                m.mse_grad(&ps, &targets);
            },
        );
        eprintln!("GRADCHECK value net MSE: {err:e}");
        assert!(err < 1e-6, "value {err:e}");
        let codes: Vec<usize> = (0..n).map(|i| i % 3).collect();
        let q = Posterior::<f64>::new(sd, ad, 3, &[5], Act::Tanh, 3);
        let lp = q.log_probs(&ps, &pa);
        assert!((lp.column(0).map(|x| x.exp()).sum() - 1.0).abs() < 1e-12);
        let err = check_params(
            &q,
            |m| {
                let lp = m.log_probs(&ps, &pa);
                -codes
                    .iter()
                    .enumerate()
                    .map(|(j, &c)| lp[(c, j)])
                    .sum::<f64>()
                    / n as f64
            },
            |m| {
                m.nll_grad(&ps, &pa, &codes);
            },
        );
        eprintln!("GRADCHECK posterior cross-entropy: {err:e}");
        assert!(err < 1e-6, "posterior {err:e}");
    }

    #[test]
    fn same_seed_same_weights_and_log_std_last() {
        for kind in [PolicyKind::Magail, PolicyKind::Gru, PolicyKind::Mlp] {
            let cfg = ModelConfig::tiny().with_kind(kind);
            let a = Policy::<f64>::new(&cfg);
            let b = Policy::<f64>::new(&cfg);
            assert_eq!(a.flat_params(), b.flat_params());
            let mut c2 = cfg.clone();
            c2.seed += 1;
            assert_ne!(a.flat_params(), Policy::<f64>::new(&c2).flat_params());
            let shapes = a.param_shapes();
            assert_eq!(shapes.last().map(|s| s.0.as_str()), Some("log_std"));
        }
    }

    #[test]
    fn augmented_state_and_local_reads_are_exposed() {
        let cfg = micro(PolicyKind::Magail);
        let p = Policy::<f64>::new(&cfg);
        let (b, _, _) = data(&cfg, 5, 2, 3);
        let (_, c) = p.forward(&b);
        assert_eq!(c.augmented().map(|a| a.shape()), Some((4, 10)));
        assert_eq!(c.local_reads().map(|a| a.shape()), Some((4, 10)));
    }

    /// A micro MA-GAIL policy with 6 global slots, a batch of `batch` 4-step sequences and
    /// 6 expert frames (2 demos of 3) to build M^G from.
    fn magail_with_experts(
        batch: usize,
        seed: u64,
    ) -> (MagailPolicy<f64>, SeqBatch<f64>, DMatrix<f64>, DMatrix<f64>) {
        let cfg = ModelConfig {
            global_slots: 6,
            global_demos: None,
            global_read: crate::config::GlobalRead::Recurrent,
            ..micro(PolicyKind::Magail)
        };
        let Policy::Magail(p) = Policy::<f64>::new(&cfg) else {
            panic!("kind")
        };
        let (b, act, _) = data(&cfg, 4, batch, seed);
        let mut rng = Rng::new(seed + 1);
        let expert = DMatrix::from_fn(6, 6, |_, _| rng.normal());
        (p, b, act, expert)
    }

    #[test]
    fn bc_through_global_build_matches_finite_differences() {
        let (p, b, act, expert) = magail_with_experts(2, 21);
        // full window (3 lockstep steps of 2 demos): exact gradient of the BC loss where M^G
        // is a function of θ through the build (controllers and encoder)
        let mut a = p.clone();
        let (loss, g) = a.bc_nll_with_build(&b, &act, &expert, 2, 3);
        let theta = p.flat_params();
        let mut probe = p.clone();
        let num = numeric(&theta, 1e-5, |t| {
            probe.set_flat_params(t).expect("len");
            probe.rebuild_global(&expert, 2);
            let (m, _) = probe.forward(&b);
            -crate::gaussian::log_prob(&m, &probe.log_std.value, &act)
                .iter()
                .sum::<f64>()
                / 8.0
        });
        assert!(loss.is_finite());
        let err = rel_err(&g, &num);
        eprintln!("GRADCHECK BC loss through the global build (all params incl. encoder): {err:e}");
        assert!(err < 1e-6, "BC-through-build rel err {err:e}");
    }

    /// BC through a build continued from a kept prefix (`bc.global_build_reuse`): from the
    /// prefix θ itself made, the whole build's loss and gradient; from a prefix made by other
    /// parameters, the exact gradient of the loss with that prefix held fixed (finite
    /// differences over every parameter, encoder included), sharded or not.
    #[test]
    fn bc_through_a_continued_build_prefix_matches_finite_differences() {
        let (p, b, act, expert) = magail_with_experts(2, 27);
        // 2 demos of 3 frames, the last 2 lockstep steps traced: a one-step prefix
        let full = GlobalBuild::Full {
            expert_obs: &expert,
            n_demos: 2,
            window: 2,
            keep_prefix: true,
        };
        let one = [(b.clone(), act.clone())];
        let (l_full, g_full, prefix) = p.clone().bc_nll_through_build(&one, full);
        let (l_ref, g_ref) = p.clone().bc_nll_with_build(&b, &act, &expert, 2, 2);
        assert_eq!(
            (l_full, &g_full),
            (l_ref, &g_ref),
            "keeping the prefix moves nothing"
        );
        let prefix = prefix.expect("window 2 of 3 leaves a prefix");
        let window_obs = expert.select_columns([1, 2, 4, 5].iter());
        let cont = GlobalBuild::FromPrefix {
            prefix: &prefix,
            window_obs: &window_obs,
        };
        let (l_cont, g_cont, _) = p.clone().bc_nll_through_build(&one, cont);
        assert!((l_cont - l_full).abs() < 1e-12, "{l_cont} vs {l_full}");
        assert!(
            rel_err(&g_cont, &g_full) < 1e-10,
            "same θ: the whole build's gradient"
        );
        // θ moves after the prefix was made
        let mut moved = p.clone();
        let theta: Vec<f64> = p
            .flat_params()
            .iter()
            .enumerate()
            .map(|(i, v)| v + 0.05 * ((i * 7919 % 13) as f64 / 13.0 - 0.5))
            .collect();
        moved.set_flat_params(&theta).expect("len");
        let (loss, g, _) = moved.clone().bc_nll_through_build(&one, cont);
        assert!((loss - l_full).abs() > 1e-6, "the moved θ changes the loss");
        let mut probe = moved.clone();
        let num = numeric(&theta, 1e-5, |t| {
            probe.set_flat_params(t).expect("len");
            probe.bc_nll_through_build(&one, cont).0
        });
        let err = rel_err(&g, &num);
        eprintln!("GRADCHECK BC loss through a continued build prefix: {err:e}");
        assert!(err < 1e-6, "continued-prefix rel err {err:e}");
        let shards = [sequences(&b, &act, &[0]), sequences(&b, &act, &[1])];
        let (l_sh, g_sh, _) = moved.clone().bc_nll_through_build(&shards, cont);
        assert!((l_sh - loss).abs() < 1e-12);
        assert!(rel_err(&g_sh, &g) < 1e-10, "sharded");
    }

    /// Sequences `seqs` of a lockstep batch (and the matching action columns).
    fn sequences(
        b: &SeqBatch<f64>,
        act: &DMatrix<f64>,
        seqs: &[usize],
    ) -> (SeqBatch<f64>, DMatrix<f64>) {
        let cols: Vec<usize> = (0..b.steps)
            .flat_map(|t| seqs.iter().map(move |&s| t * b.batch + s))
            .collect();
        let mut part = SeqBatch::new(b.obs.select_columns(cols.iter()), b.steps, seqs.len());
        if let Some(c) = &b.code {
            part = part.with_code(c.select_columns(seqs.iter()));
        }
        (part, act.select_columns(cols.iter()))
    }

    /// The sharded BC losses are the whole-minibatch losses: the same mean NLL and gradient
    /// (to rounding) for every policy kind, with a code, and through MA-GAIL's global build;
    /// one shard gives the unsharded bits exactly.
    #[test]
    fn sharded_bc_losses_equal_the_whole_minibatch_losses() {
        let close = |a: &[f64], b: &[f64]| {
            let scale = a.iter().map(|x| x.abs()).fold(1e-300, f64::max);
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max)
                / scale
        };
        for kind in [PolicyKind::Mlp, PolicyKind::Gru, PolicyKind::Magail] {
            for code_dim in [0, 2] {
                let cfg = ModelConfig {
                    code_dim,
                    ..micro(kind)
                };
                let mut p = Policy::<f64>::new(&cfg);
                let (b, act, _) = data(&cfg, 4, 5, 31);
                let (l_all, g_all) = crate::policy::bc_nll(&mut p, &b, &act);
                let shards = [
                    sequences(&b, &act, &[0, 1, 2]),
                    sequences(&b, &act, &[3, 4]),
                ];
                let (l_sh, g_sh) = crate::policy::bc_nll_sharded(&mut p, &shards);
                assert!((l_all - l_sh).abs() < 1e-12, "{kind:?}: {l_all} vs {l_sh}");
                assert!(close(&g_all, &g_sh) < 1e-12, "{kind:?} code {code_dim}");
                let one = [sequences(&b, &act, &[0, 1, 2, 3, 4])];
                assert_eq!(
                    crate::policy::bc_nll_sharded(&mut p, &one),
                    (l_all, g_all),
                    "one shard is bc_nll"
                );
            }
        }
        let (p, b, act, expert) = magail_with_experts(5, 23);
        let (l_all, g_all) = p.clone().bc_nll_with_build(&b, &act, &expert, 2, 3);
        let shards = [
            sequences(&b, &act, &[0, 1]),
            sequences(&b, &act, &[2, 3, 4]),
        ];
        let mut q = p.clone();
        let (l_sh, g_sh) = q.bc_nll_with_build_sharded(&shards, &expert, 2, 3);
        assert!((l_all - l_sh).abs() < 1e-12, "{l_all} vs {l_sh}");
        let err = close(&g_all, &g_sh);
        assert!(err < 1e-12, "through the build: rel err {err:e}");
        let mut r = p.clone();
        let _ = r.bc_nll_with_build(&b, &act, &expert, 2, 3);
        assert_eq!(
            q.global_mem, r.global_mem,
            "both leave the rebuilt M^G in place"
        );
        let one = [sequences(&b, &act, &[0, 1, 2, 3, 4])];
        assert_eq!(
            p.clone().bc_nll_with_build_sharded(&one, &expert, 2, 3),
            (l_all, g_all),
            "one shard is bc_nll_with_build"
        );
    }
}

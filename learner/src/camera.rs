//! The camera observation's trunk: pre-training by behavioural cloning on the demos, then the
//! demo frames' trunk outputs cached as the expert data (issue #10).
//!
//! The demos store features, not camera frames: each demo is re-driven by its deterministic
//! expert ([`replay_with_camera`], checked bit for bit against the recorded features) and
//! rendered on the fly. The trunk is trained once here, then frozen: every later stage (policy
//! BC, critic, value net, TRPO) sees only `[trunk(camera); aux]`, computed once per demo frame
//! here and once per rollout frame by the actor, never recomputed per update step.

use crate::config::CameraConfig;
use crate::data::{ExpertData, ExpertEpisode, shuffle};
use crate::error::TrainError;
use magail_model::layers::{Act, Mlp};
use magail_model::optim::{Adam, clip_grad_norm};
use magail_model::params::{Module, ModuleExt, Param, visit_child, visit_child_mut};
use magail_model::trunk::{Trunk, TrunkSpec};
use magail_model::{Rng, normalizer::Normalizer};
use magail_sim::demo::{DemoSet, replay_with_camera};
use magail_sim::{N_FEATURES, SimConfig, Tracks};
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// What the trunk's pre-training did (written to `RUN_DIR/trunk.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrunkReport {
    pub frames: usize,
    pub val_frames: usize,
    pub trunk_params: usize,
    /// Mean squared action error per epoch on the training frames (before each epoch's
    /// updates are complete: the running mean over its minibatches).
    pub train_mse: Vec<f64>,
    /// Mean squared action error on the held-out frames after each epoch.
    pub val_mse: Vec<f64>,
    pub seconds: f64,
}

/// The pre-training network: trunk → [conv features; normalised aux] → tanh MLP → action.
#[derive(Clone, Debug)]
struct BcNet {
    trunk: Trunk<f64>,
    head: Mlp<f64>,
}

impl Module<f64> for BcNet {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<f64>)) {
        visit_child(&self.trunk, "trunk", f);
        visit_child(&self.head, "head", f);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<f64>)) {
        visit_child_mut(&mut self.trunk, "trunk", f);
        visit_child_mut(&mut self.head, "head", f);
    }
}

impl BcNet {
    /// Mean of ½‖μ − a‖² over the columns; with `grad`, accumulates its gradient scaled by
    /// `scale` (so shards of one minibatch add up to the minibatch mean).
    fn loss(
        &mut self,
        cam: &DMatrix<f64>,
        aux: &DMatrix<f64>,
        act: &DMatrix<f64>,
        grad: Option<f64>,
    ) -> f64 {
        let (y, tc) = self.trunk.forward(cam);
        let x = magail_model::linalg::vstack(&[&y, aux]);
        let hc = self.head.forward(&x);
        let diff = hc.out() - act;
        let loss = 0.5 * diff.norm_squared();
        if let Some(scale) = grad {
            let dx = self.head.backward(&hc, &(diff * scale));
            let dy = dx.rows(0, y.nrows()).into_owned();
            self.trunk.backward(&tc, &dy);
        }
        loss
    }
}

/// Frames picked for pre-training: camera (camera_len × N), aux (raw) and the expert commands.
struct Frames {
    cam: DMatrix<f64>,
    aux: DMatrix<f64>,
    act: DMatrix<f64>,
}

fn select(f: &Frames, idx: &[usize]) -> Frames {
    let pick = |m: &DMatrix<f64>| crate::bc::select_columns(m, idx);
    Frames {
        cam: pick(&f.cam),
        aux: pick(&f.aux),
        act: pick(&f.act),
    }
}

/// Every `stride`-th frame of every demo (global frame order), rendered by replay.
fn collect_frames(
    sim: &SimConfig,
    track: &Arc<Tracks>,
    demos: &DemoSet,
    spec: &TrunkSpec,
    budget: usize,
) -> Result<Frames, TrainError> {
    let total: usize = demos.episodes.iter().map(|e| e.frames()).sum();
    let stride = total.div_ceil(budget.max(1)).max(1);
    let mut offsets = Vec::with_capacity(demos.episodes.len());
    let mut o = 0;
    for e in &demos.episodes {
        offsets.push(o);
        o += e.frames();
    }
    type Part = (Vec<f32>, Vec<f64>, Vec<f64>);
    let parts: Vec<Result<Part, TrainError>> = demos
        .episodes
        .par_iter()
        .zip(offsets.par_iter())
        .map(|(ep, &off)| {
            let (mut cam, mut aux, mut act) = (Vec::new(), Vec::new(), Vec::new());
            replay_with_camera(sim, track, ep, |t, f, c| {
                if (off + t).is_multiple_of(stride) {
                    cam.extend_from_slice(c);
                    aux.extend(spec.aux.iter().map(|&i| f[i.min(N_FEATURES - 1)] as f64));
                    act.extend(ep.actions[t * 3..t * 3 + 3].iter().map(|v| *v as f64));
                }
            })?;
            Ok((cam, aux, act))
        })
        .collect();
    let (mut cam, mut aux, mut act) = (Vec::new(), Vec::new(), Vec::new());
    for p in parts {
        let (c, x, a) = p?;
        cam.extend(c.into_iter().map(f64::from));
        aux.extend(x);
        act.extend(a);
    }
    let n = act.len() / 3;
    Ok(Frames {
        cam: DMatrix::from_vec(spec.camera_len(), n, cam),
        aux: DMatrix::from_vec(spec.aux.len(), n, aux),
        act: DMatrix::from_vec(3, n, act),
    })
}

/// Pre-trains the trunk by behavioural cloning (seeded; the same config and demos give the
/// same trunk bit for bit on any number of threads) and returns it with its report.
pub fn pretrain_trunk(
    cam_cfg: &CameraConfig,
    spec: &TrunkSpec,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    demos: &DemoSet,
    seed: u64,
) -> Result<(Trunk<f64>, TrunkReport), TrainError> {
    let started = std::time::Instant::now();
    let all = collect_frames(sim, track, demos, spec, cam_cfg.pretrain_frames)?;
    let n = all.act.ncols();
    if n < 2 {
        return Err(TrainError::Fit {
            what: "camera trunk",
            why: format!("{n} demo frames are too few to pre-train on"),
        });
    }
    let mut rng = Rng::new(seed ^ 0x7C0A_B5EE);
    let mut idx: Vec<usize> = (0..n).collect();
    shuffle(&mut idx, &mut rng);
    let n_val = (n / 10).max(1);
    let val = select(&all, &idx[n - n_val..]);
    let mut train = select(&all, &idx[..n - n_val]);
    drop(all);
    let norm = Normalizer::fit(&train.aux);
    norm.apply(&mut train.aux);
    let mut val = val;
    norm.apply(&mut val.aux);

    let trunk = Trunk::<f64>::new(spec, seed);
    let head = Mlp::new(
        &[spec.out_dim(), cam_cfg.pretrain_hidden.max(1), 3],
        Act::Tanh,
        Act::Identity,
        0.1,
        &mut rng,
    );
    let mut net = BcNet { trunk, head };
    let mut opt = Adam::new(net.num_params(), cam_cfg.pretrain_lr);
    let batch = cam_cfg.pretrain_batch.max(1);
    let shard = batch.div_ceil(rayon::current_num_threads().max(1)).max(8);
    let mut report = TrunkReport {
        frames: train.act.ncols(),
        val_frames: val.act.ncols(),
        trunk_params: spec.num_params(),
        ..TrunkReport::default()
    };
    let mut order: Vec<usize> = (0..train.act.ncols()).collect();
    for _ in 0..cam_cfg.pretrain_epochs {
        shuffle(&mut order, &mut rng);
        let mut sum = 0.0;
        for mb in order.chunks(batch) {
            let scale = 1.0 / mb.len() as f64;
            // Shards in parallel, gradients summed in shard order (deterministic).
            let grads: Vec<(Vec<f64>, f64)> = mb
                .par_chunks(shard)
                .map(|ids| {
                    let f = select(&train, ids);
                    let mut m = net.clone();
                    m.zero_grad();
                    let l = m.loss(&f.cam, &f.aux, &f.act, Some(scale));
                    (m.flat_grad(), l)
                })
                .collect();
            let mut g = vec![0.0; net.num_params()];
            for (gi, l) in &grads {
                g.iter_mut().zip(gi).for_each(|(a, b)| *a += b);
                sum += l;
            }
            clip_grad_norm(&mut g, 5.0);
            let mut theta = net.flat_params();
            opt.step(&mut theta, &g);
            net.set_flat_params(&theta).map_err(|e| TrainError::Fit {
                what: "camera trunk",
                why: e.to_string(),
            })?;
        }
        report
            .train_mse
            .push(2.0 * sum / order.len().max(1) as f64 / 3.0);
        let vl: f64 = (0..val.act.ncols())
            .collect::<Vec<_>>()
            .par_chunks(shard)
            .map(|ids| {
                let f = select(&val, ids);
                net.clone().loss(&f.cam, &f.aux, &f.act, None)
            })
            .collect::<Vec<_>>()
            .iter()
            .sum();
        report
            .val_mse
            .push(2.0 * vl / val.act.ncols().max(1) as f64 / 3.0);
        if !report.val_mse.last().is_some_and(|v| v.is_finite()) {
            return Err(TrainError::Fit {
                what: "camera trunk",
                why: "pre-training diverged (non-finite loss)".into(),
            });
        }
    }
    report.seconds = started.elapsed().as_secs_f64();
    Ok((net.trunk, report))
}

/// The expert data of a camera run: every demo frame as `[trunk(camera); aux]`, rounded to f32
/// like the observations actors record, so the critic compares like with like.
pub fn cached_expert_data(
    trunk: &Trunk<f64>,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    demos: &DemoSet,
) -> Result<ExpertData, TrainError> {
    let spec = &trunk.spec;
    let episodes: Vec<Result<ExpertEpisode, TrainError>> = demos
        .episodes
        .par_iter()
        .map(|ep| {
            let t_n = ep.frames();
            let mut cam = DMatrix::<f64>::zeros(spec.camera_len(), t_n);
            let mut feats = DMatrix::<f64>::zeros(N_FEATURES, t_n);
            replay_with_camera(sim, track, ep, |t, f, c| {
                cam.column_mut(t)
                    .iter_mut()
                    .zip(c)
                    .for_each(|(d, s)| *d = f64::from(*s));
                feats
                    .column_mut(t)
                    .iter_mut()
                    .zip(f)
                    .for_each(|(d, s)| *d = f64::from(*s));
            })?;
            let mut obs = trunk.policy_input(&cam, &feats);
            obs.iter_mut().for_each(|v| *v = *v as f32 as f64);
            Ok(ExpertEpisode {
                obs,
                actions: DMatrix::from_iterator(3, t_n, ep.actions.iter().map(|v| *v as f64)),
                style: ep.style.index() as usize,
            })
        })
        .collect();
    Ok(ExpertData {
        episodes: episodes.into_iter().collect::<Result<_, _>>()?,
        memory: Vec::new(),
    })
}

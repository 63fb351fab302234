//! The learner's shared state: actor registry, the batch being collected, the published
//! snapshot, counters and gauges. Everything here is short critical sections on `std` mutexes
//! (never held across an `.await`) and atomics, so RPC handlers never wait on training.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicI32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use magail_metrics::{Exposition, Histogram};
use magail_model::Policy;
use magail_proto::v1::{self, Phase, RejectReason, SnapshotChunk};
use magail_proto::{
    ACTION_DIM, ActorPredicate, Expectations, Rejection, ValidTrajectory, accepted_ack,
    validate_trajectory,
};
use magail_sim::Tracks;
use tokio::sync::{Notify, watch};

use magail_learner::checkpoint::ServiceCounters;
use magail_learner::config::TrainConfig;
use magail_learner::gail::IterationStats;

/// Locks a mutex, recovering the data if a panicking thread poisoned it (all state here stays
/// consistent between statements).
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The stage in progress and how far it is (steps done of total; 0 of 0 when uncounted).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct StageProgress {
    pub name: &'static str,
    pub done: u64,
    pub total: u64,
}

/// One snapshot as published: its chunks share one buffer.
#[derive(Debug)]
pub(crate) struct Published {
    pub version: u64,
    pub chunks: Vec<SnapshotChunk>,
    pub bytes: usize,
    pub at: Instant,
}

/// What every `WatchSnapshots` stream follows.
#[derive(Clone, Debug, Default)]
pub(crate) struct Broadcast {
    pub snapshot: Option<Arc<Published>>,
    pub goodbye: Option<(v1::GoodbyeReason, String)>,
}

#[derive(Debug)]
pub(crate) struct ActorEntry {
    pub name: String,
    pub instance: u64,
    pub last_sequence: u64,
    pub accepted: u64,
    pub rejected: u64,
    pub open_streams: u32,
    pub snapshot_version: u64,
    pub last_heard: Instant,
    pub left: bool,
}

/// Rate limit of the per-episode rejection warnings: a flood of malformed episodes must not
/// turn into a flood of log lines (each one a synchronous write). Every rejection is counted
/// in the metrics and acknowledged with its reason whatever the log says.
#[derive(Debug, Default)]
pub(crate) struct LogBudget {
    window_start: Option<Instant>,
    logged: u32,
    suppressed: u64,
}

impl LogBudget {
    /// Warnings written per window.
    pub const PER_WINDOW: u32 = 20;
    pub const WINDOW: Duration = Duration::from_secs(10);

    /// Whether to write this warning now, and how many were suppressed in the window that just
    /// ended (to be reported once).
    pub fn admit(&mut self, now: Instant) -> (bool, u64) {
        let mut ended = 0;
        match self.window_start {
            Some(t) if now.duration_since(t) < Self::WINDOW => {}
            _ => {
                ended = std::mem::take(&mut self.suppressed);
                self.window_start = Some(now);
                self.logged = 0;
            }
        }
        if self.logged < Self::PER_WINDOW {
            self.logged += 1;
            (true, ended)
        } else {
            self.suppressed += 1;
            (false, ended)
        }
    }
}

/// How long a reservation holds unless renewed. Actors renew what they hold every quarter of
/// the lease while they roll out (ReserveEpisodes for 0 episodes) and by asking again while
/// they wait, so only an actor that cannot reach the learner — partitioned away, or hung
/// without its connection dropping (a dropped one releases its reservations at once) — lets
/// it lapse, and it holds up the batch at most this long. (With 30 s and no renewals, a 30 s
/// partition of one actor of two stopped training for the whole 30 s:
/// bench/netns_scenario.sh, scenario c.)
pub(crate) const RESERVATION_LEASE: Duration = Duration::from_secs(10);

/// Room in the batch promised to one actor (`ReserveEpisodes`): the slots of the batch its
/// episodes will fill.
#[derive(Debug)]
pub(crate) struct Reservation {
    pub slots: Vec<usize>,
    pub since: Instant,
}

/// The episodes of one version held for the next update.
#[derive(Debug, Default)]
pub(crate) struct Batch {
    pub version: u64,
    /// Accepting episodes (false before the first snapshot and once full).
    pub open: bool,
    pub needed: usize,
    /// The episodes held, each with the slot of the batch it fills (`take_batch` orders by it).
    pub held: Vec<(usize, ValidTrajectory)>,
    /// Reserved room by actor id, for episodes of `version` not arrived yet.
    pub reserved: HashMap<u64, Reservation>,
    /// The planned episode seed of each slot (empty: no plan, slots are filled in arrival
    /// order) and the version's noise seed, handed out with the reservations.
    pub plan: Vec<u64>,
    pub noise_seed: u64,
}

impl Batch {
    /// Drops reservations older than the lease.
    fn expire(&mut self, now: Instant) {
        self.reserved
            .retain(|_, r| now.duration_since(r.since) < RESERVATION_LEASE && !r.slots.is_empty());
    }

    fn reserved_total(&self) -> usize {
        self.reserved.values().map(|r| r.slots.len()).sum()
    }

    /// Slots neither held nor reserved, lowest first.
    fn free_slots(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.needed).filter(|s| {
            !self.held.iter().any(|(h, _)| h == s)
                && !self.reserved.values().any(|r| r.slots.contains(s))
        })
    }

    /// The slot whose planned seed is `seed`, if any.
    fn planned_slot(&self, seed: u64) -> Option<usize> {
        self.plan.iter().position(|&p| p == seed)
    }

    /// The planned seeds of `slots` (empty without a plan).
    pub fn seeds_of(&self, slots: &[usize]) -> Vec<u64> {
        match self.plan.is_empty() {
            true => Vec::new(),
            false => slots.iter().map(|&s| self.plan[s]).collect(),
        }
    }

    /// Room nobody has a claim on.
    fn unreserved(&self) -> usize {
        self.needed
            .saturating_sub(self.held.len() + self.reserved_total())
    }

    /// Reserves up to `want` episodes of `version` for `actor` at `now`: at most the room
    /// nobody has a claim on, and nothing unless the batch of `version` is open. Returns the
    /// slots granted (the lowest free ones).
    fn grant(&mut self, actor: u64, version: u64, want: usize, now: Instant) -> Vec<usize> {
        self.expire(now);
        if !self.open || self.version != version {
            return Vec::new();
        }
        // Asking again says the actor is alive: what it holds keeps its lease.
        if let Some(r) = self.reserved.get_mut(&actor) {
            r.since = now;
        }
        let g: Vec<usize> = self.free_slots().take(want).collect();
        if !g.is_empty() {
            let r = self.reserved.entry(actor).or_insert(Reservation {
                slots: Vec::new(),
                since: now,
            });
            r.slots.extend(&g);
            r.since = now;
        }
        g
    }

    /// The slot an arriving episode of `actor` (of this batch's version, simulated from
    /// `seed`) may fill, if any. A planned seed fills its own slot — when the actor reserved
    /// it, or nobody did and it is not held yet. Any other episode uses the actor's
    /// reservation if it has one, or else room nobody reserved.
    fn take_room(&mut self, actor: u64, seed: u64) -> Option<usize> {
        if !self.open {
            return None;
        }
        if let Some(slot) = self.planned_slot(seed) {
            if self.held.iter().any(|(h, _)| *h == slot) {
                return None;
            }
            if self.release_slot(actor, Some(slot)) == Some(slot) {
                return Some(slot);
            }
            let reserved_by_other = self.reserved.values().any(|r| r.slots.contains(&slot));
            return (!reserved_by_other).then_some(slot);
        }
        self.release_slot(actor, None)
            .or_else(|| self.free_slots().next())
    }

    /// Takes one slot of `actor`'s reservation — `slot` if given and reserved by it, else its
    /// lowest — and returns it, or `None` if it reserved none.
    fn release_slot(&mut self, actor: u64, slot: Option<usize>) -> Option<usize> {
        let r = self.reserved.get_mut(&actor)?;
        let i = match slot {
            Some(s) => r.slots.iter().position(|&x| x == s)?,
            None => (0..r.slots.len()).min_by_key(|&i| r.slots[i])?,
        };
        let taken = r.slots.remove(i);
        if r.slots.is_empty() {
            self.reserved.remove(&actor);
        }
        Some(taken)
    }

    /// Frees the room of an announced episode that will not be held: its planned slot if the
    /// actor reserved it, else one slot of the actor's reservation.
    fn release_refused(&mut self, actor: u64, seed: u64) {
        if self
            .planned_slot(seed)
            .and_then(|s| self.release_slot(actor, Some(s)))
            .is_none()
        {
            self.release_slot(actor, None);
        }
    }
}

#[derive(Debug)]
pub(crate) struct Gauges {
    pub last: Option<IterationStats>,
    pub env_steps_per_second: f64,
    pub broadcast: Histogram,
    pub rpc: BTreeMap<&'static str, Histogram>,
}

impl Default for Gauges {
    fn default() -> Self {
        Gauges {
            last: None,
            env_steps_per_second: 0.0,
            broadcast: Histogram::latency(),
            rpc: BTreeMap::new(),
        }
    }
}

#[derive(Debug, Default)]
pub(crate) struct Counters {
    pub accepted: AtomicU64,
    pub stale: AtomicU64,
    pub rejected: AtomicU64,
    pub frames_accepted: AtomicU64,
    pub snapshots_published: AtomicU64,
    pub snapshot_bytes_sent: AtomicU64,
    /// Trajectory streams that broke off with an error (a message cut off mid-way among
    /// them): whatever they were in the middle of sending was dropped, never held.
    pub streams_broken: AtomicU64,
    pub by_reason: Mutex<BTreeMap<i32, u64>>,
}

impl Counters {
    /// The cumulative counters, for a checkpoint.
    pub fn snapshot(&self) -> ServiceCounters {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        ServiceCounters {
            accepted: l(&self.accepted),
            stale: l(&self.stale),
            rejected: l(&self.rejected),
            frames_accepted: l(&self.frames_accepted),
            snapshots_published: l(&self.snapshots_published),
            snapshot_bytes_sent: l(&self.snapshot_bytes_sent),
            streams_broken: l(&self.streams_broken),
            rejected_by_reason: lock(&self.by_reason).clone(),
        }
    }

    /// Continues the counters of a checkpoint (`--resume`): added to what this process has
    /// counted so far, which is anything that arrived during setup.
    pub fn continue_from(&self, c: &ServiceCounters) {
        let add = |a: &AtomicU64, v: u64| a.fetch_add(v, Ordering::Relaxed);
        add(&self.accepted, c.accepted);
        add(&self.stale, c.stale);
        add(&self.rejected, c.rejected);
        add(&self.frames_accepted, c.frames_accepted);
        add(&self.snapshots_published, c.snapshots_published);
        add(&self.snapshot_bytes_sent, c.snapshot_bytes_sent);
        add(&self.streams_broken, c.streams_broken);
        let mut by = lock(&self.by_reason);
        for (r, n) in &c.rejected_by_reason {
            *by.entry(*r).or_default() += n;
        }
    }
}

/// The learner's state shared by the RPC handlers and the training task.
#[derive(Debug)]
pub(crate) struct Shared {
    pub cfg: TrainConfig,
    /// What Status reports as the stage in progress.
    pub stage: Mutex<StageProgress>,
    pub run_dir: PathBuf,
    pub instance: String,
    pub started: Instant,
    pub obs_dim: usize,
    /// `features`, or `camera-trunk` (actors encode the camera with the snapshot's trunk).
    pub observation_kind: &'static str,
    pub max_frames: usize,
    pub latent_codes: u32,
    pub max_actors: usize,
    pub max_in_flight: u32,
    pub max_message_bytes: usize,
    pub max_eval_episodes: u32,
    pub track: Arc<Tracks>,
    pub actors: Mutex<HashMap<u64, ActorEntry>>,
    pub next_actor: AtomicU64,
    pub batch: Mutex<Batch>,
    pub batch_full: Notify,
    /// The version trajectories must carry (0 until the first snapshot).
    pub version: AtomicU64,
    pub iteration: AtomicU64,
    pub phase: AtomicI32,
    pub broadcast: watch::Sender<Broadcast>,
    /// The newest policy (for Evaluate).
    pub policy: Mutex<Option<(u64, Arc<Policy<f64>>)>>,
    pub eval_slots: Arc<tokio::sync::Semaphore>,
    pub eval_concurrency: usize,
    pub eval_pool: Arc<rayon::ThreadPool>,
    /// Setup, BC, GAIL updates and the final evaluation (`threads.rs`).
    pub train_pool: Arc<rayon::ThreadPool>,
    /// Where trajectory streams run (`threads.rs`).
    pub ingest: tokio::runtime::Handle,
    /// One permit per open trajectory stream.
    pub stream_slots: Arc<tokio::sync::Semaphore>,
    pub max_streams: usize,
    pub rejection_log: Mutex<LogBudget>,
    pub counters: Counters,
    pub gauges: Mutex<Gauges>,
}

impl Shared {
    pub fn phase(&self) -> Phase {
        Phase::try_from(self.phase.load(Ordering::Relaxed)).unwrap_or(Phase::Unspecified)
    }

    pub fn set_phase(&self, p: Phase) {
        self.phase.store(p as i32, Ordering::Relaxed);
    }

    pub fn observe_rpc(&self, method: &'static str, d: Duration) {
        lock(&self.gauges)
            .rpc
            .entry(method)
            .or_insert_with(Histogram::latency)
            .observe(d.as_secs_f64());
    }

    fn actor_known(&self, id: u64) -> bool {
        lock(&self.actors).get(&id).is_some_and(|a| !a.left)
    }

    pub fn connected_actors(&self) -> usize {
        lock(&self.actors)
            .values()
            .filter(|a| a.open_streams > 0 && !a.left)
            .count()
    }

    /// Opens the batch of `version` (dropping anything held for an older one). `plan`: the
    /// episode seed of each of its `needed` slots and the version's noise seed, handed out with
    /// the reservations (`None`: slots filled in arrival order, seeds chosen by the actors).
    pub fn open_batch(&self, version: u64, needed: usize, plan: Option<(Vec<u64>, u64)>) {
        let mut b = lock(&self.batch);
        b.version = version;
        b.open = true;
        b.needed = needed;
        b.held.clear();
        b.reserved.clear();
        (b.plan, b.noise_seed) = plan.unwrap_or_default();
        b.plan.truncate(needed);
        self.version.store(version, Ordering::Release);
    }

    /// Closes the batch and takes what it holds, in slot order (with a plan: the order
    /// `magail train` would have rolled the same episodes out in).
    pub fn take_batch(&self) -> Vec<ValidTrajectory> {
        let mut b = lock(&self.batch);
        b.open = false;
        b.reserved.clear();
        let mut held = std::mem::take(&mut b.held);
        held.sort_by_key(|(slot, _)| *slot);
        held.into_iter().map(|(_, t)| t).collect()
    }

    pub fn batch_len(&self) -> (usize, usize) {
        let b = lock(&self.batch);
        (b.held.len(), b.needed)
    }

    /// Reserves up to `want` episodes of `version` for `actor_id` (`ReserveEpisodes`): no
    /// more than the batch lacks after what it holds and what others reserved, and nothing
    /// for a version that is not the open batch's or for an actor it does not know.
    pub fn reserve(&self, actor_id: u64, version: u64, want: u32) -> v1::ReserveResponse {
        let known = self.actor_known(actor_id);
        let mut b = lock(&self.batch);
        let granted = match known {
            true => b.grant(actor_id, version, want as usize, Instant::now()),
            false => Vec::new(),
        };
        v1::ReserveResponse {
            granted: granted.len() as u32,
            current_version: b.version,
            unreserved: b.unreserved() as u32,
            lease_seconds: RESERVATION_LEASE.as_secs_f64(),
            episode_seeds: b.seeds_of(&granted),
            noise_seed: b.noise_seed,
        }
    }

    /// Gives back what `actor_id` reserved (it left, or its streams closed).
    pub fn release_reservations(&self, actor_id: u64) {
        lock(&self.batch).reserved.remove(&actor_id);
    }

    /// Episodes reserved and not arrived yet.
    pub fn batch_reserved(&self) -> usize {
        let mut b = lock(&self.batch);
        b.expire(Instant::now());
        b.reserved_total()
    }

    fn count_rejection(&self, r: &Rejection, actor_id: u64) {
        if r.is_stale() {
            self.counters.stale.fetch_add(1, Ordering::Relaxed);
        } else {
            self.counters.rejected.fetch_add(1, Ordering::Relaxed);
        }
        *lock(&self.counters.by_reason)
            .entry(r.reason() as i32)
            .or_default() += 1;
        if let Some(a) = lock(&self.actors).get_mut(&actor_id) {
            a.rejected += 1;
            a.last_heard = Instant::now();
        }
    }

    /// Validates one incoming episode and, when it is of the current version and the batch
    /// has room, holds it. Always returns the acknowledgement to send.
    pub fn receive(&self, msg: v1::Trajectory) -> v1::TrajectoryAck {
        let (sequence, actor_id, claimed) = (msg.sequence, msg.actor_id, msg.policy_version);
        let seed = msg.episode_seed;
        let current = self.version.load(Ordering::Acquire);
        let known = ActorPredicate(|id: u64| self.actor_known(id));
        let exp = Expectations {
            obs_dim: self.obs_dim,
            action_dim: ACTION_DIM,
            max_frames: self.max_frames,
            current_version: current,
            latent_codes: self.latent_codes,
            known_actors: &known,
        };
        let reject = |r: Rejection| {
            self.count_rejection(&r, actor_id);
            // An episode that was announced but will not be held frees its reserved room
            // (QUEUE_FULL only comes without one, so nothing is freed twice).
            if r.reason() != RejectReason::QueueFull {
                let mut b = lock(&self.batch);
                if b.version == claimed {
                    b.release_refused(actor_id, seed);
                }
            }
            if r.is_malformed() || r.reason() == RejectReason::UnknownActor {
                let (write, suppressed) = lock(&self.rejection_log).admit(Instant::now());
                if suppressed > 0 {
                    tracing::warn!(
                        "{suppressed} more malformed episodes were rejected in the last {}s without a log line each (all are counted in magail_trajectories_rejected_total)",
                        LogBudget::WINDOW.as_secs()
                    );
                }
                if write {
                    tracing::warn!(actor = actor_id, sequence, "rejected an episode: {}", r);
                }
            } else {
                tracing::debug!(actor = actor_id, sequence, "did not take an episode: {r}");
            }
            r.to_ack(sequence, current)
        };
        let valid = match validate_trajectory(msg, &exp) {
            Ok(v) => v,
            Err(r) => {
                if r.is_stale() {
                    // Well formed: its sequence number is used up.
                    if let Some(a) = lock(&self.actors).get_mut(&actor_id)
                        && sequence > a.last_sequence
                    {
                        a.last_sequence = sequence;
                    }
                }
                return reject(r);
            }
        };
        {
            let mut actors = lock(&self.actors);
            let Some(a) = actors.get_mut(&actor_id) else {
                drop(actors);
                return reject(Rejection::new(
                    RejectReason::UnknownActor,
                    format!("actor_id {actor_id} left while its episode was checked"),
                ));
            };
            if sequence <= a.last_sequence {
                drop(actors);
                return reject(Rejection::duplicate(actor_id, sequence));
            }
            a.last_sequence = sequence;
        }
        let frames = valid.frames() as u64;
        {
            let mut b = lock(&self.batch);
            if b.version != valid.policy_version() {
                let v = b.version;
                drop(b);
                return reject(Rejection::new(
                    RejectReason::StaleVersion,
                    format!(
                        "policy_version is {}, the current version is {v}",
                        valid.policy_version()
                    ),
                ));
            }
            // Its planned slot, room reserved for this actor, or room nobody reserved.
            let Some(slot) = b.take_room(actor_id, seed) else {
                let (n, v, held) = (b.needed, b.version, b.held.len());
                drop(b);
                return reject(Rejection::queue_full(if held >= n {
                    format!(
                        "the batch of version {v} already holds its {n} episodes; the next \
                         version is being trained"
                    )
                } else {
                    format!(
                        "the rest of the batch of version {v} is reserved by other actors \
                         (ReserveEpisodes), or episode seed {seed} is another actor's or \
                         already held"
                    )
                }));
            };
            b.held.push((slot, valid));
            if b.held.len() >= b.needed {
                b.open = false;
                self.batch_full.notify_one();
            }
        }
        self.counters.accepted.fetch_add(1, Ordering::Relaxed);
        self.counters
            .frames_accepted
            .fetch_add(frames, Ordering::Relaxed);
        if let Some(a) = lock(&self.actors).get_mut(&actor_id) {
            a.accepted += 1;
            a.last_heard = Instant::now();
        }
        accepted_ack(sequence, current)
    }

    pub fn status(&self) -> v1::StatusResponse {
        let c = &self.counters;
        let by_reason = lock(&c.by_reason)
            .iter()
            .map(|(r, n)| v1::ReasonCount {
                reason: *r,
                count: *n,
            })
            .collect();
        let now = Instant::now();
        let actors: Vec<v1::ActorStatus> = {
            let a = lock(&self.actors);
            let mut v: Vec<v1::ActorStatus> = a
                .iter()
                .filter(|(_, e)| !e.left)
                .map(|(id, e)| v1::ActorStatus {
                    actor_id: *id,
                    actor_name: e.name.clone(),
                    connected: e.open_streams > 0,
                    snapshot_version: e.snapshot_version,
                    accepted: e.accepted,
                    rejected: e.rejected,
                    idle_seconds: now.duration_since(e.last_heard).as_secs_f64(),
                })
                .collect();
            v.sort_by_key(|s| s.actor_id);
            v
        };
        let (held, needed) = self.batch_len();
        let stage = *lock(&self.stage);
        v1::StatusResponse {
            iteration: self.iteration.load(Ordering::Relaxed),
            policy_version: self.version.load(Ordering::Relaxed),
            phase: self.phase() as i32,
            connected_actors: actors.iter().filter(|a| a.connected).count() as u32,
            batch_episodes_held: held as u32,
            batch_episodes_needed: needed as u32,
            batch_episodes_reserved: self.batch_reserved() as u32,
            counters: Some(v1::TrajectoryCounters {
                accepted: c.accepted.load(Ordering::Relaxed),
                stale: c.stale.load(Ordering::Relaxed),
                rejected: c.rejected.load(Ordering::Relaxed),
                rejected_by_reason: by_reason,
                frames_accepted: c.frames_accepted.load(Ordering::Relaxed),
                snapshots_published: c.snapshots_published.load(Ordering::Relaxed),
                snapshot_bytes_sent: c.snapshot_bytes_sent.load(Ordering::Relaxed),
            }),
            actors,
            uptime_seconds: self.started.elapsed().as_secs_f64(),
            learner_instance: self.instance.clone(),
            stage: stage.name.to_string(),
            stage_done: stage.done,
            stage_total: stage.total,
        }
    }

    /// The Prometheus text of the learner's metrics.
    pub fn render_metrics(&self) -> String {
        let c = &self.counters;
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64;
        let mut e = Exposition::new();
        e.gauge(
            "magail_iteration",
            "GAIL iterations completed.",
            l(&self.iteration),
        )
        .gauge(
            "magail_policy_version",
            "Version of the newest published policy snapshot (0 = none yet).",
            l(&self.version),
        )
        .gauge(
            "magail_phase",
            "What the learner does now (1 pretraining, 2 collecting, 3 training, 4 broadcasting, 5 finished, 6 final evaluation).",
            f64::from(self.phase.load(Ordering::Relaxed)),
        )
        .gauge(
            "magail_connected_actors",
            "Actors with an open snapshot or trajectory stream.",
            self.connected_actors() as f64,
        )
        .gauge(
            "magail_batch_episodes_reserved",
            "Episodes of the current version reserved by actors (ReserveEpisodes), not arrived yet.",
            self.batch_reserved() as f64,
        )
        .gauge(
            "magail_trajectory_streams",
            "Open StreamTrajectories calls (at most 2 x --max-actors).",
            self.max_streams.saturating_sub(self.stream_slots.available_permits()) as f64,
        )
        .counter(
            "magail_trajectories_accepted_total",
            "Episodes accepted into a training batch.",
            l(&c.accepted),
        );
        e.family(
            "magail_trajectories_rejected_total",
            "counter",
            "Episodes rejected, by reason (stale ones included as reason STALE_VERSION).",
        );
        let by_reason = lock(&c.by_reason).clone();
        for reason in [
            RejectReason::StaleVersion,
            RejectReason::BadDimensions,
            RejectReason::NonFinite,
            RejectReason::BadLength,
            RejectReason::UnknownActor,
            RejectReason::QueueFull,
            RejectReason::BadLatent,
            RejectReason::Duplicate,
            RejectReason::BadField,
        ] {
            let n = by_reason.get(&(reason as i32)).copied().unwrap_or(0);
            let name = reason.as_str_name().trim_start_matches("REJECT_REASON_");
            e.sample(
                "magail_trajectories_rejected_total",
                &[("reason", name)],
                n as f64,
            );
        }
        e.counter(
            "magail_trajectories_stale_total",
            "Well-formed episodes of another policy version (dropped).",
            l(&c.stale),
        )
        .counter(
            "magail_env_frames_accepted_total",
            "Environment frames in accepted episodes.",
            l(&c.frames_accepted),
        )
        .counter(
            "magail_trajectory_streams_broken_total",
            "Trajectory streams that broke off (reset, cut mid-message, over the size limit); a partial episode in them is dropped, never held.",
            l(&c.streams_broken),
        );
        let g = lock(&self.gauges);
        let last = g.last.clone().unwrap_or_default();
        let nan_if_none = |v: f64| if g.last.is_some() { v } else { f64::NAN };
        e.gauge(
            "magail_env_steps_per_second",
            "Environment frames per second ingested during the last iteration's collection.",
            g.env_steps_per_second,
        )
        .gauge(
            "magail_critic_loss",
            "WGAN critic loss of the last iteration (mean D(policy) - mean D(expert)).",
            nan_if_none(last.critic_loss),
        )
        .gauge(
            "magail_expert_score",
            "Mean critic score of expert (state, action) pairs.",
            nan_if_none(last.expert_score),
        )
        .gauge(
            "magail_policy_score",
            "Mean critic score of policy (state, action) pairs.",
            nan_if_none(last.policy_score),
        )
        .gauge(
            "magail_trpo_kl",
            "Mean KL of the accepted TRPO step (0 when reverted).",
            nan_if_none(last.trpo.kl),
        )
        .gauge(
            "magail_trpo_surrogate_gain",
            "Surrogate improvement of the accepted TRPO step.",
            nan_if_none(last.trpo.surrogate_gain),
        )
        .gauge(
            "magail_trpo_backtracks",
            "Line-search halvings of the last TRPO step.",
            nan_if_none(last.trpo.backtracks as f64),
        )
        .gauge(
            "magail_mean_reward",
            "Mean per-frame reward of the last batch.",
            nan_if_none(last.mean_reward),
        )
        .gauge(
            "magail_episode_frames",
            "Mean episode length (frames) of the last batch.",
            nan_if_none(last.mean_episode_frames),
        )
        .counter(
            "magail_snapshots_published_total",
            "Policy snapshots published.",
            l(&c.snapshots_published),
        )
        .counter(
            "magail_broadcast_bytes_total",
            "Snapshot bytes sent to watchers (all together).",
            l(&c.snapshot_bytes_sent),
        );
        let snap_bytes = self
            .broadcast
            .borrow()
            .snapshot
            .as_ref()
            .map_or(0.0, |p| p.bytes as f64);
        e.gauge(
            "magail_snapshot_bytes",
            "Size of the newest published snapshot (safetensors, f32).",
            snap_bytes,
        );
        e.family(
            "magail_broadcast_seconds",
            "histogram",
            "Time from publishing a snapshot to its last chunk handed to a watcher's stream.",
        );
        e.histogram("magail_broadcast_seconds", &[], &g.broadcast);
        e.family(
            "magail_rpc_seconds",
            "histogram",
            "Time to handle an RPC by method (per message for StreamTrajectories).",
        );
        for (method, h) in &g.rpc {
            e.histogram("magail_rpc_seconds", &[("method", method)], h);
        }
        drop(g);
        e.gauge(
            "magail_uptime_seconds",
            "Seconds since the learner started.",
            self.started.elapsed().as_secs_f64(),
        );
        e.finish()
    }
}

/// Marks an actor connected while a stream of it is open.
#[derive(Debug)]
pub(crate) struct StreamGuard {
    pub shared: Arc<Shared>,
    pub actor_id: u64,
}

impl StreamGuard {
    pub fn open(shared: &Arc<Shared>, actor_id: u64) -> StreamGuard {
        if let Some(a) = lock(&shared.actors).get_mut(&actor_id) {
            a.open_streams += 1;
            a.last_heard = Instant::now();
        }
        StreamGuard {
            shared: Arc::clone(shared),
            actor_id,
        }
    }
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        let gone = match lock(&self.shared.actors).get_mut(&self.actor_id) {
            Some(a) => {
                a.open_streams = a.open_streams.saturating_sub(1);
                a.open_streams == 0
            }
            None => false,
        };
        // With no stream open its reserved episodes cannot arrive: free the room for others.
        if gone {
            self.shared.release_reservations(self.actor_id);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rejection_log_budget_writes_a_few_lines_per_window_and_reports_the_rest() {
        let mut b = LogBudget::default();
        let t0 = Instant::now();
        let written = (0..100).filter(|_| b.admit(t0).0).count();
        assert_eq!(written, LogBudget::PER_WINDOW as usize);
        // The next window writes again and reports the 80 it did not write, once.
        let t1 = t0 + LogBudget::WINDOW;
        assert_eq!(b.admit(t1), (true, 100 - u64::from(LogBudget::PER_WINDOW)));
        assert_eq!(b.admit(t1), (true, 0));
    }

    /// A well-formed one-frame episode of `version`, as `receive` would hold it.
    fn held_episode(version: u64) -> ValidTrajectory {
        seeded_episode(version, 5)
    }

    fn seeded_episode(version: u64, episode_seed: u64) -> ValidTrajectory {
        let header = magail_proto::TrajectoryHeader {
            actor_id: 1,
            sequence: 1,
            policy_version: version,
            episode_seed,
            obs_dim: 2,
            action_dim: ACTION_DIM,
            latent_code: None,
        };
        let mut b = magail_proto::TrajectoryBuilder::new(header, 1).expect("builder");
        b.push_frame(
            &[0.0, 1.0],
            &[0.0, 0.5, 0.0],
            -1.0,
            &magail_sim::FrameInfo::default(),
        )
        .expect("frame");
        let msg = b.finish(magail_proto::Ending::TimeLimit, 0.01);
        let known = ActorPredicate(|_| true);
        validate_trajectory(
            msg,
            &Expectations {
                obs_dim: 2,
                action_dim: ACTION_DIM,
                max_frames: 1,
                current_version: version,
                latent_codes: 0,
                known_actors: &known,
            },
        )
        .expect("valid")
    }

    fn batch(version: u64, needed: usize) -> Batch {
        Batch {
            version,
            open: true,
            needed,
            ..Batch::default()
        }
    }

    #[test]
    fn reservations_never_promise_more_than_the_batch_lacks() {
        let t0 = Instant::now();
        let mut b = batch(3, 8);
        // Three actors with lockstep 3 ask in turn: 3 + 3 + 2, then nothing is left.
        assert_eq!(b.grant(1, 3, 3, t0).len(), 3);
        assert_eq!(b.grant(2, 3, 3, t0).len(), 3);
        assert_eq!(b.grant(3, 3, 3, t0).len(), 2);
        assert_eq!(b.grant(1, 3, 3, t0).len(), 0);
        assert_eq!((b.reserved_total(), b.unreserved()), (8, 0));
        // Another version, or a closed batch, grants nothing.
        assert_eq!(b.grant(4, 2, 1, t0).len(), 0);
        // A client without a reservation finds no room; a reserving actor does.
        assert!(b.take_room(9, 0).is_none());
        for _ in 0..2 {
            let slot = b.take_room(3, 0).expect("its reserved room");
            b.held.push((slot, held_episode(3)));
        }
        assert!(b.take_room(3, 0).is_none(), "its two were used");
        assert_eq!((b.reserved_total(), b.unreserved()), (6, 0));
        // Actor 2 goes away: its room is free again, for anyone.
        b.reserved.remove(&2);
        assert_eq!(b.unreserved(), 3);
        let slot = b.take_room(9, 0).expect("free room");
        b.held.push((slot, held_episode(3)));
        assert_eq!(b.grant(1, 3, 5, t0).len(), 2);
        b.open = false;
        assert_eq!(b.grant(1, 3, 1, t0).len(), 0);
    }

    /// With a plan, each grant hands out the seeds of the lowest free slots, each planned
    /// episode fills its own slot whoever reserved and whenever it arrives, and the batch is
    /// taken in slot order — the order `magail train` rolls the same seeds out in.
    #[test]
    fn a_planned_batch_fills_its_slots_by_seed_and_is_taken_in_plan_order() {
        let t0 = Instant::now();
        let mut b = Batch {
            plan: vec![40, 41, 42, 43, 44],
            noise_seed: 7,
            ..batch(2, 5)
        };
        let g1 = b.grant(1, 2, 2, t0);
        let g2 = b.grant(2, 2, 2, t0);
        assert_eq!(
            (b.seeds_of(&g1), b.seeds_of(&g2)),
            (vec![40, 41], vec![42, 43])
        );
        // Actor 2's episodes arrive first, in reverse; a seed reserved by another actor and a
        // seed already held are refused; an unplanned episode (a client that ignores the plan)
        // takes the free slot.
        for (actor, seed) in [(2, 43), (2, 42)] {
            let slot = b.take_room(actor, seed).expect("its planned slot");
            b.held.push((slot, seeded_episode(2, seed)));
        }
        assert_eq!(b.take_room(2, 40), None, "slot 0 is actor 1's");
        assert_eq!(b.take_room(1, 42), None, "already held");
        assert_eq!(b.take_room(9, 1234), Some(4));
        b.held.push((4, seeded_episode(2, 1234)));
        for seed in [41, 40] {
            let slot = b.take_room(1, seed).expect("its planned slot");
            b.held.push((slot, seeded_episode(2, seed)));
        }
        assert_eq!(b.reserved_total(), 0);
        let mut held = std::mem::take(&mut b.held);
        held.sort_by_key(|(slot, _)| *slot);
        let order: Vec<u64> = held.iter().map(|(_, t)| t.episode_seed()).collect();
        assert_eq!(order, vec![40, 41, 42, 43, 1234]);
    }

    /// A lapsed reservation's slots, and so its seeds, go to the next actor that asks: the
    /// batch is the same episodes whichever actor simulates them.
    #[test]
    fn a_lapsed_reservations_seeds_are_granted_again() {
        let t0 = Instant::now();
        let mut b = Batch {
            plan: vec![40, 41, 42, 43],
            ..batch(1, 4)
        };
        let (g1, g2) = (b.grant(1, 1, 2, t0), b.grant(2, 1, 2, t0));
        assert_eq!(
            (b.seeds_of(&g1), b.seeds_of(&g2)),
            (vec![40, 41], vec![42, 43])
        );
        assert_eq!(b.grant(2, 1, 0, t0 + RESERVATION_LEASE / 2).len(), 0);
        let regranted = b.grant(3, 1, 4, t0 + RESERVATION_LEASE);
        assert_eq!(b.seeds_of(&regranted), vec![40, 41]);
    }

    #[test]
    fn a_silent_actors_reservation_holds_up_the_batch_ten_seconds_at_most() {
        let t0 = Instant::now();
        let s = Duration::from_secs;
        let mut b = batch(1, 8);
        // Actor 1 reserves half the batch and goes silent (partitioned); actor 2 has the
        // other half and asks for more once a second.
        assert_eq!(b.grant(1, 1, 4, t0).len(), 4);
        assert_eq!(b.grant(2, 1, 4, t0).len(), 4);
        assert_eq!(b.grant(2, 1, 4, t0 + s(9)).len(), 0);
        assert_eq!(b.grant(2, 1, 4, t0 + s(10)).len(), 4);
    }

    #[test]
    fn renewals_keep_a_reservation_for_as_long_as_the_rollout_takes() {
        let t0 = Instant::now();
        let mut b = batch(1, 8);
        assert_eq!(b.grant(1, 1, 4, t0).len(), 4);
        assert_eq!(b.grant(2, 1, 4, t0).len(), 4);
        // Minute-long rollouts, renewed (0 more episodes) every quarter of the lease: a third
        // actor finds no room all along.
        let mut t = t0;
        while t < t0 + Duration::from_secs(60) {
            t += RESERVATION_LEASE / 4;
            assert_eq!(b.grant(1, 1, 0, t).len(), 0);
            assert_eq!(b.grant(2, 1, 0, t).len(), 0);
            assert_eq!(b.grant(3, 1, 4, t).len(), 0, "at {:?}", t - t0);
        }
        assert_eq!(b.reserved.get(&1).map(|r| r.slots.len()), Some(4));
        // Actor 2 stops renewing (cut off): its room goes to actor 3 once the lease is over.
        assert_eq!(b.grant(1, 1, 0, t + RESERVATION_LEASE).len(), 0);
        assert_eq!(b.grant(3, 1, 4, t + RESERVATION_LEASE).len(), 4);
        // Its episodes arrive and take the reserved room.
        assert!((0..4).all(|_| b.take_room(1, 0).is_some()));
    }

    #[test]
    fn a_reservation_lapses_after_its_lease() {
        let t0 = Instant::now();
        let mut b = batch(1, 4);
        assert_eq!(b.grant(1, 1, 4, t0).len(), 4);
        assert_eq!(b.grant(2, 1, 2, t0 + RESERVATION_LEASE / 2).len(), 0);
        // Asking again renews the lease of what is held.
        assert_eq!(b.grant(1, 1, 1, t0 + RESERVATION_LEASE / 2).len(), 0);
        assert_eq!(b.grant(2, 1, 2, t0 + RESERVATION_LEASE).len(), 0);
        assert_eq!(b.grant(2, 1, 2, t0 + RESERVATION_LEASE * 2).len(), 2);
        assert_eq!(b.reserved.get(&1).map(|r| r.slots.len()), None);
    }

    #[test]
    fn counters_are_continued_from_a_checkpoint_on_top_of_what_came_since() {
        let c = Counters::default();
        c.accepted.store(3, Ordering::Relaxed);
        c.streams_broken.store(1, Ordering::Relaxed);
        lock(&c.by_reason).insert(RejectReason::QueueFull as i32, 2);
        let saved = c.snapshot();
        assert_eq!((saved.accepted, saved.streams_broken), (3, 1));
        // A resumed process that already counted one stale episode during setup.
        let resumed = Counters::default();
        resumed.stale.store(1, Ordering::Relaxed);
        lock(&resumed.by_reason).insert(RejectReason::StaleVersion as i32, 1);
        resumed.continue_from(&saved);
        let now = resumed.snapshot();
        assert_eq!((now.accepted, now.stale, now.streams_broken), (3, 1, 1));
        assert_eq!(
            now.rejected_by_reason,
            [
                (RejectReason::StaleVersion as i32, 1),
                (RejectReason::QueueFull as i32, 2)
            ]
            .into_iter()
            .collect()
        );
    }
}

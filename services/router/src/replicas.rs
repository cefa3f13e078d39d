//! Worker replicas: discovery from liveliness tokens, load accounting, and the choice of replica
//! for each batch.
//!
//! DESIGN.md §3: workers announce themselves with a liveliness token carrying stage, model,
//! worker id and capacity; "the router discovers replicas from those tokens, and loses them the
//! moment a worker dies", and balances "across replicas (least outstanding work)".
//!
//! In: liveliness samples on `vla/<fleet>/live/worker/**`, from a subscriber declared with
//! history so the tokens alive before the router started arrive first, then Put and Delete events
//! (`watch_workers`). Tokens of models or stages this router does not serve are ignored. Out: a
//! [`Lease`] on one replica per batch, which carries the worker's stage key and a signal that fires
//! the moment the replica's token is deleted, so the batch in flight there fails over at once
//! instead of waiting for its timeout.
//!
//! Accounting is structural: a lease adds its items to the replica's outstanding work when taken
//! and removes them when dropped, whatever path the batch took. Each announcement is its own
//! replica incarnation, so a lease outliving its replica (deleted, then announced again) never
//! touches the new one's counts.
//!
//! The choice ([`choose`], a pure function): among the replicas with room (outstanding items below
//! capacity, and not resting: below), the one with the fewest outstanding items, then the fewest
//! batches in flight, then the one longest unchosen, so idle replicas take turns. A retry ignores
//! room (the batch is formed and its deadline running) but needs a replica that has not failed it
//! yet and whose capacity holds the whole batch.
//!
//! A worker's queue can be full although this router's count says there is room: other routers
//! send to it too. A replica that refuses a batch as `overloaded` therefore *rests*
//! ([`ReplicaSet::refused`]): it counts as full until one of this router's batches there returns
//! (its queue just moved) or the rest runs out, which doubles with every refusal in a row (from
//! [`FIRST_REST`] to [`LONGEST_REST`]) and starts over once the replica computes a batch. Without
//! the rest the refused batch would go straight back to the same full queue.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use prometheus::IntGauge;
use tokio::sync::{watch, Notify};
use vla_mesh_protocol::{Stage, WorkerToken};
use zenoh::sample::SampleKind;

/// Identifies one replica incarnation (one liveliness announcement).
pub type ReplicaId = u64;

/// The load of one replica, as [`choose`] sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplicaLoad {
    /// The incarnation.
    pub id: ReplicaId,
    /// Most items per batch (from the token).
    pub capacity: usize,
    /// Items in flight there.
    pub outstanding: usize,
    /// Batches in flight there.
    pub batches: usize,
    /// When it was last chosen (a counter; lower is longer ago).
    pub last_chosen: u64,
}

/// What a choice must respect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChoiceRules<'a> {
    /// Only replicas with free capacity (outstanding below capacity).
    pub need_room: bool,
    /// Only replicas whose capacity is at least this.
    pub min_capacity: usize,
    /// Replicas not to choose (those a batch already failed on).
    pub exclude: &'a [ReplicaId],
    /// Replicas without room whatever their counts say (resting after a refusal).
    pub resting: &'a [ReplicaId],
}

/// The index of the replica to use, or `None` when none qualifies.
pub fn choose(replicas: &[ReplicaLoad], rules: ChoiceRules<'_>) -> Option<usize> {
    replicas
        .iter()
        .enumerate()
        .filter(|(_, r)| !rules.exclude.contains(&r.id))
        .filter(|(_, r)| r.capacity >= rules.min_capacity)
        .filter(|(_, r)| {
            !rules.need_room || (r.outstanding < r.capacity && !rules.resting.contains(&r.id))
        })
        .min_by_key(|(_, r)| (r.outstanding, r.batches, r.last_chosen))
        .map(|(i, _)| i)
}

/// The (model, stage) a replica serves.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct StageKey {
    model: String,
    stage: Stage,
}

/// The first rest of a replica that refused a batch as overloaded.
pub const FIRST_REST: Duration = Duration::from_millis(5);
/// The longest: a worker's queue moves at least once per batch it computes, and the slowest stage
/// of the 1.7B model computes a batch in about a second on a CPU.
pub const LONGEST_REST: Duration = Duration::from_millis(320);

struct Replica {
    load: ReplicaLoad,
    token: WorkerToken,
    liveliness_key: String,
    stage_key: String,
    gone: watch::Sender<bool>,
    /// Resting until then (see the module docs).
    resting_until: Option<Instant>,
    /// The rest the next refusal starts.
    next_rest: Duration,
}

struct StageReplicas {
    replicas: Vec<Replica>,
    wake: Arc<Notify>,
    count: watch::Sender<usize>,
    live: Option<IntGauge>,
}

impl StageReplicas {
    /// The loads of all replicas, in replica order.
    fn loads(&self) -> Vec<ReplicaLoad> {
        self.replicas.iter().map(|r| r.load).collect()
    }

    /// The replicas resting at `now`.
    fn resting(&self, now: Instant) -> Vec<ReplicaId> {
        self.replicas
            .iter()
            .filter(|r| r.resting_until.is_some_and(|until| now < until))
            .map(|r| r.load.id)
            .collect()
    }

    /// Mirrors the replica count into the live gauge.
    fn set_gauge(&self) {
        if let Some(gauge) = &self.live {
            gauge.set(i64::try_from(self.replicas.len()).unwrap_or(i64::MAX));
        }
    }

    /// Tells the count's watchers and the stage's batcher about a change.
    fn signal(&self) {
        self.count.send_replace(self.replicas.len());
        self.wake.notify_one();
    }
}

#[derive(Default)]
struct State {
    stages: HashMap<StageKey, StageReplicas>,
    next_id: ReplicaId,
    choices: u64,
    ready_gauge: Option<IntGauge>,
}

impl State {
    /// Whether every served (model, stage) has at least one live replica.
    fn ready(&self) -> bool {
        !self.stages.is_empty() && self.stages.values().all(|s| !s.replicas.is_empty())
    }

    /// Publishes a change to stage `changed`'s replicas: every gauge first (its live count,
    /// then readiness), then every signal (readiness, a removed replica's `gone`, the count).
    /// Whoever wakes on any of them reads metrics and state that already agree with what woke
    /// it.
    fn publish(
        &self,
        changed: &StageKey,
        ready: &watch::Sender<bool>,
        gone: Option<&watch::Sender<bool>>,
    ) {
        let stage = self.stages.get(changed);
        if let Some(stage) = stage {
            stage.set_gauge();
        }
        let now = self.ready();
        if let Some(gauge) = &self.ready_gauge {
            gauge.set(i64::from(now));
        }
        ready.send_if_modified(|r| std::mem::replace(r, now) != now);
        if let Some(gone) = gone {
            gone.send_replace(true);
        }
        if let Some(stage) = stage {
            stage.signal();
        }
    }
}

/// Every replica of every served (model, stage), with its load.
pub struct ReplicaSet {
    fleet: String,
    state: Mutex<State>,
    ready: watch::Sender<bool>,
}

/// The result of asking for a replica with room.
pub enum LeaseOutcome {
    /// A replica, reserved for up to `Lease::items` items.
    Leased(Lease),
    /// Replicas exist, but all are full.
    AllBusy,
    /// No live replica.
    NoReplicas,
}

/// The result of asking for a replica to retry a batch on.
pub enum RetryOutcome {
    /// An untried replica that holds the whole batch.
    Leased(Lease),
    /// Untried replicas exist, but none can take this many items in one batch.
    TooBig,
    /// Every live replica has failed this batch already.
    NoneUntried,
    /// No live replica.
    NoReplicas,
}

impl ReplicaSet {
    /// A set for `fleet` tracking the given (model, stage) pairs; `wake` is poked whenever that
    /// stage's replicas or their load change.
    pub fn new(
        fleet: &str,
        served: impl IntoIterator<Item = (String, Stage, Arc<Notify>)>,
    ) -> Self {
        let mut state = State::default();
        for (model, stage, wake) in served {
            state.stages.insert(
                StageKey { model, stage },
                StageReplicas {
                    replicas: Vec::new(),
                    wake,
                    count: watch::Sender::new(0),
                    live: None,
                },
            );
        }
        ReplicaSet {
            fleet: fleet.to_owned(),
            state: Mutex::new(state),
            ready: watch::Sender::new(false),
        }
    }

    /// Mirrors the live replica count of (model, stage) into `gauge` from now on.
    pub(crate) fn track_live(&self, model: &str, stage: Stage, gauge: IntGauge) {
        let mut state = self.lock();
        if let Some(s) = state.stages.get_mut(&key(model, stage)) {
            gauge.set(i64::try_from(s.replicas.len()).unwrap_or(i64::MAX));
            s.live = Some(gauge);
        }
    }

    /// Mirrors readiness into `gauge` (1 ready, 0 not) from now on.
    pub(crate) fn track_ready(&self, gauge: IntGauge) {
        let mut state = self.lock();
        gauge.set(i64::from(state.ready()));
        state.ready_gauge = Some(gauge);
    }

    /// Whether every served (model, stage) has at least one live replica.
    pub fn is_ready(&self) -> bool {
        *self.ready.borrow()
    }

    /// A receiver of [`Self::is_ready`], updated on every replica change.
    pub fn watch_ready(&self) -> watch::Receiver<bool> {
        self.ready.subscribe()
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave the counts half-updated in a way that
        // matters more than stopping the router, so a poisoned lock is used as is.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Handles a Put of liveliness key `key`; returns whether a replica was added.
    pub fn on_put(&self, key: &str) -> bool {
        let token = match WorkerToken::parse(key) {
            Ok(token) => token,
            Err(err) => {
                tracing::warn!(%key, %err, "ignoring malformed worker token");
                return false;
            }
        };
        if token.fleet != self.fleet {
            return false;
        }
        let Ok(stage_key) = token.stage_key() else {
            return false;
        };
        let mut state = self.lock();
        let id = state.next_id;
        let skey = StageKey {
            model: token.model.clone(),
            stage: token.stage,
        };
        let Some(stage) = state.stages.get_mut(&skey) else {
            tracing::debug!(%key, "ignoring a worker of a model or stage this router does not serve");
            return false;
        };
        if stage.replicas.iter().any(|r| r.liveliness_key == key) {
            return false;
        }
        tracing::info!(
            model = %token.model, stage = %token.stage, worker = %token.worker_id,
            capacity = token.capacity, "replica up"
        );
        stage.replicas.push(Replica {
            load: ReplicaLoad {
                id,
                capacity: token.capacity as usize,
                outstanding: 0,
                batches: 0,
                last_chosen: 0,
            },
            token,
            liveliness_key: key.to_owned(),
            stage_key,
            gone: watch::Sender::new(false),
            resting_until: None,
            next_rest: FIRST_REST,
        });
        state.next_id += 1;
        state.publish(&skey, &self.ready, None);
        true
    }

    /// Handles a Delete of liveliness key `key`: removes the replica and signals its leases.
    pub fn on_delete(&self, key: &str) -> bool {
        let mut state = self.lock();
        let mut removed = None;
        for (skey, stage) in state.stages.iter_mut() {
            if let Some(pos) = stage.replicas.iter().position(|r| r.liveliness_key == key) {
                removed = Some((skey.clone(), stage.replicas.swap_remove(pos)));
                break;
            }
        }
        let Some((skey, replica)) = removed else {
            return false;
        };
        tracing::info!(
            model = %replica.token.model, stage = %replica.token.stage,
            worker = %replica.token.worker_id,
            in_flight = replica.load.batches, "replica down"
        );
        state.publish(&skey, &self.ready, Some(&replica.gone));
        true
    }

    /// Live replicas of (model, stage).
    pub fn count(&self, model: &str, stage: Stage) -> usize {
        let state = self.lock();
        state
            .stages
            .get(&key(model, stage))
            .map_or(0, |s| s.replicas.len())
    }

    /// A receiver of the live replica count of (model, stage), or `None` if it is not served.
    pub fn watch_count(&self, model: &str, stage: Stage) -> Option<watch::Receiver<usize>> {
        let state = self.lock();
        state
            .stages
            .get(&key(model, stage))
            .map(|s| s.count.subscribe())
    }

    /// The free capacity of the replica [`Self::try_lease`] would choose now (0 when all are
    /// full), or `None` when the stage has no live replica.
    pub fn room(&self, model: &str, stage: Stage) -> Option<usize> {
        let state = self.lock();
        let stages = state.stages.get(&key(model, stage))?;
        if stages.replicas.is_empty() {
            return None;
        }
        let (loads, resting) = (stages.loads(), stages.resting(Instant::now()));
        let rules = ChoiceRules {
            need_room: true,
            min_capacity: 1,
            exclude: &[],
            resting: &resting,
        };
        Some(choose(&loads, rules).map_or(0, |i| loads[i].capacity - loads[i].outstanding))
    }

    /// Reserves room for up to `max_items` items on the best replica with room.
    pub fn try_lease(
        self: &Arc<Self>,
        model: &str,
        stage: Stage,
        max_items: usize,
    ) -> LeaseOutcome {
        let skey = key(model, stage);
        let mut state = self.lock();
        state.choices += 1;
        let choice = state.choices;
        let Some(stages) = state.stages.get_mut(&skey) else {
            return LeaseOutcome::NoReplicas;
        };
        if stages.replicas.is_empty() {
            return LeaseOutcome::NoReplicas;
        }
        let (loads, resting) = (stages.loads(), stages.resting(Instant::now()));
        let rules = ChoiceRules {
            need_room: true,
            min_capacity: 1,
            exclude: &[],
            resting: &resting,
        };
        let Some(i) = choose(&loads, rules) else {
            return LeaseOutcome::AllBusy;
        };
        let replica = &mut stages.replicas[i];
        let items = (replica.load.capacity - replica.load.outstanding).min(max_items.max(1));
        LeaseOutcome::Leased(self.take(skey, replica, items, choice))
    }

    /// A replica not in `exclude` whose capacity holds `items`, ignoring room.
    pub fn retry_lease(
        self: &Arc<Self>,
        model: &str,
        stage: Stage,
        exclude: &[ReplicaId],
        items: usize,
    ) -> RetryOutcome {
        let skey = key(model, stage);
        let mut state = self.lock();
        state.choices += 1;
        let choice = state.choices;
        let Some(stages) = state.stages.get_mut(&skey) else {
            return RetryOutcome::NoReplicas;
        };
        if stages.replicas.is_empty() {
            return RetryOutcome::NoReplicas;
        }
        let loads = stages.loads();
        let rules = ChoiceRules {
            need_room: false,
            min_capacity: items,
            exclude,
            resting: &[],
        };
        match choose(&loads, rules) {
            Some(i) => {
                let replica = &mut stages.replicas[i];
                RetryOutcome::Leased(self.take(skey, replica, items, choice))
            }
            None if loads.iter().any(|l| !exclude.contains(&l.id)) => RetryOutcome::TooBig,
            None => RetryOutcome::NoneUntried,
        }
    }

    fn take(
        self: &Arc<Self>,
        skey: StageKey,
        replica: &mut Replica,
        items: usize,
        choice: u64,
    ) -> Lease {
        replica.load.outstanding += items;
        replica.load.batches += 1;
        replica.load.last_chosen = choice;
        Lease {
            set: Arc::clone(self),
            key: skey,
            id: replica.load.id,
            computed: false,
            items,
            capacity: replica.load.capacity,
            worker_id: replica.token.worker_id.clone(),
            stage_key: replica.stage_key.clone(),
            gone: replica.gone.subscribe(),
        }
    }

    /// Gives back `items` items and `batches` batches of a lease; a returning batch ends the
    /// replica's rest, and one it computed also resets the length of the next.
    fn release(
        &self,
        skey: &StageKey,
        id: ReplicaId,
        items: usize,
        batches: usize,
        computed: bool,
    ) {
        let mut state = self.lock();
        let Some(stage) = state.stages.get_mut(skey) else {
            return;
        };
        if let Some(replica) = stage.replicas.iter_mut().find(|r| r.load.id == id) {
            replica.load.outstanding = replica.load.outstanding.saturating_sub(items);
            replica.load.batches = replica.load.batches.saturating_sub(batches);
            if batches > 0 {
                replica.resting_until = None;
            }
            if computed {
                replica.next_rest = FIRST_REST;
            }
        }
        stage.wake.notify_one();
    }

    /// Records that replica `id` of (model, stage) refused a batch as overloaded: it rests, and
    /// the rest after its next refusal is twice as long (up to [`LONGEST_REST`]). Returns how
    /// long it rests, after which the stage's batcher must look again (nothing else wakes it
    /// when no batch of this router is at that replica); `None` if the replica is gone.
    pub fn refused(&self, model: &str, stage: Stage, id: ReplicaId) -> Option<Duration> {
        let mut state = self.lock();
        let replica = state
            .stages
            .get_mut(&key(model, stage))?
            .replicas
            .iter_mut()
            .find(|r| r.load.id == id)?;
        let rest = replica.next_rest;
        replica.resting_until = Some(Instant::now() + rest);
        replica.next_rest = (rest * 2).min(LONGEST_REST);
        Some(rest)
    }

    /// The loads of (model, stage)'s replicas, for tests and diagnostics.
    pub fn loads(&self, model: &str, stage: Stage) -> Vec<(String, ReplicaLoad)> {
        let state = self.lock();
        state
            .stages
            .get(&key(model, stage))
            .map_or_else(Vec::new, |s| {
                s.replicas
                    .iter()
                    .map(|r| (r.token.worker_id.clone(), r.load))
                    .collect()
            })
    }
}

fn key(model: &str, stage: Stage) -> StageKey {
    StageKey {
        model: model.to_owned(),
        stage,
    }
}

/// A reservation of one replica for one batch; released (and the stage's batcher woken) on drop.
pub struct Lease {
    set: Arc<ReplicaSet>,
    key: StageKey,
    id: ReplicaId,
    /// The replica computed the batch (see [`Lease::computed`]).
    computed: bool,
    items: usize,
    capacity: usize,
    worker_id: String,
    stage_key: String,
    gone: watch::Receiver<bool>,
}

impl Lease {
    /// The replica incarnation.
    pub fn replica(&self) -> ReplicaId {
        self.id
    }

    /// Items reserved.
    pub fn items(&self) -> usize {
        self.items
    }

    /// The replica's capacity.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The worker's id.
    pub fn worker_id(&self) -> &str {
        &self.worker_id
    }

    /// The worker's batch queryable.
    pub fn stage_key(&self) -> &str {
        &self.stage_key
    }

    /// Lowers the reservation to `items` (the batch actually formed), giving the rest back.
    pub fn shrink_to(&mut self, items: usize) {
        if items < self.items {
            self.set
                .release(&self.key, self.id, self.items - items, 0, false);
            self.items = items;
        }
    }

    /// Marks the batch as computed by the replica (a good reply came): when the lease is
    /// released, the replica's next rest starts over from [`FIRST_REST`].
    pub fn computed(&mut self) {
        self.computed = true;
    }

    /// Resolves once the replica's liveliness token is gone.
    pub async fn gone(&mut self) {
        // An error means the replica entry (and its sender) was dropped: gone as well.
        let _ = self.gone.wait_for(|gone| *gone).await;
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        self.set
            .release(&self.key, self.id, self.items, 1, self.computed);
    }
}

/// Feeds liveliness events into `set` until `shutdown` turns true or the subscriber closes.
pub(crate) async fn watch_workers(
    subscriber: zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    set: Arc<ReplicaSet>,
    mut shutdown: watch::Receiver<bool>,
) {
    loop {
        tokio::select! {
            sample = subscriber.recv_async() => {
                let Ok(sample) = sample else { break };
                let key = sample.key_expr().as_str();
                match sample.kind() {
                    SampleKind::Put => set.on_put(key),
                    SampleKind::Delete => set.on_delete(key),
                };
            }
            _ = shutdown.wait_for(|s| *s) => break,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(id: ReplicaId, capacity: usize, outstanding: usize, last_chosen: u64) -> ReplicaLoad {
        ReplicaLoad {
            id,
            capacity,
            outstanding,
            batches: usize::from(outstanding > 0),
            last_chosen,
        }
    }

    const ANY: ChoiceRules<'static> = ChoiceRules {
        need_room: true,
        min_capacity: 1,
        exclude: &[],
        resting: &[],
    };

    #[test]
    fn the_replica_with_least_outstanding_work_is_chosen() {
        let loads = [load(0, 8, 5, 0), load(1, 8, 2, 0), load(2, 8, 3, 0)];
        assert_eq!(choose(&loads, ANY), Some(1));
    }

    #[test]
    fn full_replicas_are_skipped_unless_room_is_not_needed() {
        let loads = [load(0, 4, 4, 0), load(1, 2, 2, 0)];
        assert_eq!(choose(&loads, ANY), None);
        let retry = ChoiceRules {
            need_room: false,
            min_capacity: 3,
            ..ANY
        };
        assert_eq!(choose(&loads, retry), Some(0));
    }

    #[test]
    fn idle_replicas_take_turns_and_excluded_ones_are_never_chosen() {
        let loads = [load(0, 8, 0, 5), load(1, 8, 0, 3)];
        assert_eq!(choose(&loads, ANY), Some(1));
        let rules = ChoiceRules {
            exclude: &[1],
            ..ANY
        };
        assert_eq!(choose(&loads, rules), Some(0));
        let rules = ChoiceRules {
            exclude: &[0, 1],
            ..ANY
        };
        assert_eq!(choose(&loads, rules), None);
    }

    #[test]
    fn resting_replicas_have_no_room_but_can_take_retries() {
        let loads = [load(0, 8, 0, 0), load(1, 8, 6, 0)];
        let rules = ChoiceRules {
            resting: &[0],
            ..ANY
        };
        assert_eq!(
            choose(&loads, rules),
            Some(1),
            "the busier one, which has room"
        );
        assert_eq!(choose(&loads[..1], rules), None);
        let retry = ChoiceRules {
            need_room: false,
            ..rules
        };
        assert_eq!(choose(&loads, retry), Some(0));
    }

    #[test]
    fn refusals_rest_a_replica_longer_each_time_until_it_computes_a_batch() {
        let (set, _) = set();
        set.on_put(&token("a", 4));
        let id = set.loads("m", Stage::Flow)[0].1.id;
        let rests: Vec<_> = (0..8)
            .map(|_| set.refused("m", Stage::Flow, id).unwrap())
            .collect();
        let ms: Vec<u128> = rests.iter().map(Duration::as_millis).collect();
        assert_eq!(ms, [5, 10, 20, 40, 80, 160, 320, 320]);
        assert_eq!(set.room("m", Stage::Flow), Some(0));
        assert!(matches!(
            set.try_lease("m", Stage::Flow, 1),
            LeaseOutcome::AllBusy
        ));
        // A retry may still go there (it ignores room); its batch returning ends the rest...
        let RetryOutcome::Leased(lease) = set.retry_lease("m", Stage::Flow, &[], 1) else {
            panic!("a retry ignores the rest")
        };
        drop(lease);
        assert_eq!(set.room("m", Stage::Flow), Some(4));
        // ...but only a computed batch makes the next rest short again.
        assert_eq!(set.refused("m", Stage::Flow, id).unwrap(), LONGEST_REST);
        let RetryOutcome::Leased(mut lease) = set.retry_lease("m", Stage::Flow, &[], 1) else {
            panic!("a retry ignores the rest")
        };
        lease.computed();
        drop(lease);
        assert_eq!(set.refused("m", Stage::Flow, id).unwrap(), FIRST_REST);
        // A rest also ends by itself.
        assert_eq!(set.room("m", Stage::Flow), Some(0));
        std::thread::sleep(FIRST_REST + Duration::from_millis(5));
        assert_eq!(set.room("m", Stage::Flow), Some(4));
        assert!(
            set.refused("m", Stage::Flow, id + 1).is_none(),
            "no such replica"
        );
    }

    fn set() -> (Arc<ReplicaSet>, Arc<Notify>) {
        let wake = Arc::new(Notify::new());
        let set = ReplicaSet::new("f", [("m".to_owned(), Stage::Flow, Arc::clone(&wake))]);
        (Arc::new(set), wake)
    }

    fn token(worker: &str, capacity: u32) -> String {
        WorkerToken::new("f", Stage::Flow, "m", worker, capacity)
            .unwrap()
            .key()
            .unwrap()
    }

    #[test]
    fn tokens_of_served_stages_add_replicas_once_and_others_are_ignored() {
        let (set, _) = set();
        assert!(set.on_put(&token("a", 4)));
        assert!(
            !set.on_put(&token("a", 4)),
            "a duplicate Put is one replica"
        );
        let llm = WorkerToken::new("f", Stage::Llm, "m", "b", 4)
            .unwrap()
            .key()
            .unwrap();
        let other_fleet = WorkerToken::new("g", Stage::Flow, "m", "c", 4)
            .unwrap()
            .key()
            .unwrap();
        assert!(!set.on_put(&llm));
        assert!(!set.on_put(&other_fleet));
        assert!(!set.on_put("vla/f/live/worker/flow/m/x"));
        assert_eq!(set.count("m", Stage::Flow), 1);
        assert_eq!(*set.watch_count("m", Stage::Flow).unwrap().borrow(), 1);
        assert!(set.on_delete(&token("a", 4)));
        assert_eq!(set.count("m", Stage::Flow), 0);
    }

    #[test]
    fn leases_spread_over_replicas_and_release_their_load_on_drop() {
        let (set, _) = set();
        set.on_put(&token("a", 4));
        set.on_put(&token("b", 4));
        let LeaseOutcome::Leased(mut first) = set.try_lease("m", Stage::Flow, 8) else {
            panic!("expected a lease")
        };
        assert_eq!(first.items(), 4);
        first.shrink_to(3);
        let LeaseOutcome::Leased(second) = set.try_lease("m", Stage::Flow, 8) else {
            panic!("expected a lease")
        };
        assert_ne!(first.worker_id(), second.worker_id());
        let LeaseOutcome::Leased(third) = set.try_lease("m", Stage::Flow, 8) else {
            panic!("the first replica still has room for one")
        };
        assert_eq!((third.worker_id(), third.items()), (first.worker_id(), 1));
        assert!(matches!(
            set.try_lease("m", Stage::Flow, 8),
            LeaseOutcome::AllBusy
        ));
        drop(second);
        let loads = set.loads("m", Stage::Flow);
        let total: usize = loads.iter().map(|(_, l)| l.outstanding).sum();
        assert_eq!(total, 4);
        drop((first, third));
        assert!(set
            .loads("m", Stage::Flow)
            .iter()
            .all(|(_, l)| l.outstanding == 0 && l.batches == 0));
    }

    #[test]
    fn ready_means_every_served_stage_has_a_replica_and_the_gauges_follow() {
        let wake = Arc::new(Notify::new());
        let set = ReplicaSet::new(
            "f",
            [
                ("m".to_owned(), Stage::Llm, Arc::clone(&wake)),
                ("m".to_owned(), Stage::Flow, Arc::clone(&wake)),
            ],
        );
        let live = IntGauge::new("live", "l").unwrap();
        let ready = IntGauge::new("ready", "r").unwrap();
        set.track_live("m", Stage::Flow, live.clone());
        set.track_ready(ready.clone());
        let llm = WorkerToken::new("f", Stage::Llm, "m", "l", 4)
            .unwrap()
            .key()
            .unwrap();
        assert!(!set.is_ready());
        set.on_put(&token("a", 4));
        assert_eq!((live.get(), ready.get(), set.is_ready()), (1, 0, false));
        set.on_put(&llm);
        assert_eq!((ready.get(), set.is_ready()), (1, true));
        set.on_put(&token("b", 4));
        set.on_delete(&token("a", 4));
        assert_eq!((live.get(), ready.get()), (1, 1));
        set.on_delete(&token("b", 4));
        assert_eq!((live.get(), ready.get(), set.is_ready()), (0, 0, false));
    }

    #[tokio::test]
    async fn deleting_a_replica_signals_its_leases_and_retries_avoid_it() {
        let (set, wake) = set();
        set.on_put(&token("a", 4));
        set.on_put(&token("b", 2));
        let LeaseOutcome::Leased(mut lease) = set.try_lease("m", Stage::Flow, 4) else {
            panic!("expected a lease")
        };
        let failed = lease.replica();
        let worker = lease.worker_id().to_owned();
        let capacity = lease.capacity() as u32;
        assert!(set.on_delete(&token(&worker, capacity)));
        tokio::time::timeout(std::time::Duration::from_secs(1), lease.gone())
            .await
            .expect("the lease learns its replica is gone");
        tokio::time::timeout(std::time::Duration::from_secs(1), wake.notified())
            .await
            .expect("the batcher is woken");
        let other = if worker == "a" { ("b", 2) } else { ("a", 4) };
        match set.retry_lease("m", Stage::Flow, &[failed], other.1) {
            RetryOutcome::Leased(retry) => assert_eq!(retry.worker_id(), other.0),
            _ => panic!("expected a retry lease on {}", other.0),
        }
        assert!(matches!(
            set.retry_lease("m", Stage::Flow, &[failed], 5),
            RetryOutcome::TooBig
        ));
        let remaining = set.loads("m", Stage::Flow)[0].1.id;
        assert!(matches!(
            set.retry_lease("m", Stage::Flow, &[failed, remaining], 1),
            RetryOutcome::NoneUntried
        ));
        drop(lease);
        set.on_delete(&token(other.0, other.1 as u32));
        assert!(matches!(
            set.try_lease("m", Stage::Flow, 1),
            LeaseOutcome::NoReplicas
        ));
    }
}

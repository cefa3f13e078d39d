//! A team of threads that runs one job together, each member on its own share of every product
//! (tensor parallelism, as Megatron-LM splits a transformer block across GPUs).
//!
//! The flow head runs 24 layers × 8 steps of products with only 15 rows per request, so its
//! weights (0.6 GB in bf16) stream from memory on every step. Splitting each product's columns
//! over the rayon pool costs a dozen fork-joins per layer, each waking the other core from its
//! futex sleep; giving each thread its own requests instead makes every thread stream every
//! weight. A team does neither: each member holds a slice of every weight (whole attention heads
//! and MLP columns, [`crate::layers::Linear::select`]), so each weight byte is read once per step
//! by one core, and the members meet only where a block's partial results are summed, twice per
//! layer, at a [`Member::sync`] that spins briefly before it sleeps. The bf16 head at batch 1
//! took 211–222 ms this way against 275–283 ms with every product split over the pool.
//!
//! The exchange of partial sums (each member reads the others' from their cores' caches) costs
//! what the single weight stream saves once a batch has a few hundred rows (the flow head at
//! batch 16: 1.02 s as a team against 0.97–1.01 s as groups), so large batches are instead cut
//! into one group of requests per thread ([`run_groups`]), each sampled start to finish on its
//! own thread with no synchronisation at all, and each streaming every weight itself.
//!
//! Members and groups run on their own threads inside one-thread rayon pools, so the kernels
//! see one thread and take their serial path.

use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use crate::{Result, RuntimeError};

/// The one-thread pools, one per member or group index, created on first use and kept for the
/// process, behind the lock that lets one team or set of groups use them at a time: two teams
/// sharing the pools could each hold one pool while waiting at a barrier for a member queued
/// behind the other (which is how concurrent tests first found it), and on a machine with a
/// core per pool two at once would only take turns on the cores anyway.
fn serial_pools(count: usize) -> MutexGuard<'static, Vec<Arc<rayon::ThreadPool>>> {
    static POOLS: OnceLock<Mutex<Vec<Arc<rayon::ThreadPool>>>> = OnceLock::new();
    let mut pools = lock(POOLS.get_or_init(|| Mutex::new(Vec::new())));
    while pools.len() < count {
        let index = pools.len();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(move |_| format!("vla-team-{index}"))
            .build()
            .map(Arc::new);
        match pool {
            Ok(pool) => pools.push(pool),
            // Only a failed thread spawn gets here; the caller reports it.
            Err(_) => break,
        }
    }
    pools
}

/// Locks `m`, also after a panic elsewhere: every value behind these locks is rewritten in full
/// before it is read again.
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// How long a member spins at [`Member::sync`] before it sleeps: the members run the same work,
/// so the other usually arrives within microseconds; when the machine is oversubscribed (tests
/// in parallel) spinning longer would only take the core from the member being waited for.
const SPIN: Duration = Duration::from_micros(50);

/// A reusable barrier for the members of one team.
struct Barrier {
    members: usize,
    arrived: AtomicUsize,
    generation: AtomicUsize,
    /// Set when a member panicked: the others would otherwise wait for it forever.
    broken: AtomicBool,
    sleep: Mutex<()>,
    wake: Condvar,
}

impl Barrier {
    fn new(members: usize) -> Self {
        Barrier {
            members,
            arrived: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
            broken: AtomicBool::new(false),
            sleep: Mutex::new(()),
            wake: Condvar::new(),
        }
    }

    fn wait(&self) {
        let generation = self.generation.load(Ordering::Acquire);
        if self.arrived.fetch_add(1, Ordering::AcqRel) + 1 == self.members {
            // The last to arrive opens the next round; nobody can arrive at it before seeing the
            // new generation, which is published after the count is reset.
            self.arrived.store(0, Ordering::Relaxed);
            let _held = lock(&self.sleep);
            self.generation.store(generation + 1, Ordering::Release);
            self.wake.notify_all();
            return;
        }
        let passed = || self.generation.load(Ordering::Acquire) != generation;
        let start = Instant::now();
        let mut spins = 0u32;
        while !passed() {
            self.check();
            std::hint::spin_loop();
            spins += 1;
            if spins.is_multiple_of(64) && start.elapsed() > SPIN {
                // Checked under the lock the last member publishes under: no wake-up is lost.
                let mut held = lock(&self.sleep);
                while !passed() {
                    self.check();
                    held = self.wake.wait(held).unwrap_or_else(PoisonError::into_inner);
                }
                return;
            }
        }
    }

    fn check(&self) {
        if self.broken.load(Ordering::Acquire) {
            panic!("another member of the team panicked");
        }
    }

    fn break_up(&self) {
        self.broken.store(true, Ordering::Release);
        let _held = lock(&self.sleep);
        self.wake.notify_all();
    }
}

/// One member of a running team: which share is its own, and the meeting point.
pub(crate) struct Member<'a> {
    index: usize,
    barrier: &'a Barrier,
}

impl Member<'_> {
    /// This member's index, `0..members`.
    pub(crate) fn index(&self) -> usize {
        self.index
    }

    /// Waits until every member has called `sync` as often as this one; what each wrote before
    /// is then visible to all.
    pub(crate) fn sync(&self) {
        if self.barrier.members > 1 {
            self.barrier.wait();
        }
    }
}

/// Breaks the barrier when a member unwinds, so the others stop waiting and unwind too.
struct BreakOnPanic<'a>(&'a Barrier);

impl Drop for BreakOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.break_up();
        }
    }
}

/// Runs `work` once per member of a team of `members`, all at the same time, each on its own
/// thread with a one-thread rayon context, and returns the results in member order. A team of
/// one runs on the calling thread. A panic in any member is re-raised here.
pub(crate) fn run_team<T: Send>(
    members: usize,
    work: impl Fn(&Member) -> T + Sync,
) -> Result<Vec<T>> {
    let members = members.max(1);
    let barrier = Barrier::new(members);
    if members == 1 {
        return Ok(vec![work(&Member {
            index: 0,
            barrier: &barrier,
        })]);
    }
    let (work, barrier) = (&work, &barrier);
    on_serial_threads(members, |index| {
        let _guard = BreakOnPanic(barrier);
        work(&Member { index, barrier })
    })
}

/// `total` cut into `parts` contiguous ranges whose lengths differ by at most `granule`, each but
/// the last a multiple of `granule` (empty ranges where there are fewer granules than parts).
pub(crate) fn balanced_ranges(total: usize, parts: usize, granule: usize) -> Vec<Range<usize>> {
    let units = total.div_ceil(granule);
    let (base, extra) = (units / parts, units % parts);
    let mut start = 0;
    (0..parts)
        .map(|p| {
            let end = ((start / granule + base + usize::from(p < extra)) * granule).min(total);
            let range = start..end;
            start = end;
            range
        })
        .collect()
}

/// Contiguous, balanced ranges covering `0..items`, at most `groups` of them, none empty.
fn split(items: usize, groups: usize) -> Vec<Range<usize>> {
    balanced_ranges(items, groups.clamp(1, items.max(1)), 1)
}

/// Runs `work` over `0..items` cut into `groups` contiguous groups (fewer when there are fewer
/// items), each on its own thread with a one-thread rayon context, and returns the results in
/// group order. A single group runs on the calling thread.
pub(crate) fn run_groups<T: Send>(
    items: usize,
    groups: usize,
    work: impl Fn(Range<usize>) -> T + Sync,
) -> Result<Vec<T>> {
    let ranges = split(items, groups);
    if ranges.len() <= 1 {
        return Ok(vec![work(0..items)]);
    }
    let work = &work;
    on_serial_threads(ranges.len(), |index| work(ranges[index].clone()))
}

/// `work(i)` for `i in 0..threads`, each on its own thread installed in the one-thread pool `i`.
fn on_serial_threads<T: Send>(threads: usize, work: impl Fn(usize) -> T + Sync) -> Result<Vec<T>> {
    // Held until every thread has finished (see `serial_pools`).
    let pools = serial_pools(threads);
    if pools.len() < threads {
        return Err(RuntimeError::config(
            "threads",
            format!("could start only {} of {threads} threads", pools.len()),
        ));
    }
    let work = &work;
    // Plain threads wait for the pools: a rayon worker waiting in `install` keeps looking for
    // work in its own pool, which on a two-core machine takes the core from the thread it waits on.
    Ok(std::thread::scope(|scope| {
        let handles: Vec<_> = pools[..threads]
            .iter()
            .enumerate()
            .map(|(index, pool)| scope.spawn(move || pool.install(|| work(index))))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect()
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_contiguous_balanced_and_never_empty() {
        assert_eq!(split(16, 2), vec![0..8, 8..16]);
        assert_eq!(split(5, 3), vec![0..2, 2..4, 4..5]);
        assert_eq!(split(2, 8), vec![0..1, 1..2]);
        assert_eq!(split(1, 4), vec![0..1]);
        assert_eq!(split(0, 4), vec![0..0]);
    }

    #[test]
    fn balanced_ranges_are_contiguous_and_on_the_granule() {
        assert_eq!(balanced_ranges(2816, 2, 32), vec![0..1408, 1408..2816]);
        assert_eq!(balanced_ranges(100, 3, 32), vec![0..64, 64..96, 96..100]);
        assert_eq!(balanced_ranges(5, 1, 32), vec![0..5]);
        assert_eq!(balanced_ranges(3, 3, 1), vec![0..1, 1..2, 2..3]);
    }

    #[test]
    fn every_group_runs_on_its_own_one_thread_pool_and_results_keep_their_order() {
        let results = run_groups(7, 3, |range| {
            let name = std::thread::current().name().map(str::to_owned);
            (range, rayon::current_num_threads(), name)
        })
        .unwrap();
        let ranges: Vec<_> = results.iter().map(|r| r.0.clone()).collect();
        assert_eq!(ranges, vec![0..3, 3..5, 5..7]);
        for (g, (_, threads, name)) in results.iter().enumerate() {
            assert_eq!(*threads, 1, "group {g} sees a one-thread pool");
            assert_eq!(name.as_deref(), Some(format!("vla-team-{g}").as_str()));
        }
        let caller = std::thread::current().id();
        let alone = run_groups(5, 1, |_| std::thread::current().id()).unwrap();
        assert_eq!(alone, vec![caller], "one group runs on the caller");
    }

    #[test]
    fn members_run_at_once_on_one_thread_pools_and_see_each_others_writes_after_sync() {
        let slots: Vec<Mutex<usize>> = (0..3).map(|_| Mutex::new(0)).collect();
        let results = run_team(3, |member| {
            let mut seen = Vec::new();
            for round in 1..=50 {
                *lock(&slots[member.index()]) = round * 10 + member.index();
                member.sync();
                // Every member wrote this round's value before anyone passed the barrier.
                let sum: usize = slots.iter().map(|s| *lock(s)).sum();
                seen.push(sum);
                member.sync();
            }
            let name = std::thread::current().name().map(str::to_owned);
            (seen, rayon::current_num_threads(), name)
        })
        .unwrap();
        assert_eq!(results.len(), 3);
        for (index, (seen, threads, name)) in results.iter().enumerate() {
            let want: Vec<usize> = (1..=50).map(|r| 3 * r * 10 + 3).collect();
            assert_eq!(seen, &want, "member {index}");
            assert_eq!(*threads, 1, "member {index} sees a one-thread pool");
            assert_eq!(name.as_deref(), Some(format!("vla-team-{index}").as_str()));
        }
    }

    #[test]
    fn a_member_that_panics_releases_the_others_and_the_panic_reaches_the_caller() {
        let outcome = std::panic::catch_unwind(|| {
            run_team(2, |member| {
                if member.index() == 1 {
                    panic!("member one fails");
                }
                // Would wait forever for member one without the broken barrier.
                member.sync();
                member.sync();
            })
        });
        let panic = outcome.expect_err("the panic is re-raised");
        let message = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        assert!(
            message.contains("member one fails") || message.contains("panicked"),
            "{message}"
        );
    }

    #[test]
    fn a_team_of_one_runs_on_the_caller() {
        let caller = std::thread::current().id();
        let ids = run_team(1, |member| {
            member.sync();
            std::thread::current().id()
        })
        .unwrap();
        assert_eq!(ids, vec![caller]);
    }
}

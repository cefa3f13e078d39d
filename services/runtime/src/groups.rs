//! Data parallelism across the requests of a batch, for stages whose products have few rows.
//!
//! The flow head runs 24 layers × 8 steps of products with only 15 rows per request. Splitting
//! each product's columns over the rayon pool (what the kernels do on their own) costs about a
//! dozen fork-joins per layer, each waking the other core from its futex sleep, and every
//! elementwise step is one more. Requests are independent, so a batch can instead be cut into one
//! contiguous group per thread, each run start to finish on its own thread with no
//! synchronisation at all. Every group reads every weight, but the groups run the same layers
//! at the same pace and the reads largely hit what another core just fetched: the bf16 flow head
//! at batch 2 split one request per core took 348 ms against 336 with both cores sharing each
//! product, where twice the memory traffic would have cost far more. Batches of 4 and 16 were
//! 11% and 14% faster split; the flow head says where splitting does not pay.
//!
//! Inside a group every product and elementwise step runs on that group's single thread: each
//! group is installed in its own one-thread rayon pool, so the kernels see one thread and take
//! their serial path. Results are bit-identical to any other split, because every row of every
//! product and every sequence's attention is computed the same way whatever else is in the batch
//! (the property the runtime's batching tests check).

use std::ops::Range;
use std::sync::{Arc, Mutex, OnceLock};

/// One-thread pools, one per group index, created on first use and kept for the process.
fn serial_pools(count: usize) -> Vec<Arc<rayon::ThreadPool>> {
    static POOLS: OnceLock<Mutex<Vec<Arc<rayon::ThreadPool>>>> = OnceLock::new();
    let mut pools = POOLS
        .get_or_init(|| Mutex::new(Vec::new()))
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    while pools.len() < count {
        let index = pools.len();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(move |_| format!("vla-group-{index}"))
            .build()
            // Only a failed thread spawn gets here; the caller falls back to one group.
            .map(Arc::new);
        match pool {
            Ok(pool) => pools.push(pool),
            Err(_) => break,
        }
    }
    pools.iter().take(count).cloned().collect()
}

/// Contiguous, balanced ranges covering `0..items`, at most `groups` of them, none empty.
pub(crate) fn split(items: usize, groups: usize) -> Vec<Range<usize>> {
    let groups = groups.clamp(1, items.max(1));
    let (base, extra) = (items / groups, items % groups);
    let mut start = 0;
    (0..groups)
        .map(|g| {
            let len = base + usize::from(g < extra);
            let range = start..start + len;
            start += len;
            range
        })
        .collect()
}

/// Runs `work` over `0..items` cut into one group per thread of the current rayon pool (fewer
/// where a group would get less than `min_per_group` items), each group on its own thread with a
/// one-thread rayon context, and returns the results in group order. With a single group,
/// `work(0..items)` runs here, on the caller's pool.
pub(crate) fn run_groups<T: Send>(
    items: usize,
    min_per_group: usize,
    work: impl Fn(Range<usize>) -> T + Sync,
) -> Vec<T> {
    let groups = rayon::current_num_threads().min(items / min_per_group.max(1));
    let ranges = split(items, groups);
    if ranges.len() <= 1 {
        return vec![work(0..items)];
    }
    let pools = serial_pools(ranges.len());
    if pools.len() < ranges.len() {
        return vec![work(0..items)];
    }
    let work = &work;
    // Plain threads wait for the pools: a rayon worker waiting in `install` keeps looking for
    // work in its own pool, which on a two-core machine takes the core from the group it waits on.
    std::thread::scope(|scope| {
        let handles: Vec<_> = ranges
            .into_iter()
            .zip(&pools)
            .map(|(range, pool)| scope.spawn(move || pool.install(|| work(range))))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect()
    })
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
    fn every_group_runs_alone_on_its_own_thread_and_results_keep_their_order() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let results = pool.install(|| {
            run_groups(7, 2, |range| {
                let names = std::thread::current().name().map(str::to_owned);
                (range, rayon::current_num_threads(), names)
            })
        });
        let ranges: Vec<_> = results.iter().map(|r| r.0.clone()).collect();
        assert_eq!(ranges, vec![0..3, 3..5, 5..7]);
        // At least three items per group: two groups.
        let sizes = pool.install(|| run_groups(7, 3, |range| range.len()));
        assert_eq!(sizes, vec![4, 3]);
        let alone = pool.install(|| run_groups(5, 3, |_| rayon::current_num_threads()));
        assert_eq!(alone, vec![3], "one group runs on the caller's pool");
        for (g, (_, threads, name)) in results.iter().enumerate() {
            assert_eq!(*threads, 1, "group {g} sees a one-thread pool");
            assert_eq!(name.as_deref(), Some(format!("vla-group-{g}").as_str()));
        }
    }
}

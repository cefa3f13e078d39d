//! The bounded, deadline-aware queue in front of each stage: pure state, no I/O, no async.
//!
//! Owns admission (DESIGN.md §3: "admits it against a bounded queue and the request's deadline")
//! and the order in which queued work leaves for a batch. What comes in: an item, its deadline and
//! the current time. What goes out: either the item back to the caller ([`Rejected`], with the
//! reason), or later, a batch of still-live items in arrival order ([`AdmissionQueue::pop_batch`])
//! plus the items whose deadline passed while they waited.
//!
//! Rules:
//! - an item whose deadline is already past is refused ([`Rejection::Expired`]), never queued;
//! - a full queue first drops its own expired entries, then refuses ([`Rejection::Full`]): a full
//!   queue answers at once so the robot can back off (`overloaded`), it never blocks the caller;
//! - batches leave oldest first (FIFO); expired entries are skipped, never handed out, so work
//!   whose deadline passed in the queue is never computed;
//! - a batch stays within an item count and a byte budget (so a batch of large image requests
//!   still fits one frame), but always takes at least one item when any is live.
//!
//! FIFO rather than earliest-deadline-first: robots of one fleet send similar budgets, so arrival
//! order is deadline order in practice, and FIFO cannot starve a robot that sends long budgets.
//!
//! The batcher wraps this state in a mutex and a wake-up (`batcher`); the tests below
//! drive it directly.

use std::collections::VecDeque;
use std::time::Instant;

/// Why [`AdmissionQueue::push`] refused an item.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// The queue holds `capacity` live items already.
    Full {
        /// The queue's capacity.
        capacity: usize,
    },
    /// The item's deadline had passed when it was offered.
    Expired,
}

/// An item the queue refused, handed back with the reason.
#[derive(Debug)]
pub struct Rejected<T> {
    /// The refused item, returned untouched so the caller can answer it.
    pub item: T,
    /// Why it was refused.
    pub reason: Rejection,
}

/// An item waiting in (or just taken from) the queue, with its timing.
#[derive(Debug)]
pub struct Queued<T> {
    /// The item.
    pub item: T,
    /// When it entered the queue.
    pub enqueued: Instant,
    /// When its answer is due.
    pub deadline: Instant,
}

/// What one [`AdmissionQueue::pop_batch`] took out of the queue.
#[derive(Debug)]
pub struct Popped<T> {
    /// Live items for the batch, oldest first.
    pub batch: Vec<Queued<T>>,
    /// Items whose deadline passed while they waited (answered elsewhere; never computed).
    pub expired: Vec<Queued<T>>,
}

/// Limits of one batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchLimits {
    /// Most items.
    pub max_items: usize,
    /// Most bytes (by the caller's cost function); one item is taken even if it alone is over.
    pub max_bytes: usize,
}

/// A bounded FIFO of items with deadlines.
#[derive(Debug)]
pub struct AdmissionQueue<T> {
    entries: VecDeque<Queued<T>>,
    capacity: usize,
}

impl<T> AdmissionQueue<T> {
    /// An empty queue holding at most `capacity` items (at least 1).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        AdmissionQueue {
            entries: VecDeque::with_capacity(capacity),
            capacity,
        }
    }

    /// The most items the queue holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Items queued (expired ones not yet swept included).
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Offers `item`, due at `deadline`, at time `now`.
    pub fn push(&mut self, item: T, deadline: Instant, now: Instant) -> Result<(), Rejected<T>> {
        if deadline <= now {
            return Err(Rejected {
                item,
                reason: Rejection::Expired,
            });
        }
        if self.entries.len() >= self.capacity {
            self.entries.retain(|e| e.deadline > now);
        }
        if self.entries.len() >= self.capacity {
            return Err(Rejected {
                item,
                reason: Rejection::Full {
                    capacity: self.capacity,
                },
            });
        }
        self.entries.push_back(Queued {
            item,
            enqueued: now,
            deadline,
        });
        Ok(())
    }

    /// Puts already-admitted items back at the head of the queue, ahead of everything else and
    /// regardless of capacity (they were admitted once; refusing them now would turn a retry into
    /// an `overloaded`). Used when a failed batch cannot be retried in one piece.
    pub fn requeue_front(&mut self, items: Vec<Queued<T>>) {
        for entry in items.into_iter().rev() {
            self.entries.push_front(entry);
        }
    }

    /// When the oldest queued item arrived.
    pub fn oldest_enqueued(&self) -> Option<Instant> {
        self.entries.iter().map(|e| e.enqueued).min()
    }

    /// The earliest deadline among queued items.
    pub fn earliest_deadline(&self) -> Option<Instant> {
        self.entries.iter().map(|e| e.deadline).min()
    }

    /// Takes a batch of live items, oldest first, within `limits` (`cost` gives an item's bytes),
    /// and sweeps out every entry whose deadline is at or before `now`. Items that `is_live` says
    /// nobody waits for any more are dropped silently.
    pub fn pop_batch(
        &mut self,
        limits: BatchLimits,
        now: Instant,
        mut is_live: impl FnMut(&T) -> bool,
        mut cost: impl FnMut(&T) -> usize,
    ) -> Popped<T> {
        let mut out = Popped {
            batch: Vec::new(),
            expired: Vec::new(),
        };
        let mut bytes = 0usize;
        let mut kept = VecDeque::with_capacity(self.entries.len());
        let mut full = false;
        while let Some(entry) = self.entries.pop_front() {
            if entry.deadline <= now {
                out.expired.push(entry);
                continue;
            }
            if !is_live(&entry.item) {
                continue;
            }
            if full {
                kept.push_back(entry);
                continue;
            }
            let c = cost(&entry.item);
            let fits = out.batch.len() < limits.max_items
                && (out.batch.is_empty() || bytes.saturating_add(c) <= limits.max_bytes);
            if fits {
                bytes = bytes.saturating_add(c);
                out.batch.push(entry);
            } else {
                full = true;
                kept.push_back(entry);
            }
        }
        self.entries = kept;
        out
    }

    /// Empties the queue, returning every entry (for answering them all at once, for example
    /// when the stage has no replica left or the router shuts down).
    pub fn drain(&mut self) -> Vec<Queued<T>> {
        self.entries.drain(..).collect()
    }

    /// Drops entries whose deadline passed; returns them.
    pub fn sweep_expired(&mut self, now: Instant) -> Vec<Queued<T>> {
        let (live, expired): (VecDeque<_>, VecDeque<_>) =
            self.entries.drain(..).partition(|e| e.deadline > now);
        self.entries = live;
        expired.into_iter().collect()
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    const MS: Duration = Duration::from_millis(1);

    fn limits(max_items: usize) -> BatchLimits {
        BatchLimits {
            max_items,
            max_bytes: usize::MAX,
        }
    }

    fn items(popped: &Popped<u32>) -> Vec<u32> {
        popped.batch.iter().map(|e| e.item).collect()
    }

    #[test]
    fn full_queue_hands_the_request_back_with_its_capacity() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(2);
        q.push(1, now + 100 * MS, now).unwrap();
        q.push(2, now + 100 * MS, now).unwrap();
        let rejected = q.push(3, now + 100 * MS, now).unwrap_err();
        assert_eq!(rejected.item, 3);
        assert_eq!(rejected.reason, Rejection::Full { capacity: 2 });
        assert_eq!(q.len(), 2);
    }

    #[test]
    fn an_already_expired_request_is_refused_not_queued() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(4);
        let rejected = q.push(9, now, now).unwrap_err();
        assert_eq!((rejected.item, rejected.reason), (9, Rejection::Expired));
        assert!(q.is_empty());
    }

    #[test]
    fn a_full_queue_makes_room_by_dropping_its_expired_entries_first() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(2);
        q.push(1, now + 5 * MS, now).unwrap();
        q.push(2, now + 100 * MS, now).unwrap();
        let later = now + 10 * MS;
        q.push(3, later + 100 * MS, later).unwrap();
        let popped = q.pop_batch(limits(8), later, |_| true, |_| 0);
        assert_eq!(items(&popped), [2, 3]);
    }

    #[test]
    fn batches_leave_oldest_first_within_the_item_limit() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(8);
        for i in 0..5u32 {
            q.push(i, now + 100 * MS, now + i * MS).unwrap();
        }
        assert_eq!(q.oldest_enqueued(), Some(now));
        let at = now + 10 * MS;
        assert_eq!(
            items(&q.pop_batch(limits(3), at, |_| true, |_| 0)),
            [0, 1, 2]
        );
        assert_eq!(q.oldest_enqueued(), Some(now + 3 * MS));
        assert_eq!(items(&q.pop_batch(limits(3), at, |_| true, |_| 0)), [3, 4]);
        assert!(q.is_empty());
    }

    #[test]
    fn entries_past_their_deadline_are_swept_and_never_batched() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(8);
        q.push(1, now + 2 * MS, now).unwrap();
        q.push(2, now + 50 * MS, now).unwrap();
        q.push(3, now + 3 * MS, now).unwrap();
        assert_eq!(q.earliest_deadline(), Some(now + 2 * MS));
        let popped = q.pop_batch(limits(8), now + 5 * MS, |_| true, |_| 0);
        assert_eq!(items(&popped), [2]);
        let expired: Vec<u32> = popped.expired.iter().map(|e| e.item).collect();
        assert_eq!(expired, [1, 3]);
    }

    #[test]
    fn items_nobody_waits_for_are_dropped_at_pop_time() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(8);
        for i in 0..4 {
            q.push(i, now + 100 * MS, now).unwrap();
        }
        let popped = q.pop_batch(limits(8), now, |&i| i % 2 == 0, |_| 0);
        assert_eq!(items(&popped), [0, 2]);
        assert!(q.is_empty());
    }

    #[test]
    fn the_byte_budget_ends_a_batch_but_one_oversize_item_still_leaves() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(8);
        for (i, _) in [0u32, 1, 2, 3].iter().enumerate() {
            q.push(i as u32, now + 100 * MS, now).unwrap();
        }
        let budget = BatchLimits {
            max_items: 8,
            max_bytes: 25,
        };
        let cost = |&i: &u32| if i == 0 { 40 } else { 10 };
        assert_eq!(items(&q.pop_batch(budget, now, |_| true, cost)), [0]);
        assert_eq!(items(&q.pop_batch(budget, now, |_| true, cost)), [1, 2]);
        assert_eq!(items(&q.pop_batch(budget, now, |_| true, cost)), [3]);
    }

    #[test]
    fn requeued_items_go_ahead_of_the_queue_even_when_it_is_full() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(1);
        q.push(5, now + 100 * MS, now).unwrap();
        let retry = vec![
            Queued {
                item: 1,
                enqueued: now,
                deadline: now + 100 * MS,
            },
            Queued {
                item: 2,
                enqueued: now,
                deadline: now + 100 * MS,
            },
        ];
        q.requeue_front(retry);
        assert_eq!(
            items(&q.pop_batch(limits(8), now, |_| true, |_| 0)),
            [1, 2, 5]
        );
    }

    #[test]
    fn drain_and_sweep_return_what_they_remove() {
        let now = Instant::now();
        let mut q = AdmissionQueue::new(4);
        q.push(1, now + MS, now).unwrap();
        q.push(2, now + 100 * MS, now).unwrap();
        let swept: Vec<u32> = q
            .sweep_expired(now + 2 * MS)
            .into_iter()
            .map(|e| e.item)
            .collect();
        assert_eq!(swept, [1]);
        let drained: Vec<u32> = q.drain().into_iter().map(|e| e.item).collect();
        assert_eq!(drained, [2]);
        assert!(q.is_empty());
    }
}

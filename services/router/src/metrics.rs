//! The router's counters, in one place, so a Prometheus catalog can be laid over them later.
//!
//! Owns every number the router keeps about itself: replies by outcome (`ok` or an
//! [`ErrorCode`] string, the `reason` label of DESIGN.md §4), the total reply latency, and per
//! stage the batches sent, items sent, failed attempts and retries. It does not export anything
//! (no HTTP, no registry); [`Metrics::snapshot`] copies the values out for tests, logs and a
//! future exporter. Counters are relaxed atomics: each is exact, though a snapshot taken while
//! the router works is not one instant across all of them.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use vla_mesh_protocol::{ErrorCode, Stage};

/// Per-stage counters.
#[derive(Debug, Default)]
struct StageCounters {
    batches: AtomicU64,
    items: AtomicU64,
    failures: AtomicU64,
    retries: AtomicU64,
}

/// The live counters.
#[derive(Debug, Default)]
pub struct Metrics {
    ok: AtomicU64,
    errors: [AtomicU64; ErrorCode::ALL.len()],
    reply_micros: AtomicU64,
    stages: [StageCounters; Stage::ALL.len()],
}

/// A copy of one stage's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageSnapshot {
    /// Batch attempts sent to workers (a retry counts again).
    pub batches: u64,
    /// Items in those attempts.
    pub items: u64,
    /// Attempts that failed as a whole (vanished, silent, error reply, bad reply, deadline).
    pub failures: u64,
    /// Failed batches sent again (to another replica, or back to the queue).
    pub retries: u64,
}

/// A copy of every counter.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MetricsSnapshot {
    /// Replies by outcome: `"ok"` or an error code's string.
    pub replies: BTreeMap<&'static str, u64>,
    /// Sum of reply latencies (arrival to reply).
    pub reply_time_total: Duration,
    /// Per-stage counters, for stages that saw any batch.
    pub stages: BTreeMap<Stage, StageSnapshot>,
}

impl MetricsSnapshot {
    /// Replies with outcome `label` (`"ok"` or an error code string).
    pub fn replies(&self, label: &str) -> u64 {
        self.replies.get(label).copied().unwrap_or(0)
    }

    /// The counters of `stage` (zeros when it saw no batch).
    pub fn stage(&self, stage: Stage) -> StageSnapshot {
        self.stages.get(&stage).copied().unwrap_or_default()
    }
}

fn stage_index(stage: Stage) -> usize {
    Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0)
}

fn code_index(code: ErrorCode) -> usize {
    ErrorCode::ALL.iter().position(|c| *c == code).unwrap_or(0)
}

impl Metrics {
    /// Counts one reply (`None` = ok) that took `elapsed` from arrival.
    pub fn reply(&self, error: Option<ErrorCode>, elapsed: Duration) {
        match error {
            None => &self.ok,
            Some(code) => &self.errors[code_index(code)],
        }
        .fetch_add(1, Ordering::Relaxed);
        let micros = u64::try_from(elapsed.as_micros()).unwrap_or(u64::MAX);
        self.reply_micros.fetch_add(micros, Ordering::Relaxed);
    }

    /// Counts a batch attempt of `items` items.
    pub fn batch_sent(&self, stage: Stage, items: usize) {
        let s = &self.stages[stage_index(stage)];
        s.batches.fetch_add(1, Ordering::Relaxed);
        s.items.fetch_add(items as u64, Ordering::Relaxed);
    }

    /// Counts a failed batch attempt.
    pub fn batch_failed(&self, stage: Stage) {
        self.stages[stage_index(stage)]
            .failures
            .fetch_add(1, Ordering::Relaxed);
    }

    /// Counts a retried batch.
    pub fn batch_retried(&self, stage: Stage) {
        self.stages[stage_index(stage)]
            .retries
            .fetch_add(1, Ordering::Relaxed);
    }

    /// Copies every counter out.
    pub fn snapshot(&self) -> MetricsSnapshot {
        let mut replies = BTreeMap::new();
        replies.insert("ok", self.ok.load(Ordering::Relaxed));
        for (code, counter) in ErrorCode::ALL.iter().zip(&self.errors) {
            replies.insert(code.as_str(), counter.load(Ordering::Relaxed));
        }
        let mut stages = BTreeMap::new();
        for (stage, c) in Stage::ALL.iter().zip(&self.stages) {
            let snap = StageSnapshot {
                batches: c.batches.load(Ordering::Relaxed),
                items: c.items.load(Ordering::Relaxed),
                failures: c.failures.load(Ordering::Relaxed),
                retries: c.retries.load(Ordering::Relaxed),
            };
            if snap != StageSnapshot::default() {
                stages.insert(*stage, snap);
            }
        }
        MetricsSnapshot {
            replies,
            reply_time_total: Duration::from_micros(self.reply_micros.load(Ordering::Relaxed)),
            stages,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_add_up_by_outcome_and_stage() {
        let m = Metrics::default();
        m.reply(None, Duration::from_millis(2));
        m.reply(Some(ErrorCode::Overloaded), Duration::from_millis(1));
        m.reply(Some(ErrorCode::Overloaded), Duration::from_millis(1));
        m.batch_sent(Stage::Flow, 3);
        m.batch_sent(Stage::Flow, 2);
        m.batch_failed(Stage::Flow);
        m.batch_retried(Stage::Flow);
        let s = m.snapshot();
        assert_eq!(
            (
                s.replies("ok"),
                s.replies("overloaded"),
                s.replies("internal")
            ),
            (1, 2, 0)
        );
        assert_eq!(s.reply_time_total, Duration::from_millis(4));
        assert_eq!(
            s.stage(Stage::Flow),
            StageSnapshot {
                batches: 2,
                items: 5,
                failures: 1,
                retries: 1
            }
        );
        assert_eq!(s.stage(Stage::Vision), StageSnapshot::default());
    }
}

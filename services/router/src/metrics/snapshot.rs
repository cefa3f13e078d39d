//! [`MetricsSnapshot`]: the router's counters copied out of its metric handles, for tests, logs
//! and [`crate::RouterHandle::metrics`], without going through a scrape.
//!
//! Values are read from the same handles `/metrics` serves, so a snapshot and a scrape agree.
//! Per-stage numbers are summed over the models serving that stage, replies over every model.
//! Each value is exact, though a snapshot taken while the router works is not one instant
//! across all of them.

use std::collections::BTreeMap;
use std::time::Duration;

use vla_mesh_protocol::{ErrorCode, Stage};

use super::RouterMetrics;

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

impl RouterMetrics {
    /// Copies every counter out.
    pub fn snapshot(&self) -> MetricsSnapshot {
        let labels: Vec<&'static str> = std::iter::once("ok")
            .chain(ErrorCode::ALL.iter().map(|c| c.as_str()))
            .collect();
        let mut replies: BTreeMap<&'static str, u64> = labels.iter().map(|l| (*l, 0)).collect();
        let mut reply_secs = 0.0;
        for model in self.models.values().chain(std::iter::once(&self.unserved)) {
            for (label, counter) in labels.iter().zip(&model.outcomes) {
                *replies.entry(label).or_default() += counter.get();
            }
            reply_secs += model.duration.get_sample_sum();
        }
        let mut stages: BTreeMap<Stage, StageSnapshot> = BTreeMap::new();
        for (_, stage, m) in &self.stages {
            let s = stages.entry(*stage).or_default();
            s.batches += m.batch_size.get_sample_count();
            s.items += m.batch_size.get_sample_sum().round() as u64;
            s.failures += m.failed_attempts.get();
            s.retries += m.retries.get();
        }
        stages.retain(|_, s| *s != StageSnapshot::default());
        MetricsSnapshot {
            replies,
            reply_time_total: Duration::from_secs_f64(reply_secs.max(0.0)),
            stages,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_add_up_by_outcome_and_stage() {
        let served = [("a".to_owned(), Stage::Flow), ("b".to_owned(), Stage::Flow)];
        let m = RouterMetrics::new(&served, true).unwrap();
        m.model("a").reply(None, Duration::from_millis(2));
        m.model("b")
            .reply(Some(ErrorCode::Overloaded), Duration::from_millis(1));
        m.model("nope")
            .reply(Some(ErrorCode::Overloaded), Duration::from_millis(1));
        let (a, b) = (
            m.stage("a", Stage::Flow).unwrap(),
            m.stage("b", Stage::Flow).unwrap(),
        );
        a.batch_sent(3);
        b.batch_sent(2);
        a.batch_failed();
        a.batch_retried();
        let s = m.snapshot();
        assert_eq!(
            (
                s.replies("ok"),
                s.replies("overloaded"),
                s.replies("internal")
            ),
            (1, 2, 0)
        );
        assert!(
            (s.reply_time_total.as_secs_f64() - 0.004).abs() < 1e-9,
            "{:?}",
            s.reply_time_total
        );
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

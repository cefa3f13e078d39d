//! The per-robot limit: how many of one robot's requests the router handles at once.
//!
//! The stage queues are shared by the whole fleet, so without it one runaway robot (a control
//! loop that stopped waiting for its answers, a replayed log) fills them and every other robot is
//! answered `overloaded` until its backlog drains, seconds per batch for a 1.7B model. With it,
//! the robot's requests beyond `limit` are answered `overloaded` at once, naming the robot, and
//! the others keep their share. A robot's id is its own claim (`InferRequest.robot_id`), so this
//! isolates faulty robots, not hostile ones; the router-wide `max_requests` bounds those.
//!
//! In: a validated request's robot id. Out: a [`RobotSlot`] held until the request is answered,
//! or the number already in flight. An id is kept only while it has requests in flight, so ids
//! cannot grow the table beyond `max_requests` entries.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};

/// Requests in flight per robot id, at most `limit` each.
#[derive(Debug)]
pub(crate) struct RobotLimit {
    limit: usize,
    in_flight: Mutex<HashMap<String, usize>>,
}

/// One request's place in its robot's share; dropping it (once the request is answered) frees
/// the place.
#[derive(Debug)]
pub(crate) struct RobotSlot {
    owner: Arc<RobotLimit>,
    robot: String,
}

impl RobotLimit {
    /// At most `limit` requests of one robot at once (`limit >= 1`, checked by the config).
    pub fn new(limit: usize) -> Arc<Self> {
        Arc::new(RobotLimit {
            limit,
            in_flight: Mutex::new(HashMap::new()),
        })
    }

    /// The limit.
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// A place for one more request of `robot`, or `Err(in flight)` when it has `limit` already.
    pub fn enter(self: &Arc<Self>, robot: &str) -> Result<RobotSlot, usize> {
        let mut in_flight = self.lock();
        let count = in_flight.entry(robot.to_owned()).or_insert(0);
        if *count >= self.limit {
            return Err(*count);
        }
        *count += 1;
        Ok(RobotSlot {
            owner: Arc::clone(self),
            robot: robot.to_owned(),
        })
    }

    /// Robots with requests in flight now.
    #[cfg(test)]
    fn robots(&self) -> usize {
        self.lock().len()
    }

    // A panic while holding the lock leaves the counts as they were (every update is one step),
    // so a poisoned lock is still right to use.
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, usize>> {
        self.in_flight
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }
}

impl Drop for RobotSlot {
    fn drop(&mut self) {
        let mut in_flight = self.owner.lock();
        if let Some(count) = in_flight.get_mut(&self.robot) {
            *count = count.saturating_sub(1);
            if *count == 0 {
                in_flight.remove(&self.robot);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_robot_gets_at_most_its_limit_and_others_are_unaffected() {
        let limit = RobotLimit::new(2);
        let a1 = limit.enter("a").unwrap();
        let _a2 = limit.enter("a").unwrap();
        assert_eq!(limit.enter("a").unwrap_err(), 2);
        let _b = limit.enter("b").expect("another robot keeps its share");
        drop(a1);
        let _a3 = limit
            .enter("a")
            .expect("an answered request frees its place");
        assert_eq!(limit.enter("a").unwrap_err(), 2);
    }

    #[test]
    fn ids_are_forgotten_once_their_requests_are_answered() {
        let limit = RobotLimit::new(1);
        let slots: Vec<_> = (0..100)
            .map(|i| limit.enter(&format!("robot-{i}")).unwrap())
            .collect();
        assert_eq!(limit.robots(), 100);
        drop(slots);
        assert_eq!(limit.robots(), 0);
    }
}

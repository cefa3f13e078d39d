//! Gripper hysteresis (`PolicyDataAdapter._debounce_gripper`): the executed gripper command is
//! snapped to fully closed or fully open, and only flips when the model's value crosses the far
//! threshold.
//!
//! What it owns: per-field open/closed state and the snap values. In: the raw (denormalized,
//! absolute) gripper value of the action about to be executed. Out: the snapped value, plus a
//! [`GripperDecision`] for logging. Spec: foundry-vla.md §3 ("Gripper post-processing"); golden
//! README `policy_io` → "Hysteresis".
//!
//! Semantics, as the reference codes them:
//! - `u = (raw − closed) / (open − closed)` in f64, with closed = min over the field's global
//!   `min` stats and open = max over its global `max` (the absolute field's entry);
//! - the first state after a reset is `u > (close + open) / 2`;
//! - open → closed needs `u < close`, closed → open needs `u > open` (both strict);
//! - a field whose range is below 1e-8, or has no stats, is left untouched.

/// Default thresholds of the reference launch script (`launch_inference_policy.sh`).
pub const DEFAULT_OPEN_THRESHOLD: f64 = 0.6;
/// See [`DEFAULT_OPEN_THRESHOLD`].
pub const DEFAULT_CLOSE_THRESHOLD: f64 = 0.4;

/// One gripper field under hysteresis.
#[derive(Debug, Clone, PartialEq)]
pub struct GripperField {
    /// The absolute action field, e.g. `robot__action__grippers__left::panda_hand`.
    pub field: String,
    /// Value sent when closed.
    pub snap_closed: f64,
    /// Value sent when open.
    pub snap_open: f64,
}

/// What the debouncer did with one value.
#[derive(Debug, Clone, PartialEq)]
pub struct GripperDecision {
    /// The absolute action field.
    pub field: String,
    /// The value before debouncing.
    pub raw: f64,
    /// `u`, the value in `[0, 1]` space used against the thresholds.
    pub normalized: f64,
    /// State before this value (`None` right after a reset); true = open.
    pub state_before: Option<bool>,
    /// State after this value.
    pub state_after: bool,
    /// The value sent to the robot.
    pub snapped: f64,
}

/// Hysteresis state for all gripper fields of one client.
#[derive(Debug, Clone, PartialEq)]
pub struct GripperDebouncer {
    open_threshold: f64,
    close_threshold: f64,
    fields: Vec<GripperField>,
    state: Vec<Option<bool>>,
}

impl GripperDebouncer {
    /// A debouncer over `fields` with the given thresholds in `[0, 1]` space.
    pub fn new(fields: Vec<GripperField>, open_threshold: f64, close_threshold: f64) -> Self {
        let state = vec![None; fields.len()];
        Self {
            open_threshold,
            close_threshold,
            fields,
            state,
        }
    }

    /// The fields under hysteresis.
    pub fn fields(&self) -> &[GripperField] {
        &self.fields
    }

    /// Forgets all states (adapter reset).
    pub fn reset(&mut self) {
        self.state.iter_mut().for_each(|s| *s = None);
    }

    /// Current state of a field (true = open), `None` before its first value.
    pub fn state(&self, field: &str) -> Option<bool> {
        let i = self.fields.iter().position(|f| f.field == field)?;
        self.state[i]
    }

    /// Debounces `raw` for `field`. Returns `None` (value left as is) for fields not under
    /// hysteresis or with a degenerate range.
    pub fn debounce(&mut self, field: &str, raw: f64) -> Option<GripperDecision> {
        let i = self.fields.iter().position(|f| f.field == field)?;
        let GripperField {
            snap_closed,
            snap_open,
            ..
        } = self.fields[i];
        let range = snap_open - snap_closed;
        if range.abs() < 1e-8 {
            return None;
        }
        let u = (raw - snap_closed) / range;
        let before = self.state[i];
        let mut open =
            before.unwrap_or_else(|| u > (self.close_threshold + self.open_threshold) / 2.0);
        if open && u < self.close_threshold {
            open = false;
        } else if !open && u > self.open_threshold {
            open = true;
        }
        self.state[i] = Some(open);
        Some(GripperDecision {
            field: field.to_string(),
            raw,
            normalized: u,
            state_before: before,
            state_after: open,
            snapped: if open { snap_open } else { snap_closed },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn debouncer() -> GripperDebouncer {
        let f = GripperField {
            field: "g".into(),
            snap_closed: 0.0,
            snap_open: 0.08,
        };
        GripperDebouncer::new(vec![f], DEFAULT_OPEN_THRESHOLD, DEFAULT_CLOSE_THRESHOLD)
    }

    #[test]
    fn thresholds_are_strict_and_sticky() {
        let mut d = debouncer();
        let step = |d: &mut GripperDebouncer, u: f64| d.debounce("g", u * 0.08).map(|x| x.snapped);
        assert_eq!(step(&mut d, 0.5), Some(0.0)); // 0.5 is not > 0.5: starts closed
        assert_eq!(step(&mut d, 0.59), Some(0.0));
        assert_eq!(step(&mut d, 0.61), Some(0.08));
        assert_eq!(step(&mut d, 0.41), Some(0.08));
        assert_eq!(step(&mut d, 0.39), Some(0.0));
        d.reset();
        assert_eq!(d.state("g"), None);
        assert_eq!(step(&mut d, 0.51), Some(0.08));
    }

    #[test]
    fn degenerate_ranges_and_unknown_fields_pass_through() {
        let mut d = GripperDebouncer::new(
            vec![GripperField {
                field: "g".into(),
                snap_closed: 0.5,
                snap_open: 0.5,
            }],
            0.6,
            0.4,
        );
        assert_eq!(d.debounce("g", 0.7), None);
        assert_eq!(d.debounce("other", 0.7), None);
    }
}

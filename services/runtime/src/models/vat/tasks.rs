//! Instruction → task id tables (spec §2; the reference's `prismatic/vla/task_id.py`).
//!
//! VAT has no text encoder: an instruction is looked up, by exact string match, in the table of
//! the LIBERO suite the checkpoint was trained on, and the id selects a row of the task
//! embedding. The reference evaluation passes LIBERO's strings unchanged (they are already
//! lowercase), so the match here is exact too; a near miss is an error, never a guess, because
//! a wrong id silently runs another task's policy.
//!
//! The suite comes from `eval_config.yaml → task_suite_name` of the model folder. Besides the
//! four per-suite tables the reference keeps `libero_3tasks` (spatial 0–9, object 10–19,
//! goal 20–29), the combined table its 30-row embedding exists for.

use crate::{Result, RuntimeError};

const SPATIAL: [&str; 10] = [
    "pick up the black bowl next to the ramekin and place it on the plate",
    "pick up the black bowl on the stove and place it on the plate",
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
    "pick up the black bowl on the wooden cabinet and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl on the ramekin and place it on the plate",
    "pick up the black bowl from table center and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl next to the cookie box and place it on the plate",
];

const OBJECT: [&str; 10] = [
    "pick up the alphabet soup and place it in the basket",
    "pick up the bbq sauce and place it in the basket",
    "pick up the chocolate pudding and place it in the basket",
    "pick up the butter and place it in the basket",
    "pick up the cream cheese and place it in the basket",
    "pick up the ketchup and place it in the basket",
    "pick up the orange juice and place it in the basket",
    "pick up the milk and place it in the basket",
    "pick up the salad dressing and place it in the basket",
    "pick up the tomato sauce and place it in the basket",
];

const GOAL: [&str; 10] = [
    "open the middle drawer of the cabinet",
    "open the top drawer and put the bowl inside",
    "push the plate to the front of the stove",
    "put the bowl on the plate",
    "put the bowl on the stove",
    "put the bowl on top of the cabinet",
    "put the cream cheese in the bowl",
    "put the wine bottle on the rack",
    "put the wine bottle on top of the cabinet",
    "turn on the stove",
];

const LIBERO_10: [&str; 10] = [
    "turn on the stove and put the moka pot on it",
    "put the black bowl in the bottom drawer of the cabinet and close it",
    "put the yellow and white mug in the microwave and close it",
    "put both moka pots on the stove",
    "put both the alphabet soup and the cream cheese box in the basket",
    "put both the alphabet soup and the tomato sauce in the basket",
    "put both the cream cheese box and the butter in the basket",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
    "put the white mug on the plate and put the chocolate pudding to the right of the plate",
    "pick up the book and place it in the back compartment of the caddy",
];

/// One suite's instructions; an instruction's id is its position.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TaskTable {
    suite: String,
    instructions: Vec<&'static str>,
}

impl TaskTable {
    /// The built-in table of a LIBERO suite (`libero_spatial`, `libero_object`, `libero_goal`,
    /// `libero_10`, or the combined `libero_3tasks`); `None` for any other name.
    pub fn for_suite(suite: &str) -> Option<TaskTable> {
        let instructions: Vec<&'static str> = match suite {
            "libero_spatial" => SPATIAL.to_vec(),
            "libero_object" => OBJECT.to_vec(),
            "libero_goal" => GOAL.to_vec(),
            "libero_10" => LIBERO_10.to_vec(),
            "libero_3tasks" => SPATIAL
                .iter()
                .chain(&OBJECT)
                .chain(&GOAL)
                .copied()
                .collect(),
            _ => return None,
        };
        Some(TaskTable {
            suite: suite.to_owned(),
            instructions,
        })
    }

    /// The suite name.
    pub fn suite(&self) -> &str {
        &self.suite
    }

    /// Number of entries (ids are `0..len`).
    pub fn len(&self) -> usize {
        self.instructions.len()
    }

    /// Whether the table is empty (never, for the built-in suites).
    pub fn is_empty(&self) -> bool {
        self.instructions.is_empty()
    }

    /// The instruction with id `id`.
    pub fn instruction(&self, id: u32) -> Option<&'static str> {
        self.instructions.get(id as usize).copied()
    }

    /// The id of `instruction`, by exact match; an unknown instruction is an
    /// [`InvalidInput`](RuntimeError::InvalidInput) error on `instruction` that names the suite.
    pub fn lookup(&self, instruction: &str) -> Result<u32> {
        self.instructions
            .iter()
            .position(|&s| s == instruction)
            .map(|i| i as u32)
            .ok_or_else(|| {
                let shown: String = instruction.chars().take(120).collect();
                RuntimeError::input(
                    "instruction",
                    format!(
                        "unknown instruction `{shown}`: not one of the {} tasks of suite `{}` \
                         (the match is exact, as in the reference)",
                        self.len(),
                        self.suite
                    ),
                )
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn suites_map_exact_strings_to_their_positions() {
        let spatial = TaskTable::for_suite("libero_spatial").unwrap();
        assert_eq!(
            spatial
                .lookup("pick up the black bowl from table center and place it on the plate")
                .unwrap(),
            7
        );
        let combined = TaskTable::for_suite("libero_3tasks").unwrap();
        assert_eq!(combined.len(), 30);
        assert_eq!(combined.lookup("turn on the stove").unwrap(), 29);
        assert_eq!(
            combined
                .lookup("pick up the milk and place it in the basket")
                .unwrap(),
            17
        );
        assert!(TaskTable::for_suite("robotwin").is_none());
    }

    #[test]
    fn near_misses_are_rejected() {
        let goal = TaskTable::for_suite("libero_goal").unwrap();
        for bad in [
            "Turn on the stove",
            "turn on the stove.",
            " turn on the stove",
        ] {
            assert!(matches!(
                goal.lookup(bad),
                Err(RuntimeError::InvalidInput { ref name, .. }) if name == "instruction"
            ));
        }
    }
}

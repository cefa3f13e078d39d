//! The robot-side data model and the mapping between dataset field names and it.
//!
//! What it owns: [`Observation`] (the parts of `MultiarmObservation` the policy reads: actual
//! and desired poses and grippers, camera images, the instruction), [`PosesAndGrippers`] (also
//! the action sent back), and [`FieldMapping`], which resolves a field such as
//! `robot__action__poses__left::panda__rot_6d_relative` to "rot_6d of pose `left::panda`".
//!
//! Spec: foundry-vla.md §5.1 (MultiarmObservation, robot names), §3 (rot_6d rows). The
//! reference resolves names through `field_mapping.yaml`, whose entries are exactly the
//! structure parsed here: `robot__<actual|action|desired>__poses__<robot>__<xyz|rot_6d>` and
//! `robot__<type>__grippers__<gripper>`. Values are always read from the **actual** state
//! (`any_to_actual_map`), whatever the field's type. Joint-position fields are not supported:
//! the reference maps them into the gripper list of its output, which is not a usable action.

use std::collections::BTreeMap;

use crate::error::{PolicyError, Result};
use crate::images::RgbImage;
use crate::poses::{matrix_to_rot6d, Mat3};

/// One arm's pose: translation and row-major rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmPose {
    /// Position in meters.
    pub translation: [f64; 3],
    /// Rotation matrix, `rotation[row][col]`.
    pub rotation: Mat3,
}

/// Poses by robot name and gripper positions by gripper name (`PosesAndGrippers`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PosesAndGrippers {
    /// E.g. `left::panda` → pose.
    pub poses: BTreeMap<String, ArmPose>,
    /// E.g. `left::panda_hand` → opening.
    pub grippers: BTreeMap<String, f64>,
}

/// What the policy reads from one robot observation.
#[derive(Debug, Clone, Default)]
pub struct Observation {
    /// Measured state; every field is read from here.
    pub actual: PosesAndGrippers,
    /// Commanded state (carried for logging; the adapter does not read it).
    pub desired: PosesAndGrippers,
    /// Camera images by camera name (the client's camera_serial must equal the semantic name).
    pub images: BTreeMap<String, RgbImage>,
    /// The task instruction sent with this observation.
    pub language_instruction: String,
}

/// Which component of the robot state a field is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FieldComponent {
    /// 3-d position of a pose.
    Xyz {
        /// Robot name, e.g. `left::panda`.
        robot: String,
    },
    /// First two rotation rows of a pose.
    Rot6d {
        /// Robot name.
        robot: String,
    },
    /// Scalar gripper opening.
    Gripper {
        /// Gripper name, e.g. `left::panda_hand`.
        gripper: String,
    },
}

impl FieldComponent {
    /// Values the component holds.
    pub fn dim(&self) -> usize {
        match self {
            Self::Xyz { .. } => 3,
            Self::Rot6d { .. } => 6,
            Self::Gripper { .. } => 1,
        }
    }
}

/// A resolved field name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldMapping {
    /// The name as configured.
    pub field: String,
    /// `relative_to_absolute_map`: the name without `_relative`.
    pub absolute: String,
    /// `any_to_actual_map` of the absolute name: the key of the reference pose.
    pub actual: String,
    /// Whether the configured name ends in `_relative`.
    pub relative: bool,
    /// What it reads.
    pub component: FieldComponent,
}

/// `any_to_actual_map`: the second `__` part becomes `actual`.
pub fn any_to_actual(field: &str) -> String {
    let parts: Vec<&str> = field.split("__").collect();
    if parts.len() > 2 {
        let mut out = vec![parts[0], "actual"];
        out.extend_from_slice(&parts[2..]);
        out.join("__")
    } else {
        field.replace("__action__", "__actual__")
    }
}

impl FieldMapping {
    /// Resolves a field name.
    pub fn parse(field: &str) -> Result<Self> {
        let bad = |reason: &str| PolicyError::UnmappableField {
            field: field.into(),
            reason: reason.into(),
        };
        let absolute = field.replace("_relative", "");
        let parts: Vec<&str> = absolute.split("__").collect();
        if parts.len() < 4 || parts[0] != "robot" {
            return Err(bad(
                "expected robot__<type>__<poses|grippers>__<name>[__<xyz|rot_6d>]",
            ));
        }
        if !matches!(parts[1], "actual" | "action" | "desired") {
            return Err(bad("type must be actual, action or desired"));
        }
        let component = match (parts[2], &parts[3..]) {
            ("poses", [robot, "xyz"]) => FieldComponent::Xyz {
                robot: robot.to_string(),
            },
            ("poses", [robot, "rot_6d"]) => FieldComponent::Rot6d {
                robot: robot.to_string(),
            },
            ("grippers", [gripper]) => FieldComponent::Gripper {
                gripper: gripper.to_string(),
            },
            ("joint_position", _) => return Err(bad("joint-position fields are not supported")),
            _ => return Err(bad("unknown component layout")),
        };
        Ok(Self {
            field: field.to_string(),
            actual: any_to_actual(&absolute),
            absolute,
            relative: field.ends_with("_relative"),
            component,
        })
    }

    /// Reads this field's value from the actual state of `obs`.
    pub fn read(&self, obs: &Observation) -> Result<Vec<f64>> {
        self.read_state(&obs.actual)
    }

    /// Reads this field's value from a measured state.
    pub fn read_state(&self, state: &PosesAndGrippers) -> Result<Vec<f64>> {
        let missing = |kind, name: &str| PolicyError::MissingObservation {
            kind,
            name: name.into(),
            field: self.field.clone(),
        };
        Ok(match &self.component {
            FieldComponent::Xyz { robot } => state
                .poses
                .get(robot)
                .ok_or_else(|| missing("pose", robot))?
                .translation
                .to_vec(),
            FieldComponent::Rot6d { robot } => matrix_to_rot6d(
                &state
                    .poses
                    .get(robot)
                    .ok_or_else(|| missing("pose", robot))?
                    .rotation,
            )
            .to_vec(),
            FieldComponent::Gripper { gripper } => vec![*state
                .grippers
                .get(gripper)
                .ok_or_else(|| missing("gripper", gripper))?],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lbm_names_resolve() {
        let f = FieldMapping::parse("robot__action__poses__left::panda__rot_6d_relative").unwrap();
        assert_eq!(f.absolute, "robot__action__poses__left::panda__rot_6d");
        assert_eq!(f.actual, "robot__actual__poses__left::panda__rot_6d");
        assert!(f.relative);
        assert_eq!(
            f.component,
            FieldComponent::Rot6d {
                robot: "left::panda".into()
            }
        );
        let g = FieldMapping::parse("robot__action__grippers__right::panda_hand").unwrap();
        assert_eq!(g.component.dim(), 1);
        assert!(!g.relative);
    }

    #[test]
    fn unsupported_names_are_typed_errors() {
        for f in [
            "robot__actual__joint_position__left::panda",
            "pose__x",
            "robot__actual__poses__left::panda__quat",
        ] {
            assert!(
                matches!(
                    FieldMapping::parse(f),
                    Err(PolicyError::UnmappableField { .. })
                ),
                "{f}"
            );
        }
    }

    #[test]
    fn missing_robot_is_named() {
        let f = FieldMapping::parse("robot__actual__poses__left::panda__xyz").unwrap();
        let err = f.read(&Observation::default()).unwrap_err();
        assert!(err.to_string().contains("left::panda"));
    }
}

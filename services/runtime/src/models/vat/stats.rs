//! Action un-normalisation and the LIBERO gripper mapping (spec §9).
//!
//! In: the head's normalised actions `[B, chunk, A]` (f32) and the model folder's
//! `dataset_statistics.json` (`{dataset: {action: {q01, q99, mask, …}, proprio: …, …}}`, the
//! authors' schema). Out: f64 actions in the dataset's units, then the env actions the LIBERO
//! client sends.
//!
//! BOUNDS_Q99, per dimension: masked `y = 0.5·(x + 1)·(q99 − q01 + 1e-8) + q01`, unmasked
//! (the gripper) `y = x`, with no clip on either side. As in the reference, `0.5·(x + 1)` is
//! formed in f32 (a float32 tensor) and then meets the float64 statistics, so the affine part
//! and the result are f64. The env mapping replaces the last dimension `g` by
//! `−sign(2g − 1)` (`normalize_gripper_action(binarize=True)` then `invert_gripper_action`):
//! −1 opens, +1 closes, and exactly 0.5 gives 0.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::config::read_json;
use crate::{Result, RuntimeError};

/// `<dataset>.action` of dataset_statistics.json.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawActionStats {
    /// Per-dimension mean.
    #[serde(default)]
    pub mean: Vec<f64>,
    /// Per-dimension std.
    #[serde(default)]
    pub std: Vec<f64>,
    /// Per-dimension maximum.
    #[serde(default)]
    pub max: Vec<f64>,
    /// Per-dimension minimum.
    #[serde(default)]
    pub min: Vec<f64>,
    /// 1st percentile: the lower bound of BOUNDS_Q99.
    pub q01: Vec<f64>,
    /// 99th percentile: the upper bound.
    pub q99: Vec<f64>,
    /// Which dimensions are normalised; all of them when absent, as in the reference.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<Vec<bool>>,
}

/// `<dataset>.proprio` (unused: proprio is off), kept so the file round-trips.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawProprioStats {
    /// Per-dimension mean.
    #[serde(default)]
    pub mean: Vec<f64>,
    /// Per-dimension std.
    #[serde(default)]
    pub std: Vec<f64>,
    /// Per-dimension maximum.
    #[serde(default)]
    pub max: Vec<f64>,
    /// Per-dimension minimum.
    #[serde(default)]
    pub min: Vec<f64>,
    /// 1st percentile.
    #[serde(default)]
    pub q01: Vec<f64>,
    /// 99th percentile.
    #[serde(default)]
    pub q99: Vec<f64>,
}

/// One dataset's entry.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawDatasetStats {
    /// Action statistics.
    pub action: RawActionStats,
    /// Proprio statistics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio: Option<RawProprioStats>,
    /// Transitions seen.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_transitions: Option<u64>,
    /// Trajectories seen.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_trajectories: Option<u64>,
}

/// The whole file: dataset name → statistics.
pub type RawStatisticsFile = BTreeMap<String, RawDatasetStats>;

/// The bounds of one dataset, checked against the head's output width.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionStatistics {
    /// The dataset key used.
    pub key: String,
    /// Lower bounds.
    pub q01: Vec<f64>,
    /// Upper bounds.
    pub q99: Vec<f64>,
    /// Normalised dimensions.
    pub mask: Vec<bool>,
}

impl ActionStatistics {
    /// Reads `path` and picks `key`; without a key, the file must hold exactly one dataset.
    pub fn from_file(path: &Path, key: Option<&str>, action_dim: usize) -> Result<Self> {
        let file: RawStatisticsFile = read_json(path)?;
        Self::resolve(&file, key, action_dim)
    }

    /// Picks and checks one dataset of a parsed file.
    pub fn resolve(file: &RawStatisticsFile, key: Option<&str>, action_dim: usize) -> Result<Self> {
        let (key, entry) = match key {
            Some(k) => match file.get(k) {
                Some(e) => (k.to_owned(), e),
                None => {
                    let known: Vec<&str> = file.keys().take(8).map(String::as_str).collect();
                    return Err(RuntimeError::config(
                        "unnorm_key",
                        format!("`{k}` is not in dataset_statistics.json (it has {known:?})"),
                    ));
                }
            },
            None => {
                let mut entries = file.iter();
                match (entries.next(), entries.next()) {
                    (Some((k, e)), None) => (k.clone(), e),
                    _ => {
                        return Err(RuntimeError::config(
                            "unnorm_key",
                            format!(
                                "dataset_statistics.json holds {} datasets; the model folder \
                                 must name one (config.json unnorm_key or eval task_suite_name)",
                                file.len()
                            ),
                        ))
                    }
                }
            }
        };
        let a = &entry.action;
        let mask = a.mask.clone().unwrap_or_else(|| vec![true; a.q01.len()]);
        for (name, len) in [
            ("q01", a.q01.len()),
            ("q99", a.q99.len()),
            ("mask", mask.len()),
        ] {
            if len != action_dim {
                return Err(RuntimeError::config(
                    format!("{key}.action.{name} (dataset_statistics.json)"),
                    format!("has {len} entries, but the head outputs {action_dim}"),
                ));
            }
        }
        if let Some(i) = a.q01.iter().chain(&a.q99).position(|v| !v.is_finite()) {
            return Err(RuntimeError::config(
                format!("{key}.action (dataset_statistics.json)"),
                format!("bound {i} of q01 ++ q99 is not finite"),
            ));
        }
        Ok(ActionStatistics {
            key,
            q01: a.q01.clone(),
            q99: a.q99.clone(),
            mask,
        })
    }

    /// Action width.
    pub fn dim(&self) -> usize {
        self.q01.len()
    }

    /// `[…, A]` normalised (f32) → `[…, A]` in dataset units (f64).
    pub fn unnormalize(&self, normalized: &[f32]) -> Result<Vec<f64>> {
        let a = self.dim();
        if a == 0 || !normalized.len().is_multiple_of(a) {
            return Err(RuntimeError::input(
                "normalized_actions",
                format!("{} values are not rows of {a}", normalized.len()),
            ));
        }
        let mut out = Vec::with_capacity(normalized.len());
        for row in normalized.chunks_exact(a) {
            for (i, &x) in row.iter().enumerate() {
                out.push(if self.mask[i] {
                    let half = 0.5f32 * (x + 1.0f32);
                    half as f64 * (self.q99[i] - self.q01[i] + 1e-8) + self.q01[i]
                } else {
                    x as f64
                });
            }
        }
        Ok(out)
    }
}

/// Un-normalised `[…, A]` → env actions: the last dimension becomes `−sign(2g − 1)`.
pub fn env_actions(unnormalized: &[f64], action_dim: usize) -> Result<Vec<f64>> {
    if action_dim == 0 || !unnormalized.len().is_multiple_of(action_dim) {
        return Err(RuntimeError::input(
            "actions_unnormalized",
            format!("{} values are not rows of {action_dim}", unnormalized.len()),
        ));
    }
    let mut out = unnormalized.to_vec();
    for row in out.chunks_exact_mut(action_dim) {
        let g = &mut row[action_dim - 1];
        let scaled = 2.0 * (*g - 0.0) / (1.0 - 0.0) - 1.0;
        *g = -sign(scaled);
    }
    Ok(out)
}

/// NumPy's `sign`: −1, 0 or +1 (NaN stays NaN).
fn sign(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats() -> ActionStatistics {
        ActionStatistics {
            key: "t".into(),
            q01: vec![-1.0, 0.0],
            q99: vec![1.0, 1.0],
            mask: vec![true, false],
        }
    }

    #[test]
    fn masked_dims_map_the_unit_box_to_the_bounds_and_unmasked_pass_through() {
        let y = stats().unnormalize(&[-1.0, 0.25, 1.0, 0.75]).unwrap();
        assert!((y[0] + 1.0).abs() < 1e-12);
        assert_eq!(y[1], 0.25);
        assert!(
            (y[2] - (1.0 + 1e-8)).abs() < 1e-15,
            "no clip, +1e-8 kept: {}",
            y[2]
        );
        assert_eq!(y[3], 0.75);
        assert!(stats().unnormalize(&[0.0; 3]).is_err());
    }

    #[test]
    fn the_gripper_becomes_minus_sign_of_two_g_minus_one() {
        let env = env_actions(&[0.3, 0.9, 0.3, 0.1, 7.0, 0.5], 2).unwrap();
        assert_eq!(env, vec![0.3, -1.0, 0.3, 1.0, 7.0, -0.0]);
    }

    #[test]
    fn a_missing_key_or_a_wrong_width_is_a_config_error() {
        let mut file = RawStatisticsFile::new();
        file.insert(
            "a_no_noops".into(),
            RawDatasetStats {
                action: RawActionStats {
                    mean: vec![],
                    std: vec![],
                    max: vec![],
                    min: vec![],
                    q01: vec![0.0; 7],
                    q99: vec![1.0; 7],
                    mask: None,
                },
                proprio: None,
                num_transitions: None,
                num_trajectories: None,
            },
        );
        assert_eq!(
            ActionStatistics::resolve(&file, None, 7).unwrap().mask,
            vec![true; 7]
        );
        assert!(matches!(
            ActionStatistics::resolve(&file, Some("b"), 7),
            Err(RuntimeError::Config { ref field, .. }) if field == "unnorm_key"
        ));
        assert!(ActionStatistics::resolve(&file, None, 6).is_err());
    }
}

//! The lowdim normalizer: physical units ↔ the model's normalized space, per field.
//!
//! What it owns: turning [`NormalizationParams`] plus [`Stats`] into a per-field center and
//! scale (computed once, in f32, the way the reference's torch code does), cropping per-timestep
//! statistics around the anchor, and applying `(x − c) / s` or `x · s + c`. It knows nothing
//! about poses or robots; callers hand it f32 windows of shape `[B, T, D]`.
//!
//! Spec: foundry-vla.md §3 ("Method used by the LBM presets", "Per-timestep alignment",
//! "Which fields"); golden README `policy_io` → `normalization.safetensors`, whose formula box
//! this module follows operation by operation:
//!
//! ```text
//! c, s from stats in f32: (p_a, p_b − p_a) | (min, max − min) | (mean, std)
//! centered percentile/min_max: c = c + 0.5·s; s = s·0.5
//! s = max(s, f32(eps))
//! per-timestep rows [stats_anchor − anchor, stats_anchor − anchor + T)  (no crop when T == T_stats)
//! norm = (x − c) / s        denorm = x·s + c   (separate multiply and add, no FMA)
//! ```
//!
//! Field lookup follows `_get_field_config`: exact key, else the first `field_configs` key that is
//! a substring of the name, else the top-level defaults. Names containing text, language,
//! instruction, mask or valid are never normalized, nor are fields outside `include_fields`.
//!
//! Two deliberate departures from the reference, both turning silent misbehaviour into errors:
//! an included field without statistics is refused when the normalizer is built (the reference
//! logs a warning and passes the field through raw), and a name that is neither included nor in
//! stats.json is an [`PolicyError::UnknownField`] (the reference passes it through).

use std::collections::BTreeMap;

use crate::config::{
    FieldNormalizationParams, NormalizationMethod, NormalizationParams, NormalizationScope, Stats,
};
use crate::error::{PolicyError, Result};

const SKIP_KEYWORDS: [&str; 5] = ["text", "language", "instruction", "mask", "valid"];

/// Center and scale of one normalized field, uncropped: `[D]` for global scope, `[T_stats, D]`
/// row-major for per-timestep scope.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldNormalization {
    /// The field config that applied (after the substring fallback).
    pub config: FieldNormalizationParams,
    /// Width of the field.
    pub dim: usize,
    /// Rows of per-timestep statistics; 1 for global scope.
    pub stats_timesteps: usize,
    /// Centers, after re-centering.
    pub center: Vec<f32>,
    /// Scales, after re-centering and the epsilon floor.
    pub scale: Vec<f32>,
}

#[derive(Debug, Clone)]
enum Treatment {
    Normalize(FieldNormalization),
    PassThrough,
}

/// Normalizes and denormalizes lowdim fields (`RoboticsNormalizer` in the reference).
#[derive(Debug, Clone)]
pub struct RoboticsNormalizer {
    params: NormalizationParams,
    stats: Stats,
    fields: BTreeMap<String, Treatment>,
}

/// Shape of a window handed to the normalizer: batch, timesteps and field width, row-major.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowShape {
    /// Batch size.
    pub batch: usize,
    /// Timesteps.
    pub timesteps: usize,
    /// Field width.
    pub dim: usize,
}

impl WindowShape {
    /// Elements in the window.
    pub fn len(&self) -> usize {
        self.batch * self.timesteps * self.dim
    }

    /// True when the window holds no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl RoboticsNormalizer {
    /// Builds the normalizer and precomputes every included field's center and scale.
    pub fn new(params: NormalizationParams, stats: Stats) -> Result<Self> {
        let mut fields = BTreeMap::new();
        for name in &params.include_fields {
            let treatment = if should_skip(&params, name) {
                Treatment::PassThrough
            } else {
                Treatment::Normalize(compute_params(&params, &stats, name)?)
            };
            fields.insert(name.clone(), treatment);
        }
        Ok(Self {
            params,
            stats,
            fields,
        })
    }

    /// The configuration this normalizer was built from.
    pub fn params(&self) -> &NormalizationParams {
        &self.params
    }

    /// The statistics this normalizer was built from.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// The stats anchor (`lowdim_past_timesteps` of the normalizer config).
    pub fn stats_anchor(&self) -> Option<usize> {
        self.params.lowdim_past_timesteps
    }

    /// The field config `_get_field_config` resolves for `field`.
    pub fn field_config(&self, field: &str) -> FieldNormalizationParams {
        field_config(&self.params, field)
    }

    /// Width of a field, from its stats' `mean` (`get_field_dimension`).
    pub fn field_dimension(&self, field: &str) -> Result<usize> {
        let entry = self
            .stats
            .get(field)
            .ok_or_else(|| PolicyError::MissingStatsField {
                field: field.into(),
            })?;
        entry
            .mean
            .as_ref()
            .map(Vec::len)
            .ok_or_else(|| PolicyError::MissingStatsKey {
                field: field.into(),
                key: "mean".into(),
                method: "field dimension".into(),
            })
    }

    /// The uncropped center and scale of a normalized field, or `None` when the field passes
    /// through unnormalized.
    pub fn field_normalization(&self, field: &str) -> Result<Option<&FieldNormalization>> {
        match self.treatment(field)? {
            Some(Treatment::Normalize(n)) => Ok(Some(n)),
            _ => Ok(None),
        }
    }

    fn treatment(&self, field: &str) -> Result<Option<&Treatment>> {
        if let Some(t) = self.fields.get(field) {
            return Ok(if self.params.enabled { Some(t) } else { None });
        }
        if self.stats.get(field).is_some() || should_skip_name(field) {
            return Ok(None);
        }
        Err(PolicyError::UnknownField {
            field: field.into(),
        })
    }

    /// `normalize_tensor`: `(x − c) / s` over a `[B, T, D]` window whose timestep `anchor` is "now".
    /// Fields that are not normalized come back unchanged.
    pub fn normalize(
        &self,
        field: &str,
        values: &[f32],
        shape: WindowShape,
        anchor: Option<usize>,
    ) -> Result<Vec<f32>> {
        self.apply(field, values, shape, anchor, |x, c, s| (x - c) / s)
    }

    /// `denormalize_tensor`: `x · s + c`, the inverse of [`Self::normalize`].
    pub fn denormalize(
        &self,
        field: &str,
        values: &[f32],
        shape: WindowShape,
        anchor: Option<usize>,
    ) -> Result<Vec<f32>> {
        // Two roundings on purpose: torch computes the product and the sum as separate kernels.
        self.apply(field, values, shape, anchor, |x, c, s| x * s + c)
    }

    fn apply(
        &self,
        field: &str,
        values: &[f32],
        shape: WindowShape,
        anchor: Option<usize>,
        op: impl Fn(f32, f32, f32) -> f32,
    ) -> Result<Vec<f32>> {
        if values.len() != shape.len() {
            return Err(PolicyError::ShapeMismatch {
                what: format!("window of `{field}`"),
                expected: shape.len(),
                actual: values.len(),
            });
        }
        let norm = match self.treatment(field)? {
            Some(Treatment::Normalize(n)) => n,
            _ => return Ok(values.to_vec()),
        };
        if shape.dim != norm.dim {
            return Err(PolicyError::ShapeMismatch {
                what: format!("feature width of `{field}`"),
                expected: norm.dim,
                actual: shape.dim,
            });
        }
        let first_row = match norm.config.scope {
            NormalizationScope::Global => None,
            NormalizationScope::PerTimestep => {
                Some(self.stats_rows(field, norm, shape.timesteps, anchor)?)
            }
        };
        let mut out = Vec::with_capacity(values.len());
        let row_len = shape.dim;
        for (i, &x) in values.iter().enumerate() {
            let d = i % row_len;
            let t = (i / row_len) % shape.timesteps.max(1);
            let k = match first_row {
                None => d,
                Some(r0) => (r0 + t) * row_len + d,
            };
            out.push(op(x, norm.center[k], norm.scale[k]));
        }
        Ok(out)
    }

    /// First stats row aligned with timestep 0 of the window.
    fn stats_rows(
        &self,
        field: &str,
        norm: &FieldNormalization,
        timesteps: usize,
        anchor: Option<usize>,
    ) -> Result<usize> {
        let t_stats = norm.stats_timesteps;
        let stats_anchor = self.params.lowdim_past_timesteps;
        let out_of_range = |start: i64, end: i64| PolicyError::WindowOutOfRange {
            field: field.into(),
            timesteps,
            anchor,
            stats_anchor,
            start,
            end,
            stats_timesteps: t_stats,
        };
        match anchor {
            // The reference only crops when the lengths differ; equal lengths use the stats as is.
            Some(_) | None if timesteps == t_stats => Ok(0),
            Some(a) => {
                let sa = stats_anchor.ok_or_else(|| out_of_range(0, timesteps as i64))? as i64;
                let start = sa - a as i64;
                let end = start + timesteps as i64;
                if start < 0 || end > t_stats as i64 {
                    return Err(out_of_range(start, end));
                }
                Ok(start as usize)
            }
            None => Err(out_of_range(0, timesteps as i64)),
        }
    }

    /// Closed and open gripper values for the hysteresis: min over the field's global `min` and
    /// max over its global `max`, in f64 as numpy computes them.
    pub fn global_min_max(&self, field: &str) -> Option<(f64, f64)> {
        let entry = self.stats.get(field)?;
        let lo = entry.min.as_ref()?.iter().copied().reduce(f64::min)?;
        let hi = entry.max.as_ref()?.iter().copied().reduce(f64::max)?;
        Some((lo, hi))
    }
}

fn should_skip_name(field: &str) -> bool {
    let lower = field.to_lowercase();
    SKIP_KEYWORDS.iter().any(|k| lower.contains(k))
}

fn should_skip(params: &NormalizationParams, field: &str) -> bool {
    !params.enabled || !field_config(params, field).enabled || should_skip_name(field)
}

/// `_get_field_config`: exact key, first substring key in file order, else the defaults.
pub fn field_config(params: &NormalizationParams, field: &str) -> FieldNormalizationParams {
    if let Some((_, c)) = params.field_configs.iter().find(|(k, _)| k == field) {
        return c.clone();
    }
    if let Some((_, c)) = params
        .field_configs
        .iter()
        .find(|(k, _)| field.contains(k.as_str()))
    {
        return c.clone();
    }
    FieldNormalizationParams {
        enabled: params.enabled,
        method: params.method,
        scope: params.scope,
        epsilon: params.epsilon,
    }
}

/// `_compute_normalization_params` for one field.
fn compute_params(
    params: &NormalizationParams,
    stats: &Stats,
    field: &str,
) -> Result<FieldNormalization> {
    let config = field_config(params, field);
    let entry = stats
        .get(field)
        .ok_or_else(|| PolicyError::MissingStatsField {
            field: field.into(),
        })?;
    let (center_key, hi_key) = match config.method {
        NormalizationMethod::Std => ("mean", "std"),
        NormalizationMethod::Percentile5To95 => ("percentile_5", "percentile_95"),
        NormalizationMethod::Percentile1To99 => ("percentile_1", "percentile_99"),
        NormalizationMethod::MinMax => ("min", "max"),
    };
    let method = config.method.as_str();
    let (lo, hi, dim, rows) = match config.scope {
        NormalizationScope::Global => {
            let get = |k: &str| {
                entry.global(k).ok_or_else(|| PolicyError::MissingStatsKey {
                    field: field.into(),
                    key: k.into(),
                    method: method.into(),
                })
            };
            let (lo, hi) = (get(center_key)?, get(hi_key)?);
            check_len(field, hi_key, hi.len(), lo.len())?;
            (to_f32(lo), to_f32(hi), lo.len(), 1)
        }
        NormalizationScope::PerTimestep => {
            let get = |k: String| {
                entry
                    .per_timestep(&k)
                    .map(|v| (v, k.clone()))
                    .ok_or(PolicyError::MissingStatsKey {
                        field: field.into(),
                        key: k,
                        method: method.into(),
                    })
            };
            let (lo, lo_key) = get(format!("{center_key}_per_timestep"))?;
            let (hi, hi_key) = get(format!("{hi_key}_per_timestep"))?;
            let dim = lo.first().map(Vec::len).unwrap_or(0);
            check_len(field, &hi_key, hi.len(), lo.len())?;
            let mut flo = Vec::with_capacity(lo.len() * dim);
            let mut fhi = Vec::with_capacity(lo.len() * dim);
            for (row_lo, row_hi) in lo.iter().zip(hi) {
                check_len(field, &lo_key, row_lo.len(), dim)?;
                check_len(field, &hi_key, row_hi.len(), dim)?;
                flo.extend(to_f32(row_lo));
                fhi.extend(to_f32(row_hi));
            }
            (flo, fhi, dim, lo.len())
        }
    };
    if dim == 0 || rows == 0 {
        return Err(PolicyError::BadStatsShape {
            field: field.into(),
            key: center_key.into(),
            reason: "empty statistics".into(),
        });
    }
    let eps = config.epsilon as f32;
    let recenter = params.centered_norm && config.method != NormalizationMethod::Std;
    let mut center = Vec::with_capacity(lo.len());
    let mut scale = Vec::with_capacity(lo.len());
    for (&l, &h) in lo.iter().zip(&hi) {
        let (mut c, mut s) = if config.method == NormalizationMethod::Std {
            (l, h)
        } else {
            (l, h - l)
        };
        if recenter {
            c += 0.5 * s;
            s *= 0.5;
        }
        // torch.clamp(min=eps) keeps NaN, which f32::max would replace.
        if s < eps {
            s = eps;
        }
        center.push(c);
        scale.push(s);
    }
    Ok(FieldNormalization {
        config,
        dim,
        stats_timesteps: rows,
        center,
        scale,
    })
}

fn check_len(field: &str, key: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(PolicyError::BadStatsShape {
            field: field.into(),
            key: key.into(),
            reason: format!("length {got}, expected {want}"),
        })
    }
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::FieldStats;

    fn params(method: &str, scope: &str, eps: f64, centered: bool) -> NormalizationParams {
        let text = format!(
            "enabled: true\nmethod: {method}\nscope: {scope}\nepsilon: {eps}\ncentered_norm: {centered}\n\
             field_configs: {{}}\ninclude_fields: [robot__action__x, robot__action__mask]\nlowdim_past_timesteps: 1\n\
             lowdim_future_timesteps: 1\n"
        );
        NormalizationParams::from_yaml_str(&text, "test").unwrap()
    }

    fn stats() -> Stats {
        let entry = FieldStats {
            mean: Some(vec![1.0, 2.0]),
            std: Some(vec![0.5, 0.001]),
            min: Some(vec![0.0, 2.0]),
            max: Some(vec![4.0, 2.0]),
            percentile_1_per_timestep: Some(vec![vec![0.0, 1.0], vec![1.0, 1.0], vec![2.0, 1.0]]),
            percentile_99_per_timestep: Some(vec![
                vec![2.0, 1.0],
                vec![3.0, 1.004],
                vec![6.0, 1.0],
            ]),
            ..Default::default()
        };
        Stats {
            fields: [("robot__action__x".to_string(), entry)]
                .into_iter()
                .collect(),
        }
    }

    #[test]
    fn epsilon_floored_scales_round_trip() {
        let n = RoboticsNormalizer::new(params("std", "global", 0.01, true), stats()).unwrap();
        let f = n.field_normalization("robot__action__x").unwrap().unwrap();
        assert_eq!(f.scale, vec![0.5, 0.01]);
        let shape = WindowShape {
            batch: 1,
            timesteps: 2,
            dim: 2,
        };
        let x = [1.5f32, 2.003, -3.0, 1.99];
        let y = n.normalize("robot__action__x", &x, shape, Some(0)).unwrap();
        assert!((y[1] - 0.3).abs() < 1e-4, "{y:?}");
        let back = n
            .denormalize("robot__action__x", &y, shape, Some(0))
            .unwrap();
        for (a, b) in x.iter().zip(&back) {
            assert!((a - b).abs() < 1e-6, "{x:?} vs {back:?}");
        }
    }

    #[test]
    fn centered_percentiles_map_the_range_to_unit_interval() {
        let n = RoboticsNormalizer::new(
            params("percentile_1_99", "per_timestep", 0.01, true),
            stats(),
        )
        .unwrap();
        let shape = WindowShape {
            batch: 1,
            timesteps: 1,
            dim: 2,
        };
        // anchor 0 of a 1-step window is stats row 1 (stats anchor 1).
        let y = n
            .normalize("robot__action__x", &[1.0, 1.002], shape, Some(0))
            .unwrap();
        assert_eq!(y[0], -1.0);
        // Scale 0.002 is floored to 0.01.
        assert!((y[1] - 0.0).abs() < 1e-5, "{y:?}");
    }

    #[test]
    fn windows_beyond_the_stats_are_refused() {
        let n = RoboticsNormalizer::new(
            params("percentile_1_99", "per_timestep", 0.01, true),
            stats(),
        )
        .unwrap();
        let shape = WindowShape {
            batch: 1,
            timesteps: 4,
            dim: 2,
        };
        let err = n
            .normalize("robot__action__x", &[0.0; 8], shape, Some(0))
            .unwrap_err();
        assert!(
            matches!(
                err,
                PolicyError::WindowOutOfRange {
                    start: 1,
                    end: 5,
                    ..
                }
            ),
            "{err}"
        );
        let err = n
            .normalize("robot__action__x", &[0.0; 8], shape, Some(2))
            .unwrap_err();
        assert!(
            matches!(
                err,
                PolicyError::WindowOutOfRange {
                    start: -1,
                    end: 3,
                    ..
                }
            ),
            "{err}"
        );
        // A 2-step window with anchor 0 fits rows [1, 3).
        let shape = WindowShape {
            batch: 1,
            timesteps: 2,
            dim: 2,
        };
        assert!(n
            .normalize("robot__action__x", &[0.0; 4], shape, Some(0))
            .is_ok());
        let err = n
            .normalize("robot__action__x", &[0.0; 4], shape, None)
            .unwrap_err();
        assert!(matches!(err, PolicyError::WindowOutOfRange { .. }), "{err}");
    }

    #[test]
    fn missing_stats_and_unknown_fields_are_errors() {
        let mut p = params("std", "global", 0.01, true);
        p.include_fields.push("robot__action__y".into());
        let err = RoboticsNormalizer::new(p, stats()).unwrap_err();
        assert!(
            matches!(err, PolicyError::MissingStatsField { ref field } if field == "robot__action__y")
        );

        let err = RoboticsNormalizer::new(params("min_max", "per_timestep", 0.01, true), stats())
            .unwrap_err();
        assert!(
            matches!(err, PolicyError::MissingStatsKey { ref key, .. } if key == "min_per_timestep"),
            "{err}"
        );

        let n = RoboticsNormalizer::new(params("std", "global", 0.01, true), stats()).unwrap();
        let shape = WindowShape {
            batch: 1,
            timesteps: 1,
            dim: 2,
        };
        let err = n
            .normalize("robot__action__typo", &[0.0; 2], shape, None)
            .unwrap_err();
        assert!(matches!(err, PolicyError::UnknownField { .. }));
        // Mask fields are skipped even when included, without stats.
        assert_eq!(
            n.normalize("robot__action__mask", &[3.0, 4.0], shape, None)
                .unwrap(),
            vec![3.0, 4.0]
        );
    }

    #[test]
    fn substring_fallback_takes_the_first_matching_key() {
        let mut p = params("std", "global", 0.01, true);
        let fc = |m| FieldNormalizationParams {
            enabled: true,
            method: m,
            scope: NormalizationScope::Global,
            epsilon: 0.001,
        };
        p.field_configs = vec![
            (
                "robot__action__x_relative_other".into(),
                fc(NormalizationMethod::MinMax),
            ),
            (
                "robot__action__x".into(),
                fc(NormalizationMethod::Percentile5To95),
            ),
            ("action".into(), fc(NormalizationMethod::Std)),
        ];
        assert_eq!(
            field_config(&p, "robot__action__x_relative").method,
            NormalizationMethod::Percentile5To95
        );
        assert_eq!(
            field_config(&p, "robot__action__y").method,
            NormalizationMethod::Std
        );
        assert_eq!(field_config(&p, "robot__action__y").epsilon, 0.001);
        assert_eq!(field_config(&p, "robot__actual__y").epsilon, 0.01);
    }
}

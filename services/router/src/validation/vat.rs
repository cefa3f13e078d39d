//! Request validation for VAT models (`config.json` + `eval_config.yaml`; shared/spec/vat.md §2,
//! §12): a request's tensors and task fields in, its checked tensors and resolved task id out.
//!
//! | input | rule |
//! |---|---|
//! | tensor `images` | f32 or bf16, shape exactly `[cameras, 3, img_size, img_size]`, finite (pixels normalised as the model's transform does) |
//! | `task_id` | in `0..num_tasks` (the task-embedding rows) |
//! | `instruction` | used when `task_id` is absent: an exact entry of the suite's table, resolved here to its id |
//!
//! A VAT request needs a `task_id` or an `instruction`; when it has both and the suite has a
//! table, they must name the same task (a mismatch is a client bug that would otherwise run
//! another task's policy). The resolved id travels in every batch item; the instruction travels
//! too, and the vat worker applies the same rules again. Only the model's own image size is
//! accepted: the reference resizes other sizes with PIL's antialiased bicubic, which the mesh
//! does not reproduce. VAT draws no noise, so no seed is made up for it.

use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::WireTensor;

use super::{check_finite, check_float, invalid, take};
use crate::model::VatRules;
use crate::RouterError;

/// Checks a VAT request's tensors: exactly `images`, of the model's cameras and size.
pub(super) fn validate_vat(
    rules: &VatRules,
    mut tensors: Vec<WireTensor>,
) -> Result<Vec<WireTensor>, RouterError> {
    if let Some(extra) = tensors.iter().find(|t| t.name != names::IMAGES) {
        return Err(invalid(
            &extra.name,
            format!("only {} (a VAT request)", names::IMAGES),
            "a tensor this model does not take",
        ));
    }
    let images = take(&mut tensors, names::IMAGES)?;
    check_float(&images)?;
    let want = [rules.cameras, 3, rules.img_size, rules.img_size];
    if images.shape != want {
        return Err(invalid(
            names::IMAGES,
            format!(
                "shape {want:?}: {} cameras (agentview, wrist) at the model's {}×{}",
                rules.cameras, rules.img_size, rules.img_size
            ),
            format!("shape {:?}", images.shape),
        ));
    }
    check_finite(&images)?;
    Ok(vec![images])
}

/// The task id a VAT request runs: its `task_id` (in range, and agreeing with its instruction
/// when both are given and the suite has a table), else its instruction's id in the table.
pub(super) fn resolve_task(
    rules: &VatRules,
    task_id: Option<u32>,
    instruction: Option<&str>,
) -> Result<u32, RouterError> {
    let rows = rules.num_tasks;
    let shown = |text: &str| text.chars().take(120).collect::<String>();
    let lookup = |text: &str| -> Result<u32, RouterError> {
        let Some(table) = &rules.tasks else {
            return Err(RouterError::InvalidField {
                field: "instruction",
                expected: format!(
                    "a task_id instead: the model's suite ({}) has no instruction table",
                    rules.suite.as_deref().unwrap_or("none")
                ),
                actual: shown(text),
            });
        };
        match table.lookup(text) {
            Ok(id) if (id as usize) < rows => Ok(id),
            _ => Err(RouterError::InvalidField {
                field: "instruction",
                expected: format!(
                    "one of the {} instructions of suite `{}` (exact match)",
                    table.len(),
                    table.suite()
                ),
                actual: shown(text),
            }),
        }
    };
    match (task_id, instruction) {
        (Some(id), _) if id as usize >= rows => Err(RouterError::InvalidField {
            field: "task_id",
            expected: format!("a task id in 0..{rows} (the task-embedding rows)"),
            actual: id.to_string(),
        }),
        (Some(id), Some(text)) if rules.tasks.is_some() => {
            let named = lookup(text)?;
            if named == id {
                Ok(id)
            } else {
                Err(RouterError::InvalidField {
                    field: "instruction",
                    expected: format!("the instruction of the request's task_id {id}"),
                    actual: format!("{} (task {named})", shown(text)),
                })
            }
        }
        (Some(id), _) => Ok(id),
        (None, Some(text)) => lookup(text),
        (None, None) => Err(RouterError::InvalidField {
            field: "task_id",
            expected: "a task_id or an instruction (a VAT request names its task)".to_owned(),
            actual: "neither".to_owned(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use vla_mesh_protocol::{DType, InferRequest};

    use super::*;
    use crate::model::tests::vat_spec;
    use crate::model::{ModelFamily, ModelSpec};
    use crate::validation::tests::{expect_invalid, run};
    use crate::validation::{validate, ValidRequest};

    /// A valid vat_tiny request: constant images, task id 3.
    fn vat_request(spec: &ModelSpec, fill: f32) -> (InferRequest, Vec<WireTensor>) {
        let ModelFamily::Vat(r) = &spec.family else {
            panic!("not a VAT spec: {spec:?}")
        };
        let n = r.cameras * 3 * r.img_size * r.img_size;
        let images = WireTensor::from_f32(
            names::IMAGES,
            vec![r.cameras, 3, r.img_size, r.img_size],
            &vec![fill; n],
        )
        .unwrap();
        let request = InferRequest {
            model: spec.id.clone(),
            robot_id: "arm-1".into(),
            request_id: 5,
            timeout_ms: 300,
            noise_seed: None,
            task_id: Some(3),
            instruction: None,
        };
        (request, vec![images])
    }

    fn expect_field(result: Result<ValidRequest, RouterError>, field: &str, needle: &str) {
        match result {
            Err(err @ RouterError::InvalidField { .. }) => {
                let RouterError::InvalidField { field: f, .. } = &err else {
                    unreachable!()
                };
                assert_eq!(*f, field, "{err}");
                assert_eq!(err.code(), vla_mesh_protocol::ErrorCode::InvalidRequest);
                assert!(err.to_string().contains(needle), "{err} lacks {needle:?}");
            }
            other => panic!("expected InvalidField for {field}, got {other:?}"),
        }
    }

    #[test]
    fn a_vat_request_passes_with_a_task_id_or_an_instruction_and_draws_no_seed() {
        let Some(spec) = vat_spec() else {
            return;
        };
        let (mut request, tensors) = vat_request(&spec, 0.5);
        let fresh = || -> u64 { panic!("a VAT request must not draw a noise seed") };
        let valid = validate(
            request.clone(),
            tensors.clone(),
            &spec,
            Duration::from_secs(1),
            fresh,
        )
        .unwrap();
        assert_eq!((valid.task_id, valid.noise_seed), (Some(3), 0));
        assert_eq!(valid.tensors.len(), 1);
        request.task_id = None;
        request.instruction =
            Some("pick up the black bowl from table center and place it on the plate".into());
        let valid = run(&spec, request.clone(), tensors.clone()).unwrap();
        assert_eq!(valid.task_id, Some(7));
        assert_eq!(valid.instruction, request.instruction);
        // Both given and agreeing is fine; bf16 images are kept as bf16.
        request.task_id = Some(7);
        let bf16 = WireTensor::from_f32_as_bf16(
            "images",
            tensors[0].shape.clone(),
            &vec![0.5; tensors[0].numel()],
        )
        .unwrap();
        let valid = run(&spec, request, vec![bf16]).unwrap();
        assert_eq!(valid.tensors[0].dtype, DType::Bf16);
    }

    #[test]
    fn vat_requests_with_wrong_cameras_size_task_or_tensors_are_refused() {
        let Some(spec) = vat_spec() else {
            return;
        };
        let (request, tensors) = vat_request(&spec, 0.5);
        for shape in [
            vec![1, 3, 224, 224],
            vec![3, 3, 224, 224],
            vec![2, 3, 256, 256],
            vec![2, 3, 224],
        ] {
            let n = shape.iter().product::<usize>();
            let bad = WireTensor::from_f32("images", shape, &vec![0.0; n]).unwrap();
            expect_invalid(
                run(&spec, request.clone(), vec![bad]),
                "images",
                "[2, 3, 224, 224]",
            );
        }
        let mut nan = tensors[0].to_f32().unwrap();
        nan[17] = f32::NAN;
        let bad = WireTensor::from_f32("images", tensors[0].shape.clone(), &nan).unwrap();
        expect_invalid(
            run(&spec, request.clone(), vec![bad]),
            "images",
            "flat index 17",
        );
        let mut extra = tensors.clone();
        extra.push(WireTensor::from_f32("proprio", vec![8], &[0.0; 8]).unwrap());
        expect_invalid(run(&spec, request.clone(), extra), "proprio", "only images");
        expect_invalid(run(&spec, request.clone(), vec![]), "images", "missing");

        let mut r = request.clone();
        r.task_id = Some(30);
        expect_field(run(&spec, r, tensors.clone()), "task_id", "0..30");
        let mut r = request.clone();
        r.task_id = None;
        expect_field(run(&spec, r.clone(), tensors.clone()), "task_id", "neither");
        r.instruction =
            Some("Pick up the black bowl on the stove and place it on the plate".into());
        expect_field(
            run(&spec, r, tensors.clone()),
            "instruction",
            "suite `libero_spatial`",
        );
        let mut r = request;
        r.task_id = Some(2);
        r.instruction =
            Some("pick up the black bowl on the stove and place it on the plate".into());
        expect_field(run(&spec, r, tensors), "instruction", "(task 1)");
    }
}

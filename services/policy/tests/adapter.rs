//! `adapter_trace.json`: the full 32-call run of the reference `InferenceDiffusionPolicy` with
//! `PolicyDataAdapter` (open_loop_steps 8, thresholds 0.6/0.4), replayed through
//! [`PolicySession`] with the trace's recorded model chunks.
//!
//! Checked per call: cadence and counter, past_mask, the executed action (1e-12), the gripper
//! hysteresis (exact), the absolute action buffer (1e-12) and its mask, the remaining-action
//! count and the instruction. Per replan: the exact model inputs (1e-6), the f32 lowdim windows
//! before normalization, the reference, the inpainting of the returned chunk, the buffer after
//! decoding, the image slots (provenance and uint8 sums), the pixel_values shape and per-image
//! means from the fast SmolVLM processor, and the processor text.

mod common;

use std::collections::BTreeMap;
use std::sync::Arc;

use common::{assert_close, policy_io_dir, widen};
use serde_json::Value;
use vla_policy::{
    ArmPose, CheckpointConfigs, ModelInputs, Observation, PolicyOptions, PolicySession, PolicySpec,
    PosesAndGrippers, RgbImage, SmolVlmImageConfig, TextPipeline,
};

fn nums(v: &Value) -> Vec<f64> {
    fn walk(v: &Value, out: &mut Vec<f64>) {
        match v {
            Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            Value::Number(n) => out.push(n.as_f64().unwrap()),
            Value::Bool(b) => out.push(*b as u8 as f64),
            other => panic!("not numeric: {other}"),
        }
    }
    let mut out = Vec::new();
    walk(v, &mut out);
    out
}

fn bools(v: &Value) -> Vec<bool> {
    nums(v).into_iter().map(|x| x != 0.0).collect()
}

fn poses_and_grippers(v: &Value) -> PosesAndGrippers {
    let mut out = PosesAndGrippers::default();
    for (name, p) in v["poses"].as_object().unwrap() {
        let t = nums(&p["translation"]);
        let r = nums(&p["rotation_row_major"]);
        let rotation = [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]];
        out.poses.insert(
            name.clone(),
            ArmPose {
                translation: [t[0], t[1], t[2]],
                rotation,
            },
        );
    }
    for (name, g) in v["grippers"].as_object().unwrap() {
        out.grippers.insert(name.clone(), g.as_f64().unwrap());
    }
    out
}

/// `img[y,x,c] = (x*(3+cam) + y*(5+c) + 37*call + 11*cam + 80*c) % 256`.
fn camera_image(call: u64, cam: u64, h: u32, w: u32) -> RgbImage {
    let mut data = Vec::with_capacity((h * w * 3) as usize);
    for y in 0..h as u64 {
        for x in 0..w as u64 {
            for c in 0..3u64 {
                data.push(
                    ((x * (3 + cam) + y * (5 + c) + 37 * call + 11 * cam + 80 * c) % 256) as u8,
                );
            }
        }
    }
    RgbImage::from_raw("trace camera", w, h, 3, data).unwrap()
}

fn observation(v: &Value) -> Observation {
    let mut images = BTreeMap::new();
    for (cam, spec) in v["images"].as_object().unwrap() {
        let shape = nums(&spec["shape_hwc"]);
        let img = camera_image(
            spec["formula_call"].as_u64().unwrap(),
            spec["cam_index"].as_u64().unwrap(),
            shape[0] as u32,
            shape[1] as u32,
        );
        images.insert(cam.clone(), img);
    }
    Observation {
        actual: poses_and_grippers(&v["actual"]),
        desired: poses_and_grippers(&v["desired"]),
        images,
        language_instruction: v["language_instruction"].as_str().unwrap().to_string(),
    }
}

fn spec(dir: &std::path::Path, trace: &Value) -> PolicySpec {
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let image_config =
        SmolVlmImageConfig::from_json_str(&meta["images"]["preprocessor_config_used"].to_string())
            .unwrap();
    let cfg = &trace["config"];
    let options = PolicyOptions {
        open_loop_steps: cfg["open_loop_steps"].as_u64().unwrap() as usize,
        gripper_open_threshold: cfg["gripper_debounce_open_threshold"].as_f64().unwrap(),
        gripper_close_threshold: cfg["gripper_debounce_close_threshold"].as_f64().unwrap(),
    };
    assert_eq!(options, PolicyOptions::lbm_launch_defaults());
    let configs = CheckpointConfigs::load(dir).unwrap();
    // The trace's processor had no chat template: the reference's fallback text is expected.
    PolicySpec::new(
        configs,
        image_config,
        TextPipeline::RenderOnly(None),
        options,
    )
    .unwrap()
}

fn check_action(what: &str, got: &PosesAndGrippers, want: &Value) {
    let want = poses_and_grippers(want);
    assert_eq!(
        got.poses.keys().collect::<Vec<_>>(),
        want.poses.keys().collect::<Vec<_>>(),
        "{what}: robots"
    );
    for (name, w) in &want.poses {
        let g = &got.poses[name];
        assert_close(
            &format!("{what} {name} translation"),
            &g.translation,
            &w.translation,
            1e-12,
            0.0,
        );
        let (gr, wr): (Vec<f64>, Vec<f64>) = (
            g.rotation.iter().flatten().copied().collect(),
            w.rotation.iter().flatten().copied().collect(),
        );
        assert_close(&format!("{what} {name} rotation"), &gr, &wr, 1e-12, 0.0);
    }
    assert_eq!(
        got.grippers, want.grippers,
        "{what}: grippers must be exact"
    );
}

fn check_model_inputs(call: u64, inputs: &ModelInputs, mc: &Value) {
    let what = |s: &str| format!("call {call} {s}");
    assert_eq!(inputs.actions_shape, [11, 20]);
    assert_eq!(inputs.proprioception_shape, [3, 18]);
    assert_close(
        &what("actions"),
        &widen(&inputs.actions),
        &nums(&mc["actions_normalized"]),
        1e-6,
        1e-6,
    );
    assert_close(
        &what("proprioception"),
        &widen(&inputs.proprioception),
        &nums(&mc["proprioception_normalized"]),
        1e-6,
        1e-6,
    );
    assert_eq!(
        inputs.past_mask,
        bools(&mc["past_mask"]),
        "{}",
        what("past_mask")
    );

    let shape: Vec<usize> = nums(&mc["pixel_values_shape"])
        .iter()
        .map(|&x| x as usize)
        .collect();
    assert_eq!(
        shape[1..].to_vec(),
        inputs.pixel_values.shape.to_vec(),
        "{}",
        what("pixel_values shape")
    );
    let per = inputs.pixel_values.shape[1..].iter().product::<usize>();
    for (i, want) in nums(&mc["pixel_values_mean_per_image"]).iter().enumerate() {
        let chunk = &inputs.pixel_values.data[i * per..(i + 1) * per];
        let mean = chunk.iter().map(|&v| v as f64).sum::<f64>() / per as f64;
        assert!(
            (mean - want).abs() < 1e-6,
            "{}: image {i} mean {mean} vs {want}",
            what("pixel_values")
        );
    }
    let slots = mc["image_slots"].as_array().unwrap();
    assert_eq!(slots.len(), inputs.images.len());
    for ((slot, img), got) in slots.iter().zip(&inputs.images).zip(&inputs.image_slots) {
        assert_eq!(got.name, slot["name"].as_str().unwrap());
        assert_eq!(got.processed, slot["processed"].as_bool().unwrap());
        assert_eq!(
            img.byte_sum(),
            slot["crop_u8_sum"].as_u64().unwrap(),
            "{} {}",
            what("image"),
            got.name
        );
    }
    assert_eq!(
        inputs.prompt_text,
        mc["processor_text"][0].as_str().unwrap(),
        "{}",
        what("processor text")
    );
    assert!(inputs.input_ids.is_empty());
}

#[test]
fn the_32_call_trace_is_reproduced() {
    let Some(dir) = policy_io_dir() else { return };
    let trace: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("adapter_trace.json")).unwrap())
            .unwrap();
    let spec = Arc::new(spec(&dir, &trace));
    let layout: Vec<String> = trace["config"]["absolute_action_layout_of_buffers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let ours: Vec<String> = spec
        .action_fields()
        .iter()
        .map(|f| f.mapping.absolute.clone())
        .collect();
    assert_eq!(ours, layout);

    let mut session = PolicySession::new(Arc::clone(&spec));
    let calls = trace["calls"].as_array().unwrap();
    assert_eq!(calls.len(), 32);
    let mut replans = 0;
    for c in calls {
        let call = c["global_call"].as_u64().unwrap();
        if c["call_in_episode"].as_u64().unwrap() == 1 {
            session.reset();
        }
        assert_eq!(
            session.open_loop_counter() as u64,
            c["open_loop_counter_before"].as_u64().unwrap(),
            "call {call} counter"
        );
        let obs = observation(&c["observation"]);
        let mc = &c["model_call"];
        let mut called = false;
        let out = session
            .step(&obs, |inputs: ModelInputs| -> Result<Vec<f32>, String> {
                called = true;
                check_model_inputs(call, &inputs, mc);
                // The stub inpaints past rows: where(past_mask, actions, fixed_chunk).
                let fixed = nums(&mc["fixed_chunk_normalized"]);
                let returned = nums(&mc["returned_chunk_normalized"]);
                let a = inputs.actions_shape[1];
                let inpainted: Vec<f64> = fixed
                    .iter()
                    .enumerate()
                    .map(|(i, &f)| {
                        if inputs.past_mask[i / a] {
                            inputs.actions[i] as f64
                        } else {
                            f
                        }
                    })
                    .collect();
                assert_close(
                    &format!("call {call} inpainted chunk"),
                    &inpainted,
                    &returned,
                    1e-6,
                    1e-6,
                );
                Ok(returned.iter().map(|&v| v as f32).collect())
            })
            .unwrap();
        assert_eq!(
            called,
            c["replanned"].as_bool().unwrap(),
            "call {call} cadence"
        );
        assert_eq!(out.replanned, called);
        assert_eq!(
            out.open_loop_counter as u64,
            c["open_loop_counter_after"].as_u64().unwrap(),
            "call {call}"
        );
        assert_eq!(
            session.past_mask(),
            &bools(&c["past_mask_after_step_observations"])[..],
            "call {call} past_mask"
        );
        assert_eq!(
            session.language_instruction(),
            c["language_instruction_in_adapter"].as_str().unwrap()
        );

        if let Some(rec) = &out.replan {
            replans += 1;
            for (name, v) in mc["reference"].as_object().unwrap() {
                assert_eq!(rec.reference[name], nums(v), "call {call} reference {name}");
            }
            let want_lowdim = mc["lowdim_before_normalization_f32"].as_object().unwrap();
            assert_eq!(rec.lowdim_before_normalization.len(), want_lowdim.len());
            for (name, vals) in &rec.lowdim_before_normalization {
                assert_close(
                    &format!("call {call} lowdim {name}"),
                    &widen(vals),
                    &nums(&want_lowdim[name]),
                    1e-9,
                    0.0,
                );
            }
            let after: Vec<f64> = rec
                .action_buffer_after_update
                .iter()
                .flatten()
                .copied()
                .collect();
            assert_close(
                &format!("call {call} buffer after update"),
                &after,
                &nums(&mc["action_buffer_after_update_abs"]),
                1e-12,
                0.0,
            );
        }

        check_action(&format!("call {call} action"), &out.action, &c["action"]);
        let dec = &c["gripper_debounce"][0];
        assert_eq!(out.gripper_decisions.len(), 2);
        for d in &out.gripper_decisions {
            assert_eq!(
                d.raw,
                dec["raw"][&d.field].as_f64().unwrap(),
                "call {call} raw {}",
                d.field
            );
            assert_eq!(
                d.state_before,
                dec["state_before"].get(&d.field).and_then(|v| v.as_bool()),
                "call {call} {}",
                d.field
            );
            assert_eq!(
                d.state_after,
                dec["state_after"][&d.field].as_bool().unwrap(),
                "call {call} {}",
                d.field
            );
            assert_eq!(
                d.snapped,
                dec["snapped"][&d.field].as_f64().unwrap(),
                "call {call} {}",
                d.field
            );
            assert_eq!(
                session.gripper_state(&d.field),
                c["gripper_state_after"][&d.field].as_bool()
            );
        }
        let buf: Vec<f64> = session.action_buffer().iter().flatten().copied().collect();
        assert_close(
            &format!("call {call} buffer after call"),
            &buf,
            &nums(&c["action_buffer_after_call_abs"]),
            1e-12,
            0.0,
        );
        assert_eq!(
            session.action_buffer_mask(),
            &bools(&c["action_buffer_mask_after_call"])[..],
            "call {call} mask"
        );
        let (rem, slots) = session.remaining_actions_in_buffer();
        assert_eq!(
            vec![rem as f64, slots as f64],
            nums(&c["remaining_actions_in_buffer"]),
            "call {call} remaining"
        );
    }
    assert_eq!(replans, 4, "replans at calls 8, 15, 22 and 31");
}

// ---------------------------------------------------------------------------------------------
// Beyond the trace: failure handling and configurations the trace does not reach.

fn fixture_spec(
    edit: impl FnOnce(&mut CheckpointConfigs, &mut PolicyOptions),
) -> Option<(Arc<PolicySpec>, Vec<Observation>)> {
    let dir = policy_io_dir()?;
    let trace: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("adapter_trace.json")).unwrap())
            .unwrap();
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let image_config =
        SmolVlmImageConfig::from_json_str(&meta["images"]["preprocessor_config_used"].to_string())
            .unwrap();
    let mut configs = CheckpointConfigs::load(&dir).unwrap();
    let mut options = PolicyOptions::lbm_launch_defaults();
    edit(&mut configs, &mut options);
    let spec = PolicySpec::new(
        configs,
        image_config,
        TextPipeline::RenderOnly(None),
        options,
    )
    .unwrap();
    let obs = trace["calls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| observation(&c["observation"]))
        .collect();
    Some((Arc::new(spec), obs))
}

fn zero_chunk(inputs: ModelInputs) -> Result<Vec<f32>, String> {
    Ok(vec![0.0; inputs.actions.len()])
}

#[test]
fn a_failed_model_call_leaves_the_buffer_and_replans_next_step() {
    let Some((spec, obs)) = fixture_spec(|_, _| {}) else {
        return;
    };
    let mut s = PolicySession::new(spec);
    for o in &obs[..7] {
        assert!(!s.step(o, zero_chunk).unwrap().replanned);
    }
    let before = s.action_buffer().to_vec();
    let err = s
        .step(&obs[7], |_| Err::<Vec<f32>, _>("link down".to_string()))
        .unwrap_err();
    assert!(matches!(err, vla_policy::StepError::Model(ref m) if m == "link down"));
    assert_eq!(s.action_buffer(), &before[..]);
    assert_eq!(s.open_loop_counter(), 7);
    let out = s.step(&obs[8], zero_chunk).unwrap();
    assert!(out.replanned, "the replan is retried on the next step");
    assert_eq!(out.open_loop_counter, 1);
}

#[test]
fn a_chunk_of_the_wrong_size_is_refused() {
    let Some((spec, obs)) = fixture_spec(|_, o| o.open_loop_steps = 1) else {
        return;
    };
    let mut s = PolicySession::new(spec);
    let err = s
        .step(&obs[0], |i: ModelInputs| {
            Ok::<_, String>(vec![0.0; i.actions.len() + 3])
        })
        .unwrap_err();
    assert!(
        matches!(
            err,
            vla_policy::StepError::Policy(vla_policy::PolicyError::BadModelOutput {
                actual: 223,
                ..
            })
        ),
        "{err}"
    );
    // Too long (12 timesteps of 20).
    let err = s
        .step(&obs[1], |_| Ok::<_, String>(vec![0.0; 240]))
        .unwrap_err();
    assert!(matches!(
        err,
        vla_policy::StepError::Policy(vla_policy::PolicyError::BadModelOutput { .. })
    ));
    // Short chunks are padded with their last row, and the mask marks the padding stale.
    let out = s
        .step(&obs[2], |_| Ok::<_, String>(vec![0.0; 5 * 20]))
        .unwrap();
    assert!(out.replanned);
    assert_eq!(
        s.action_buffer_mask(),
        &[true, true, true, true, false, false, false, false, false, false, false]
    );
}

#[test]
fn replanning_on_the_first_call_feeds_the_raw_reset_frames_as_t_minus_1() {
    let Some((spec, obs)) = fixture_spec(|_, o| o.open_loop_steps = 1) else {
        return;
    };
    let mut s = PolicySession::new(spec);
    let mut seen = None;
    s.step(&obs[0], |i: ModelInputs| {
        seen = Some((
            i.image_slots.clone(),
            i.images
                .iter()
                .map(|m| (m.width(), m.height()))
                .collect::<Vec<_>>(),
            i.pixel_values.shape,
        ));
        zero_chunk(i)
    })
    .unwrap();
    let (slots, sizes, shape) = seen.expect("replanned on call 1");
    assert!(slots[..4].iter().all(|s| !s.processed) && slots[4..].iter().all(|s| s.processed));
    assert!(
        sizes[..4].iter().all(|&wh| wh == (80, 60))
            && sizes[4..].iter().all(|&wh| wh == (224, 224))
    );
    assert_eq!(shape, [8, 3, 512, 512]);
}

#[test]
fn missing_cameras_are_dropped_or_padded_like_the_reference() {
    let Some((spec, mut obs)) = fixture_spec(|_, o| o.open_loop_steps = 2) else {
        return;
    };
    for o in &mut obs {
        o.images.remove("wrist_left_plus");
    }
    let mut s = PolicySession::new(Arc::clone(&spec));
    s.step(&obs[0], zero_chunk).unwrap();
    let mut n = 0;
    s.step(&obs[1], |i: ModelInputs| {
        n = i.images.len();
        assert_eq!(i.prompt_text.matches("<image>").count(), 6);
        zero_chunk(i)
    })
    .unwrap();
    assert_eq!(n, 6);

    let Some((spec, _)) = fixture_spec(|c, o| {
        c.data.pad_missing_images = true;
        o.open_loop_steps = 2;
    }) else {
        return;
    };
    let mut s = PolicySession::new(spec);
    s.step(&obs[0], zero_chunk).unwrap();
    s.step(&obs[1], |i: ModelInputs| {
        assert_eq!(i.images.len(), 8);
        let padded: Vec<bool> = i.images.iter().map(|m| m.byte_sum() == 0).collect();
        assert_eq!(
            padded,
            [false, false, true, false, false, false, true, false]
        );
        zero_chunk(i)
    })
    .unwrap();
}

#[test]
fn a_missing_arm_is_a_named_error() {
    let Some((spec, mut obs)) = fixture_spec(|_, _| {}) else {
        return;
    };
    obs[0].actual.poses.remove("right::panda");
    let err = PolicySession::new(spec)
        .step(&obs[0], zero_chunk)
        .unwrap_err();
    assert!(err.to_string().contains("right::panda"), "{err}");
}

#[test]
fn unconvertible_field_layouts_are_refused_up_front() {
    let dir = match policy_io_dir() {
        Some(d) => d,
        None => return,
    };
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let image_config = || {
        SmolVlmImageConfig::from_json_str(&meta["images"]["preprocessor_config_used"].to_string())
            .unwrap()
    };
    let build = |edit: &dyn Fn(&mut CheckpointConfigs)| {
        let mut c = CheckpointConfigs::load(&dir).unwrap();
        edit(&mut c);
        PolicySpec::new(
            c,
            image_config(),
            TextPipeline::RenderOnly(None),
            PolicyOptions::lbm_launch_defaults(),
        )
    };
    // Only the xyz of a pose group relative: the reference would fail at decode.
    let err = build(&|c| {
        let rel = c.stats.fields["robot__action__poses__left::panda__rot_6d_relative"].clone();
        c.stats
            .fields
            .insert("robot__action__poses__left::panda__rot_6d".into(), rel);
        c.data.action_fields[2] = "robot__action__poses__left::panda__rot_6d".into();
    })
    .unwrap_err();
    assert!(err.to_string().contains("pose group"), "{err}");
    // A relative pose field with no pose group at all.
    let err = build(&|c| c.data.pose_groups.clear()).unwrap_err();
    assert!(err.to_string().contains("pose group"), "{err}");
    // Joint-position fields are not mapped.
    let err = build(&|c| {
        c.data
            .proprioception_fields
            .push("robot__actual__joint_position__left::panda".into())
    })
    .unwrap_err();
    assert!(
        matches!(
            err,
            vla_policy::PolicyError::UnmappableField { .. }
                | vla_policy::PolicyError::MissingStatsField { .. }
        ),
        "{err}"
    );
    // A declared action_dim that the stats contradict.
    let err = build(&|c| c.data.action_dim = Some(21)).unwrap_err();
    assert!(err.to_string().contains("action_dim"), "{err}");
    // The HF default (splitting on, longest edge 2048) would tile each crop 4x4.
    let err = build(&|c| c.data.processor_kwargs.clear()).unwrap_err();
    assert!(err.to_string().contains("do_image_splitting"), "{err}");
    // Splitting with a 224 size override stays a single tile, as in the size224 variant.
    let ok = build(&|c| {
        c.data.processor_kwargs.clear();
        c.data.processor_kwargs.insert(
            "size".into(),
            serde_json::json!({"height": 224, "width": 224}),
        );
    });
    assert!(ok.is_ok(), "{:?}", ok.err());
}

#[test]
fn checkpoint_folders_missing_a_file_name_it() {
    let Some(dir) = policy_io_dir() else { return };
    let tmp = std::env::temp_dir().join(format!("vla-policy-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    for f in [
        "config_processor.yaml",
        "config_normalizer.yaml",
        "preprocessing_config.yaml",
    ] {
        std::fs::copy(dir.join(f), tmp.join(f)).unwrap();
    }
    let err = CheckpointConfigs::load(&tmp).unwrap_err();
    assert!(err.to_string().contains("stats.json"), "{err}");
    std::fs::write(tmp.join("stats.json"), "{\"x\": {\"mean\": [NaN]}}").unwrap();
    let err = CheckpointConfigs::load(&tmp).unwrap_err();
    assert!(err.to_string().contains("stats.json"), "{err}");
    let _ = std::fs::remove_dir_all(&tmp);
}

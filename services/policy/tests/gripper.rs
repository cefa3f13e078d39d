//! `adapter_trace.json → hysteresis_table`: the gripper debouncer at the exact 0.4 / 0.5 / 0.6
//! boundaries, with snap values from stats.json. Grippers are compared exactly.

mod common;

use common::policy_io_dir;
use vla_policy::config::{NormalizationParams, Stats};
use vla_policy::gripper::{GripperDebouncer, GripperField};
use vla_policy::RoboticsNormalizer;

#[test]
fn hysteresis_table_is_reproduced_exactly() {
    let Some(dir) = policy_io_dir() else { return };
    let trace: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("adapter_trace.json")).unwrap())
            .unwrap();
    let stats = Stats::from_file(&dir.join("stats.json")).unwrap();
    let params = NormalizationParams::from_file(&dir.join("config_normalizer.yaml")).unwrap();
    let norm = RoboticsNormalizer::new(params, stats).unwrap();

    let snaps = trace["config"]["gripper_snap_values_closed_open"]
        .as_object()
        .unwrap();
    let mut fields = Vec::new();
    for (name, pair) in snaps {
        let (closed, open) = norm.global_min_max(name).expect("gripper stats");
        assert_eq!(closed, pair[0].as_f64().unwrap(), "{name} closed");
        assert_eq!(open, pair[1].as_f64().unwrap(), "{name} open");
        fields.push(GripperField {
            field: name.clone(),
            snap_closed: closed,
            snap_open: open,
        });
    }
    let mut deb = GripperDebouncer::new(fields, 0.6, 0.4);

    let rows = trace["hysteresis_table"].as_array().unwrap();
    assert_eq!(rows.len(), 12);
    for row in rows {
        let step = row["step"].as_u64().unwrap();
        for (name, raw) in row["raw"].as_object().unwrap() {
            let d = deb
                .debounce(name, raw.as_f64().unwrap())
                .expect("field under hysteresis");
            assert_eq!(
                d.normalized,
                row["normalized_f64"][name].as_f64().unwrap(),
                "step {step} {name} u"
            );
            assert_eq!(
                d.state_before,
                row["state_before"].get(name).and_then(|v| v.as_bool()),
                "step {step} {name} before"
            );
            assert_eq!(
                d.state_after,
                row["state_after"][name].as_bool().unwrap(),
                "step {step} {name} after"
            );
            assert_eq!(
                d.snapped,
                row["snapped"][name].as_f64().unwrap(),
                "step {step} {name} snapped"
            );
        }
    }
}

//! Unit tests of state-dict selection and view materialisation on synthetic values; the golden
//! `.pt` fixtures are exercised in `tests/`.

use super::*;

fn desc(shape: Vec<usize>, stride: Vec<u64>, offset: u64) -> TensorDesc {
    TensorDesc {
        name: "t".into(),
        dtype: Dtype::I16,
        storage_key: "0".into(),
        storage_numel: 0,
        offset,
        shape,
        stride,
    }
}

/// Storage of i16 values 0, 1, 2, ... as bytes.
fn storage(n: i16) -> Vec<u8> {
    (0..n).flat_map(|v| v.to_le_bytes()).collect()
}

fn values(bytes: &[u8]) -> Vec<i16> {
    bytes
        .chunks_exact(2)
        .map(|c| i16::from_le_bytes([c[0], c[1]]))
        .collect()
}

#[test]
fn a_transposed_view_is_materialised_row_major() {
    // The transpose of a 2x3 matrix [[0,1,2],[3,4,5]]: shape [3,2], strides [1,3].
    let d = desc(vec![3, 2], vec![1, 3], 0);
    assert!(!is_contiguous(&d));
    assert_eq!(
        values(&materialise(&d, &storage(6)).unwrap()),
        vec![0, 3, 1, 4, 2, 5]
    );
}

#[test]
fn offsets_slices_and_broadcast_strides_are_honoured() {
    // Rows 1..3 of a 4x2 matrix, i.e. offset 2.
    let rows = desc(vec![2, 2], vec![2, 1], 2);
    assert_eq!(
        values(&materialise(&rows, &storage(8)).unwrap()),
        vec![2, 3, 4, 5]
    );
    // Column 1 of a 3x4 matrix: shape [3], stride [4], offset 1.
    let col = desc(vec![3], vec![4], 1);
    assert_eq!(
        values(&materialise(&col, &storage(12)).unwrap()),
        vec![1, 5, 9]
    );
    // An expanded row (stride 0): shape [2,3], strides [0,1].
    let expanded = desc(vec![2, 3], vec![0, 1], 0);
    assert_eq!(
        values(&materialise(&expanded, &storage(3)).unwrap()),
        vec![0, 1, 2, 0, 1, 2]
    );
    // A 3-d permutation: shape [2,2,2] with strides [1,4,2] over 0..8.
    let perm = desc(vec![2, 2, 2], vec![1, 4, 2], 0);
    assert_eq!(
        values(&materialise(&perm, &storage(8)).unwrap()),
        vec![0, 2, 4, 6, 1, 3, 5, 7]
    );
    // A scalar view at offset 5.
    let scalar = desc(vec![], vec![], 5);
    assert_eq!(values(&materialise(&scalar, &storage(6)).unwrap()), vec![5]);
}

#[test]
fn views_past_the_storage_end_are_rejected_before_reading() {
    let limits = ReadLimits::default();
    let d = desc(vec![3, 2], vec![1, 3], 0);
    check_view(&d, 6, &limits).unwrap();
    let err = check_view(&d, 5, &limits).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::StorageTooSmall { tensor, needed: 6, available: 5 } if tensor == "t"),
        "{err}"
    );
    let shifted = desc(vec![2], vec![1], 5);
    assert!(check_view(&shifted, 6, &limits).is_err());
    // A zero-size view needs no storage at all, whatever its strides.
    let empty = desc(vec![0, 32], vec![32, 1], 0);
    check_view(&empty, 0, &limits).unwrap();
    assert!(materialise(&empty, &[]).unwrap().is_empty());
    // Huge shapes overflow or exceed the tensor limit instead of allocating.
    let huge = desc(vec![usize::MAX, 4], vec![4, 1], 0);
    assert!(matches!(
        check_view(&huge, 8, &limits),
        Err(CheckpointError::TensorTooLarge { .. })
    ));
    let broadcast = desc(vec![1 << 40], vec![0], 0);
    assert!(matches!(
        check_view(&broadcast, 1, &limits),
        Err(CheckpointError::TensorTooLarge { .. })
    ));
}

#[test]
fn wrapper_prefixes_are_stripped_repeatedly_from_the_front_only() {
    assert_eq!(unwrap_name("_orig_mod.module._orig_mod.a.b"), "a.b");
    assert_eq!(unwrap_name("module.module.x"), "x");
    assert_eq!(unwrap_name("model.fc1.weight"), "model.fc1.weight");
    assert_eq!(unwrap_name("a.module.b"), "a.module.b");
}

fn s(x: &str) -> Value {
    Value::Str(x.to_string())
}

fn fake_tensor(key: &str) -> Value {
    let g = |m: &str, n: &str| Value::Global {
        module: m.into(),
        name: n.into(),
    };
    let pid = Value::Tuple(vec![
        s("storage"),
        g("torch", "FloatStorage"),
        s(key),
        s("cpu"),
        Value::Int(2),
    ]);
    Value::Call {
        callable: Box::new(g("torch._utils", "_rebuild_tensor_v2")),
        args: Box::new(Value::Tuple(vec![
            Value::PersistentId(Box::new(pid)),
            Value::Int(0),
            Value::Tuple(vec![Value::Int(2)]),
            Value::Tuple(vec![Value::Int(1)]),
            Value::Bool(false),
            Value::Dict(vec![]),
        ])),
    }
}

#[test]
fn auto_selection_follows_the_checkpoint_layouts() {
    let sd = Value::Dict(vec![(s("w"), fake_tensor("0"))]);
    let training = Value::Dict(vec![
        (s("checkpoint_num"), Value::Int(1)),
        (s("state_dict"), sd.clone()),
    ]);
    let ema = Value::Dict(vec![
        (s("ema_state_dict"), sd.clone()),
        (s("ema_optimization_step"), Value::Int(0)),
    ]);
    for root in [&training, &ema, &sd] {
        let chosen = select_state_dict(root, &TopLevelKey::Auto).unwrap();
        assert_eq!(chosen.len(), 1);
        assert_eq!(describe_tensors(chosen).unwrap()[0].storage_key, "0");
    }
    let both = Value::Dict(vec![
        (s("state_dict"), sd.clone()),
        (s("ema_state_dict"), sd.clone()),
    ]);
    let err = select_state_dict(&both, &TopLevelKey::Auto).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::StateDictNotFound { available, .. } if available.len() == 2),
        "{err}"
    );
    let other = Value::Dict(vec![(s("epoch"), Value::Int(3))]);
    assert!(matches!(
        select_state_dict(&other, &TopLevelKey::Auto),
        Err(CheckpointError::StateDictNotFound { .. })
    ));
    let err =
        select_state_dict(&training, &TopLevelKey::Named("ema_state_dict".into())).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::TopLevelKeyMissing { key, available } if key == "ema_state_dict" && available.contains(&"state_dict".to_string())),
        "{err}"
    );
    assert!(matches!(
        select_state_dict(&Value::List(vec![]), &TopLevelKey::Auto),
        Err(CheckpointError::TopLevelNotDict { .. })
    ));
}

#[test]
fn non_tensor_values_are_an_error_only_when_used_as_tensors() {
    let sd = Value::Dict(vec![(s("w"), fake_tensor("0")), (s("note"), s("hello"))]);
    let err = describe_tensors(sd.as_dict().unwrap()).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::NotATensor { tensor, .. } if tensor == "note"),
        "{err}"
    );
    let dup = Value::Dict(vec![
        (s("module.w"), fake_tensor("0")),
        (s("w"), fake_tensor("1")),
    ]);
    assert!(matches!(
        describe_tensors(dup.as_dict().unwrap()),
        Err(CheckpointError::DuplicateTensor { name }) if name == "w"
    ));
}

#[test]
fn missing_key_errors_list_only_the_first_keys_of_a_large_dict() {
    let big = Value::Dict(
        (0..100)
            .map(|i| (s(&format!("w{i}")), fake_tensor("0")))
            .collect(),
    );
    let err = select_state_dict(&big, &TopLevelKey::Named("state_dict".into())).unwrap_err();
    let CheckpointError::TopLevelKeyMissing { available, .. } = err else {
        panic!("unexpected error {err}");
    };
    assert_eq!(available.len(), 17);
    assert_eq!(available[0], "w0");
    assert_eq!(available[16], "... and 84 more");
}

//! Unit tests of the pickle machine on hand-assembled programs and on bytes Python 3.11's
//! `pickle.dumps` produced (inputs only; the expected values follow Python's semantics).

use super::*;

fn run(bytes: &[u8]) -> Result<Value, CheckpointError> {
    parse(bytes, &Limits::default())
}

fn s(x: &str) -> Value {
    Value::Str(x.to_string())
}

/// `pickle.dumps({'a': [1, -2, 3.5, 'x', b'y', None, True], 'b': (1, 2**40, -2**63), 'c': {1, 2}},
/// protocol=5)`.
const PY_PROTO5: &[u8] = b"\x80\x05\x95M\x00\x00\x00\x00\x00\x00\x00}\x94(\x8c\x01a\x94]\x94(K\x01J\xfe\xff\xff\xffG@\x0c\x00\x00\x00\x00\x00\x00\x8c\x01x\x94C\x01y\x94N\x88e\x8c\x01b\x94K\x01\x8a\x06\x00\x00\x00\x00\x00\x01\x8a\x08\x00\x00\x00\x00\x00\x00\x00\x80\x87\x94\x8c\x01c\x94\x8f\x94(K\x01K\x02\x90u.";

/// The same object with protocol=2 (bytes become a `_codecs.encode` call, the set a
/// `__builtin__.set` call).
const PY_PROTO2: &[u8] = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01J\xfe\xff\xff\xffG@\x0c\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00xq\x03c_codecs\nencode\nq\x04X\x01\x00\x00\x00yq\x05X\x06\x00\x00\x00latin1q\x06\x86q\x07Rq\x08N\x88eX\x01\x00\x00\x00bq\tK\x01\x8a\x06\x00\x00\x00\x00\x00\x01\x8a\x08\x00\x00\x00\x00\x00\x00\x00\x80\x87q\nX\x01\x00\x00\x00cq\x0bc__builtin__\nset\nq\x0c]q\r(K\x01K\x02e\x85q\x0eRq\x0fu.";

fn expected_b() -> Value {
    Value::Tuple(vec![
        Value::Int(1),
        Value::Int(1 << 40),
        Value::Int(i64::MIN),
    ])
}

#[test]
fn python_protocol_5_output_decodes_to_the_same_values() {
    let v = run(PY_PROTO5).unwrap();
    let a = Value::List(vec![
        Value::Int(1),
        Value::Int(-2),
        Value::Float(3.5),
        s("x"),
        Value::Bytes(b"y".to_vec()),
        Value::None,
        Value::Bool(true),
    ]);
    let c = Value::Set(vec![Value::Int(1), Value::Int(2)]);
    assert_eq!(
        v,
        Value::Dict(vec![(s("a"), a), (s("b"), expected_b()), (s("c"), c)])
    );
}

#[test]
fn python_protocol_2_output_keeps_unknown_globals_as_opaque_calls() {
    let v = run(PY_PROTO2).unwrap();
    let a = v.dict_get("a").unwrap().as_sequence().unwrap();
    assert_eq!(a[3], s("x"));
    let Value::Call { callable, args } = &a[4] else {
        panic!("expected a call, got {}", a[4].describe());
    };
    assert_eq!(
        **callable,
        Value::Global {
            module: "_codecs".into(),
            name: "encode".into()
        }
    );
    assert_eq!(**args, Value::Tuple(vec![s("y"), s("latin1")]));
    assert_eq!(v.dict_get("b"), Some(&expected_b()));
    assert_eq!(
        v.dict_get("c"),
        Some(&Value::Set(vec![Value::Int(1), Value::Int(2)]))
    );
}

#[test]
fn memo_shares_objects_by_reference_like_python() {
    // l = []; d = {}; l.append(d); d['k'] = 5; l.append(d)  ->  [{'k': 5}, {'k': 5}]
    let prog = b"\x80\x02]q\x00}q\x01ah\x01\x8c\x01kK\x05sa.";
    let kv = Value::Dict(vec![(s("k"), Value::Int(5))]);
    assert_eq!(run(prog).unwrap(), Value::List(vec![kv.clone(), kv]));
}

#[test]
fn ordered_dict_reduce_gives_a_dict_and_build_drops_its_metadata() {
    // OrderedDict() ; SETITEMS {'w': 1} ; BUILD {'_metadata': {}}
    let prog =
        b"\x80\x02ccollections\nOrderedDict\nq\x00)Rq\x01(\x8c\x01wK\x01u}\x8c\x09_metadata}sb.";
    assert_eq!(
        run(prog).unwrap(),
        Value::Dict(vec![(s("w"), Value::Int(1))])
    );
}

#[test]
fn build_and_setitems_on_unknown_objects_are_recorded() {
    // argparse.Namespace() BUILD {'x': 1}, then a defaultdict-like object that gets SETITEM.
    let prog = b"\x80\x02(cargparse\nNamespace\n)R}\x8c\x01xK\x01sbccollections\ndefaultdict\n)R\x8c\x01kK\x02sl.";
    let v = run(prog).unwrap();
    let items = v.as_sequence().unwrap();
    assert!(
        matches!(&items[0], Value::Built { state, .. } if state.dict_get("x") == Some(&Value::Int(1)))
    );
    assert!(matches!(&items[1], Value::Populated { dict_items, .. } if dict_items.len() == 1));
}

#[test]
fn persistent_ids_and_stack_global_are_kept() {
    // protocol 4: STACK_GLOBAL('torch', 'FloatStorage'); BINPERSID(('storage', <g>, '0'))
    let prog = b"\x80\x04\x8c\x07storage\x8c\x05torch\x8c\x0cFloatStorage\x93\x8c\x010\x87Q.";
    let v = run(prog).unwrap();
    let Value::PersistentId(pid) = v else {
        panic!("expected a persistent id")
    };
    let items = pid.as_sequence().unwrap();
    assert_eq!(items[0], s("storage"));
    assert_eq!(
        items[1],
        Value::Global {
            module: "torch".into(),
            name: "FloatStorage".into()
        }
    );
    assert_eq!(items[2], s("0"));
}

#[test]
fn long1_handles_sign_and_rejects_values_wider_than_64_bits() {
    assert_eq!(run(b"\x80\x02\x8a\x01\xff.").unwrap(), Value::Int(-1));
    assert_eq!(run(b"\x80\x02\x8a\x02\xff\x00.").unwrap(), Value::Int(255));
    assert_eq!(run(b"\x80\x02\x8a\x00.").unwrap(), Value::Int(0));
    let err = run(b"\x80\x02\x8a\x09\x00\x00\x00\x00\x00\x00\x00\x00\x01.").unwrap_err();
    assert!(
        matches!(err, CheckpointError::PickleArgument { offset: 2, .. }),
        "{err}"
    );
}

#[test]
fn unknown_opcode_is_reported_with_its_offset() {
    let err = run(b"\x80\x02N\xff.").unwrap_err();
    assert!(
        matches!(
            err,
            CheckpointError::UnknownOpcode {
                offset: 3,
                opcode: 0xff
            }
        ),
        "{err}"
    );
}

#[test]
fn a_huge_length_prefix_is_checked_before_allocating() {
    let err = run(b"\x80\x04\x8d\xff\xff\xff\xff\xff\xff\xff\x7fabc").unwrap_err();
    assert!(
        matches!(
            err,
            CheckpointError::PickleTruncated {
                offset: 2,
                remaining: 3,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn every_prefix_of_a_valid_pickle_is_an_error_not_a_panic() {
    for n in 0..PY_PROTO2.len() {
        assert!(run(&PY_PROTO2[..n]).is_err(), "prefix of {n} bytes parsed");
    }
}

#[test]
fn stack_faults_are_typed_errors() {
    for prog in [&b"."[..], b"a.", b"N(s.", b"t.", b"NNNu.", b"R."] {
        let err = run(prog).unwrap_err();
        assert!(
            matches!(err, CheckpointError::PickleStack { .. }),
            "{prog:?}: {err}"
        );
    }
    assert!(matches!(
        run(b"h\x07."),
        Err(CheckpointError::MemoMissing { index: 7, .. })
    ));
    assert!(matches!(
        run(b"N"),
        Err(CheckpointError::PickleNoStop { offset: 1 })
    ));
}

#[test]
fn exponential_sharing_hits_the_node_budget() {
    // x = []; repeat 64 times: x = [x, x]. Materialising it would need 2^64 values.
    let mut prog = b"\x80\x02]q\x00".to_vec();
    for _ in 0..64 {
        prog.extend_from_slice(b"h\x00h\x00\x86q\x00");
    }
    prog.push(b'.');
    let limits = Limits {
        max_depth: 1000,
        max_nodes: 100_000,
        ..Limits::default()
    };
    let err = parse(&prog, &limits).unwrap_err();
    assert!(
        matches!(
            err,
            CheckpointError::PickleLimit {
                what: "materialised values",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn deep_nesting_and_stack_size_are_limited() {
    let mut deep = b"\x80\x02N".to_vec();
    deep.extend(std::iter::repeat_n(0x85u8, 10_000));
    deep.push(b'.');
    let err = run(&deep).unwrap_err();
    assert!(
        matches!(
            err,
            CheckpointError::PickleLimit {
                what: "nesting depth",
                ..
            }
        ),
        "{err}"
    );

    let small = Limits {
        max_stack: 8,
        ..Limits::default()
    };
    let err = parse(b"NNNNNNNNNN.", &small).unwrap_err();
    assert!(
        matches!(
            err,
            CheckpointError::PickleLimit {
                what: "stack depth",
                limit: 8,
                ..
            }
        ),
        "{err}"
    );

    let few_memo = Limits {
        max_memo: 2,
        ..Limits::default()
    };
    let err = parse(b"Nq\x00q\x01q\x02.", &few_memo).unwrap_err();
    assert!(
        matches!(
            err,
            CheckpointError::PickleLimit {
                what: "memo entries",
                ..
            }
        ),
        "{err}"
    );
}

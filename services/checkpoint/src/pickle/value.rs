//! The [`Value`] tree the pickle machine produces, and accessors used by `torch.rs`.
//!
//! Values are plain data: a `Global` is only a name and a `Call` only records what would have
//! been called, so holding or printing a value from an untrusted file is harmless.

/// A decoded pickle value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// Python `None`.
    None,
    /// Python `bool`.
    Bool(bool),
    /// Python `int` that fits in 64 bits.
    Int(i64),
    /// Python `float`.
    Float(f64),
    /// Python `str`.
    Str(String),
    /// Python `bytes`.
    Bytes(Vec<u8>),
    /// Python `list`.
    List(Vec<Value>),
    /// Python `tuple`.
    Tuple(Vec<Value>),
    /// Python `dict` or `OrderedDict`, in insertion order.
    Dict(Vec<(Value, Value)>),
    /// Python `set` or `frozenset`, in pickle order.
    Set(Vec<Value>),
    /// A class or function reference from `GLOBAL` / `STACK_GLOBAL`, never resolved.
    Global {
        /// Module path, e.g. `torch._utils`.
        module: String,
        /// Attribute name, e.g. `_rebuild_tensor_v2`.
        name: String,
    },
    /// `callable(*args)` from `REDUCE` (or `cls.__new__(cls, *args)` from `NEWOBJ`), not run.
    Call {
        /// What would be called (normally a [`Value::Global`]).
        callable: Box<Value>,
        /// The argument tuple.
        args: Box<Value>,
    },
    /// The object torch's `persistent_load` would return for this id (a storage reference).
    PersistentId(Box<Value>),
    /// `object.__setstate__(state)` from `BUILD`, not run.
    Built {
        /// The object being built.
        object: Box<Value>,
        /// The state passed to BUILD.
        state: Box<Value>,
    },
    /// An object that is neither dict nor list but received `SETITEM(S)` / `APPEND(S)` (for
    /// example a `collections.defaultdict`), with the items it received.
    Populated {
        /// The object receiving the items.
        object: Box<Value>,
        /// Pairs from SETITEM(S).
        dict_items: Vec<(Value, Value)>,
        /// Items from APPEND(S).
        list_items: Vec<Value>,
    },
}

impl Value {
    /// The string, if this is a `Str`.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The integer, if this is an `Int`.
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            _ => None,
        }
    }

    /// The pairs, if this is a `Dict`.
    pub fn as_dict(&self) -> Option<&[(Value, Value)]> {
        match self {
            Value::Dict(d) => Some(d),
            _ => None,
        }
    }

    /// The items, if this is a `Tuple` or a `List`.
    pub fn as_sequence(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(v) | Value::List(v) => Some(v),
            _ => None,
        }
    }

    /// The value stored under string key `key`, if this is a `Dict` holding it (the first one
    /// when the key repeats).
    pub fn dict_get(&self, key: &str) -> Option<&Value> {
        self.as_dict()?
            .iter()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v)
    }

    /// A short human description for error messages (`str "abc"`, `dict of 3`, `call of
    /// torch._utils._rebuild_tensor_v2`).
    pub fn describe(&self) -> String {
        match self {
            Value::None => "None".into(),
            Value::Bool(b) => format!("bool {b}"),
            Value::Int(i) => format!("int {i}"),
            Value::Float(f) => format!("float {f}"),
            Value::Str(s) if s.len() <= 40 => format!("str {s:?}"),
            Value::Str(s) => format!("str of {} bytes", s.len()),
            Value::Bytes(b) => format!("bytes of {}", b.len()),
            Value::List(v) => format!("list of {}", v.len()),
            Value::Tuple(v) => format!("tuple of {}", v.len()),
            Value::Dict(v) => format!("dict of {}", v.len()),
            Value::Set(v) => format!("set of {}", v.len()),
            Value::Global { module, name } => format!("global {module}.{name}"),
            Value::Call { callable, .. } => format!("call of {}", callable.describe_short()),
            Value::PersistentId(_) => "persistent id".into(),
            Value::Built { object, .. } => format!("built {}", object.describe()),
            Value::Populated { object, .. } => format!("populated {}", object.describe()),
        }
    }

    fn describe_short(&self) -> String {
        match self {
            Value::Global { module, name } => format!("{module}.{name}"),
            other => other.describe(),
        }
    }
}

//! A small, safe pickle reader for the subset of opcodes `torch.save` emits.
//!
//! In: the bytes of a checkpoint's `data.pkl` (pickle protocol 2 to 5). Out: a [`Value`] tree.
//! Nothing is executed: a `GLOBAL` becomes a [`Value::Global`] naming the class, a `REDUCE` or
//! `NEWOBJ` becomes a [`Value::Call`] recording callable and arguments, and `BINPERSID` becomes a
//! [`Value::PersistentId`]. Only two globals are interpreted here because their meaning is plain
//! data: `collections.OrderedDict` (and `builtins.dict`) called with no or one list argument
//! yields a [`Value::Dict`], and `builtins.set` / `frozenset` yields a [`Value::Set`]. Everything
//! torch-specific (`torch._utils._rebuild_tensor_v2`, `torch.*Storage`, persistent-id tuples) is
//! interpreted by `torch.rs`, which only looks at the values it needs as tensors; any other value
//! (strings, ints, the `datastrings` list of a Foundry-VLA checkpoint, unknown classes) parses
//! fine and stays opaque. This implements the pickle side of spec/foundry-vla.md §4 and
//! spec/vat.md §8 ("File format").
//!
//! Why hand-written: `serde-pickle` cannot resolve torch's persistent ids (`BINPERSID`) nor the
//! `torch._utils._rebuild_tensor_v2` reduce calls, and the crates that do read torch pickles are
//! unmaintained 0.0.x releases or pull in all of candle. The subset needed is small.
//!
//! Python's pickle shares objects by reference: the memo holds the *same* dict that a later
//! `SETITEMS` fills. To get that right without reference counting, the machine builds nodes in
//! an arena and the stack and memo hold arena indices; the tree is materialised only at `STOP`.
//! Materialising a shared node twice copies it, so a hostile pickle could ask for an exponential
//! tree; [`Limits::max_nodes`] caps both the arena and the materialised tree, and
//! [`Limits::max_depth`] caps nesting (which also bounds recursion). Every length prefix is
//! checked against the remaining input before anything is allocated. Malformed input gives a
//! [`CheckpointError`], never a panic.
//!
//! Deviations from Python, all harmless for checkpoints: BUILD on a dict (an `OrderedDict`'s
//! `_metadata` attribute, which records module versions) drops the state; dict keys may repeat
//! (Python keeps the last, this keeps both in order; `torch.rs` rejects duplicate tensor names);
//! integers wider than 64 bits are an error.

use std::collections::HashMap;

use crate::CheckpointError;

mod value;

pub use value::Value;

/// Resource limits of the pickle machine; the defaults are far above what any checkpoint needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Most items (values plus marks) on the stack at once.
    pub max_stack: usize,
    /// Most memo entries.
    pub max_memo: usize,
    /// Most nodes built by the machine, and most values in the materialised tree.
    pub max_nodes: usize,
    /// Deepest nesting of containers in the materialised tree.
    pub max_depth: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_stack: 1 << 20,
            max_memo: 1 << 22,
            max_nodes: 1 << 23,
            max_depth: 256,
        }
    }
}

/// Runs the pickle program in `data` and returns the value left by `STOP`.
pub fn parse(data: &[u8], limits: &Limits) -> Result<Value, CheckpointError> {
    let mut vm = Machine {
        input: Input { data, pos: 0 },
        arena: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        limits: *limits,
    };
    let root = vm.run()?;
    let mut budget = limits.max_nodes;
    vm.materialise(root, 0, &mut budget)
}

type Id = usize;

/// An arena node: containers refer to their children by arena index so that sharing through
/// the memo behaves like Python's references.
#[derive(Debug)]
enum Node {
    Leaf(Value),
    List(Vec<Id>),
    Tuple(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    Call {
        callable: Id,
        args: Id,
    },
    PersistentId(Id),
    Built {
        object: Id,
        state: Id,
    },
    Populated {
        object: Id,
        dict_items: Vec<(Id, Id)>,
        list_items: Vec<Id>,
    },
}

struct Input<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Input<'a> {
    fn take(&mut self, n: u64, opcode: u8, at: usize) -> Result<&'a [u8], CheckpointError> {
        let remaining = self.data.len() - self.pos;
        if n > remaining as u64 {
            return Err(CheckpointError::PickleTruncated {
                offset: at,
                opcode,
                needed: n,
                remaining,
            });
        }
        let start = self.pos;
        self.pos += n as usize;
        Ok(&self.data[start..self.pos])
    }

    fn array<const N: usize>(&mut self, opcode: u8, at: usize) -> Result<[u8; N], CheckpointError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N as u64, opcode, at)?);
        Ok(out)
    }

    fn line(&mut self, opcode: u8, at: usize) -> Result<&'a [u8], CheckpointError> {
        let rest = &self.data[self.pos..];
        match rest.iter().position(|&b| b == b'\n') {
            Some(i) => {
                self.pos += i + 1;
                Ok(&rest[..i])
            }
            None => Err(CheckpointError::PickleTruncated {
                offset: at,
                opcode,
                needed: rest.len() as u64 + 1,
                remaining: rest.len(),
            }),
        }
    }
}

struct Machine<'a> {
    input: Input<'a>,
    arena: Vec<Node>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    limits: Limits,
}

fn opcode_name(op: u8) -> &'static str {
    match op {
        0x80 => "PROTO",
        0x95 => "FRAME",
        b'.' => "STOP",
        b'(' => "MARK",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'N' => "NONE",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'M' => "BININT2",
        0x8a => "LONG1",
        0x8b => "LONG4",
        b'G' => "BINFLOAT",
        b'X' => "BINUNICODE",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'C' => "SHORT_BINBYTES",
        b'B' => "BINBYTES",
        0x8e => "BINBYTES8",
        b'}' => "EMPTY_DICT",
        b']' => "EMPTY_LIST",
        b')' => "EMPTY_TUPLE",
        0x8f => "EMPTY_SET",
        b't' => "TUPLE",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        b'l' => "LIST",
        b'd' => "DICT",
        b'a' => "APPEND",
        b'e' => "APPENDS",
        b's' => "SETITEM",
        b'u' => "SETITEMS",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        0x94 => "MEMOIZE",
        b'h' => "BINGET",
        b'j' => "LONG_BINGET",
        b'c' => "GLOBAL",
        0x93 => "STACK_GLOBAL",
        b'R' => "REDUCE",
        b'b' => "BUILD",
        0x81 => "NEWOBJ",
        0x92 => "NEWOBJ_EX",
        b'Q' => "BINPERSID",
        _ => "unknown opcode",
    }
}

impl Machine<'_> {
    fn run(&mut self) -> Result<Id, CheckpointError> {
        loop {
            let at = self.input.pos;
            let Some(&op) = self.input.data.get(at) else {
                return Err(CheckpointError::PickleNoStop { offset: at });
            };
            self.input.pos += 1;
            match op {
                0x80 => {
                    self.input.take(1, op, at)?;
                }
                0x95 => {
                    // Frames only group bytes for buffered readers; the contents follow inline.
                    self.input.take(8, op, at)?;
                }
                b'.' => return self.pop(op, at),
                b'(' => {
                    self.check_stack(at, 1)?;
                    self.marks.push(self.stack.len());
                }
                b'0' => {
                    self.pop(op, at)?;
                }
                b'1' => {
                    self.pop_mark(op, at)?;
                }
                b'2' => {
                    let top = self.peek(op, at)?;
                    self.push_id(top, at)?;
                }
                b'N' => self.push_leaf(Value::None, at)?,
                0x88 => self.push_leaf(Value::Bool(true), at)?,
                0x89 => self.push_leaf(Value::Bool(false), at)?,
                b'J' => {
                    let v = i32::from_le_bytes(self.input.array(op, at)?);
                    self.push_leaf(Value::Int(v.into()), at)?;
                }
                b'K' => {
                    let [v] = self.input.array(op, at)?;
                    self.push_leaf(Value::Int(v.into()), at)?;
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.input.array(op, at)?);
                    self.push_leaf(Value::Int(v.into()), at)?;
                }
                0x8a => {
                    let [n] = self.input.array(op, at)?;
                    let bytes = self.input.take(n.into(), op, at)?;
                    let v = long_from_le(bytes, op, at)?;
                    self.push_leaf(Value::Int(v), at)?;
                }
                0x8b => {
                    let n = i32::from_le_bytes(self.input.array(op, at)?);
                    let n =
                        u64::try_from(n).map_err(|_| arg_error(op, at, "negative LONG4 length"))?;
                    let bytes = self.input.take(n, op, at)?;
                    let v = long_from_le(bytes, op, at)?;
                    self.push_leaf(Value::Int(v), at)?;
                }
                b'G' => {
                    // BINFLOAT is the one big-endian field in the pickle format.
                    let v = f64::from_be_bytes(self.input.array(op, at)?);
                    self.push_leaf(Value::Float(v), at)?;
                }
                b'X' | 0x8c | 0x8d => {
                    let n = self.read_len(op, at)?;
                    let bytes = self.input.take(n, op, at)?;
                    let s = std::str::from_utf8(bytes)
                        .map_err(|e| arg_error(op, at, &format!("invalid UTF-8: {e}")))?;
                    self.push_leaf(Value::Str(s.to_string()), at)?;
                }
                b'T' | b'U' => {
                    // Python 2 byte strings; text when it decodes, bytes otherwise.
                    let n = self.read_len(op, at)?;
                    let bytes = self.input.take(n, op, at)?;
                    let v = match std::str::from_utf8(bytes) {
                        Ok(s) => Value::Str(s.to_string()),
                        Err(_) => Value::Bytes(bytes.to_vec()),
                    };
                    self.push_leaf(v, at)?;
                }
                b'C' | b'B' | 0x8e => {
                    let n = self.read_len(op, at)?;
                    let bytes = self.input.take(n, op, at)?;
                    self.push_leaf(Value::Bytes(bytes.to_vec()), at)?;
                }
                b'}' => self.push_node(Node::Dict(Vec::new()), at)?,
                b']' => self.push_node(Node::List(Vec::new()), at)?,
                b')' => self.push_node(Node::Tuple(Vec::new()), at)?,
                0x8f => self.push_node(Node::Set(Vec::new()), at)?,
                b't' => {
                    let items = self.pop_mark(op, at)?;
                    self.push_node(Node::Tuple(items), at)?;
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    let items = self.pop_n(n, op, at)?;
                    self.push_node(Node::Tuple(items), at)?;
                }
                b'l' => {
                    let items = self.pop_mark(op, at)?;
                    self.push_node(Node::List(items), at)?;
                }
                0x91 => {
                    let items = self.pop_mark(op, at)?;
                    self.push_node(Node::Set(items), at)?;
                }
                b'd' => {
                    let items = self.pop_mark(op, at)?;
                    let pairs = pairs_of(items, op, at)?;
                    self.push_node(Node::Dict(pairs), at)?;
                }
                b'a' => {
                    let item = self.pop(op, at)?;
                    let target = self.peek(op, at)?;
                    self.extend_list(target, vec![item], op, at)?;
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark(op, at)?;
                    let target = self.peek(op, at)?;
                    self.extend_list(target, items, op, at)?;
                }
                b's' => {
                    let items = self.pop_n(2, op, at)?;
                    let pairs = pairs_of(items, op, at)?;
                    let target = self.peek(op, at)?;
                    self.extend_dict(target, pairs, op, at)?;
                }
                b'u' => {
                    let items = self.pop_mark(op, at)?;
                    let pairs = pairs_of(items, op, at)?;
                    let target = self.peek(op, at)?;
                    self.extend_dict(target, pairs, op, at)?;
                }
                b'q' => {
                    let [i] = self.input.array(op, at)?;
                    self.memo_put(i.into(), op, at)?;
                }
                b'r' => {
                    let i = u32::from_le_bytes(self.input.array(op, at)?);
                    self.memo_put(i.into(), op, at)?;
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    self.memo_put(i, op, at)?;
                }
                b'h' => {
                    let [i] = self.input.array(op, at)?;
                    self.memo_get(i.into(), at)?;
                }
                b'j' => {
                    let i = u32::from_le_bytes(self.input.array(op, at)?);
                    self.memo_get(i.into(), at)?;
                }
                b'c' => {
                    let module = self.input.line(op, at)?;
                    let name = self.input.line(op, at)?;
                    let module = utf8(module, op, at)?;
                    let name = utf8(name, op, at)?;
                    self.push_leaf(Value::Global { module, name }, at)?;
                }
                0x93 => {
                    let items = self.pop_n(2, op, at)?;
                    let module = self.leaf_str(items[0], op, at)?;
                    let name = self.leaf_str(items[1], op, at)?;
                    self.push_leaf(Value::Global { module, name }, at)?;
                }
                b'R' | 0x81 => {
                    let items = self.pop_n(2, op, at)?;
                    let node = self.reduce(items[0], items[1]);
                    self.push_node(node, at)?;
                }
                0x92 => {
                    // NEWOBJ_EX: keyword arguments never carry tensor data in torch.save output.
                    let items = self.pop_n(3, op, at)?;
                    self.push_node(
                        Node::Call {
                            callable: items[0],
                            args: items[1],
                        },
                        at,
                    )?;
                }
                b'b' => {
                    let state = self.pop(op, at)?;
                    let target = self.peek(op, at)?;
                    self.build(target, state, at)?;
                }
                b'Q' => {
                    let pid = self.pop(op, at)?;
                    self.push_node(Node::PersistentId(pid), at)?;
                }
                _ => {
                    return Err(CheckpointError::UnknownOpcode {
                        offset: at,
                        opcode: op,
                    })
                }
            }
        }
    }

    fn read_len(&mut self, op: u8, at: usize) -> Result<u64, CheckpointError> {
        Ok(match op {
            0x8c | b'U' | b'C' => u64::from(self.input.array::<1>(op, at)?[0]),
            b'X' | b'B' => u64::from(u32::from_le_bytes(self.input.array(op, at)?)),
            b'T' => {
                let n = i32::from_le_bytes(self.input.array(op, at)?);
                u64::try_from(n).map_err(|_| arg_error(op, at, "negative length"))?
            }
            _ => u64::from_le_bytes(self.input.array(op, at)?),
        })
    }

    fn check_stack(&self, at: usize, extra: usize) -> Result<(), CheckpointError> {
        let used = self.stack.len() + self.marks.len() + extra;
        if used > self.limits.max_stack {
            return Err(CheckpointError::PickleLimit {
                offset: at,
                what: "stack depth",
                limit: self.limits.max_stack as u64,
                found: used as u64,
            });
        }
        Ok(())
    }

    fn push_node(&mut self, node: Node, at: usize) -> Result<(), CheckpointError> {
        let id = self.alloc(node, at)?;
        self.push_id(id, at)
    }

    fn push_leaf(&mut self, v: Value, at: usize) -> Result<(), CheckpointError> {
        self.push_node(Node::Leaf(v), at)
    }

    fn alloc(&mut self, node: Node, at: usize) -> Result<Id, CheckpointError> {
        if self.arena.len() >= self.limits.max_nodes {
            return Err(CheckpointError::PickleLimit {
                offset: at,
                what: "pickle objects",
                limit: self.limits.max_nodes as u64,
                found: self.arena.len() as u64 + 1,
            });
        }
        self.arena.push(node);
        Ok(self.arena.len() - 1)
    }

    fn push_id(&mut self, id: Id, at: usize) -> Result<(), CheckpointError> {
        self.check_stack(at, 1)?;
        self.stack.push(id);
        Ok(())
    }

    /// The stack floor: items below the innermost MARK belong to an enclosing construct.
    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self, op: u8, at: usize) -> Result<Id, CheckpointError> {
        if self.stack.len() <= self.floor() {
            return Err(stack_error(
                op,
                at,
                "needs a value but the stack (above the mark) is empty",
            ));
        }
        self.stack
            .pop()
            .ok_or_else(|| stack_error(op, at, "needs a value but the stack is empty"))
    }

    fn peek(&self, op: u8, at: usize) -> Result<Id, CheckpointError> {
        match self.stack.last() {
            Some(&id) if self.stack.len() > self.floor() => Ok(id),
            _ => Err(stack_error(
                op,
                at,
                "needs a target object but the stack is empty",
            )),
        }
    }

    fn pop_n(&mut self, n: usize, op: u8, at: usize) -> Result<Vec<Id>, CheckpointError> {
        let avail = self.stack.len() - self.floor();
        if avail < n {
            return Err(stack_error(
                op,
                at,
                &format!("needs {n} values, the stack has {avail}"),
            ));
        }
        Ok(self.stack.split_off(self.stack.len() - n))
    }

    fn pop_mark(&mut self, op: u8, at: usize) -> Result<Vec<Id>, CheckpointError> {
        let mark = self
            .marks
            .pop()
            .ok_or_else(|| stack_error(op, at, "needs a MARK but none is open"))?;
        Ok(self.stack.split_off(mark.min(self.stack.len())))
    }

    fn memo_put(&mut self, index: u64, op: u8, at: usize) -> Result<(), CheckpointError> {
        let top = self.peek(op, at)?;
        if !self.memo.contains_key(&index) && self.memo.len() >= self.limits.max_memo {
            return Err(CheckpointError::PickleLimit {
                offset: at,
                what: "memo entries",
                limit: self.limits.max_memo as u64,
                found: self.memo.len() as u64 + 1,
            });
        }
        self.memo.insert(index, top);
        Ok(())
    }

    fn memo_get(&mut self, index: u64, at: usize) -> Result<(), CheckpointError> {
        let id = *self
            .memo
            .get(&index)
            .ok_or(CheckpointError::MemoMissing { offset: at, index })?;
        self.push_id(id, at)
    }

    fn leaf_str(&self, id: Id, op: u8, at: usize) -> Result<String, CheckpointError> {
        match self.arena.get(id) {
            Some(Node::Leaf(Value::Str(s))) => Ok(s.clone()),
            _ => Err(arg_error(op, at, "module and name must be strings")),
        }
    }

    fn extend_list(
        &mut self,
        target: Id,
        items: Vec<Id>,
        op: u8,
        at: usize,
    ) -> Result<(), CheckpointError> {
        match self.arena.get_mut(target) {
            Some(Node::List(v)) | Some(Node::Set(v)) => v.extend(items),
            Some(Node::Populated { list_items, .. }) => list_items.extend(items),
            Some(Node::Call { .. }) | Some(Node::Built { .. }) => {
                let object = self.relocate(target, at)?;
                self.arena[target] = Node::Populated {
                    object,
                    dict_items: Vec::new(),
                    list_items: items,
                };
            }
            _ => return Err(stack_error(op, at, "target is not a list or an object")),
        }
        Ok(())
    }

    fn extend_dict(
        &mut self,
        target: Id,
        pairs: Vec<(Id, Id)>,
        op: u8,
        at: usize,
    ) -> Result<(), CheckpointError> {
        match self.arena.get_mut(target) {
            Some(Node::Dict(v)) => v.extend(pairs),
            Some(Node::Populated { dict_items, .. }) => dict_items.extend(pairs),
            Some(Node::Call { .. }) | Some(Node::Built { .. }) => {
                let object = self.relocate(target, at)?;
                self.arena[target] = Node::Populated {
                    object,
                    dict_items: pairs,
                    list_items: Vec::new(),
                };
            }
            _ => return Err(stack_error(op, at, "target is not a dict or an object")),
        }
        Ok(())
    }

    /// Moves the node at `id` to a fresh slot so `id` can be rewrapped in place, keeping every
    /// memo and stack reference to `id` pointing at the wrapped object.
    fn relocate(&mut self, id: Id, at: usize) -> Result<Id, CheckpointError> {
        let placeholder = Node::Leaf(Value::None);
        let old = std::mem::replace(&mut self.arena[id], placeholder);
        self.alloc(old, at)
    }

    fn build(&mut self, target: Id, state: Id, at: usize) -> Result<(), CheckpointError> {
        if matches!(self.arena.get(target), Some(Node::Dict(_))) {
            return Ok(());
        }
        let object = self.relocate(target, at)?;
        self.arena[target] = Node::Built { object, state };
        Ok(())
    }

    /// REDUCE / NEWOBJ: interprets the few plain-data globals, records everything else.
    fn reduce(&self, callable: Id, args: Id) -> Node {
        let global = match self.arena.get(callable) {
            Some(Node::Leaf(Value::Global { module, name })) => {
                Some((module.as_str(), name.as_str()))
            }
            _ => None,
        };
        let arg_items = match self.arena.get(args) {
            Some(Node::Tuple(items)) => Some(items.as_slice()),
            _ => None,
        };
        match (global, arg_items) {
            (
                Some(("collections", "OrderedDict")) | Some(("builtins" | "__builtin__", "dict")),
                Some(items),
            ) => match items {
                [] => return Node::Dict(Vec::new()),
                [list] => {
                    if let Some(pairs) = self.pairs_from_list(*list) {
                        return Node::Dict(pairs);
                    }
                }
                _ => {}
            },
            (Some(("builtins" | "__builtin__", "set" | "frozenset")), Some(items)) => match items {
                [] => return Node::Set(Vec::new()),
                [list] => {
                    if let Some(Node::List(v)) = self.arena.get(*list) {
                        return Node::Set(v.clone());
                    }
                }
                _ => {}
            },
            _ => {}
        }
        Node::Call { callable, args }
    }

    fn pairs_from_list(&self, list: Id) -> Option<Vec<(Id, Id)>> {
        let Some(Node::List(items)) = self.arena.get(list) else {
            return None;
        };
        items
            .iter()
            .map(|&p| match self.arena.get(p) {
                Some(Node::Tuple(kv)) if kv.len() == 2 => Some((kv[0], kv[1])),
                _ => None,
            })
            .collect()
    }

    fn materialise(
        &self,
        id: Id,
        depth: usize,
        budget: &mut usize,
    ) -> Result<Value, CheckpointError> {
        let end = self.input.data.len();
        if depth > self.limits.max_depth {
            return Err(CheckpointError::PickleLimit {
                offset: end,
                what: "nesting depth",
                limit: self.limits.max_depth as u64,
                found: depth as u64,
            });
        }
        if *budget == 0 {
            return Err(CheckpointError::PickleLimit {
                offset: end,
                what: "materialised values",
                limit: self.limits.max_nodes as u64,
                found: self.limits.max_nodes as u64 + 1,
            });
        }
        *budget -= 1;
        let node = self
            .arena
            .get(id)
            .ok_or_else(|| stack_error(b'.', end, "dangling object reference"))?;
        let d = depth + 1;
        let seq = |ids: &[Id], budget: &mut usize| -> Result<Vec<Value>, CheckpointError> {
            ids.iter()
                .map(|&i| self.materialise(i, d, budget))
                .collect()
        };
        let pairs =
            |ps: &[(Id, Id)], budget: &mut usize| -> Result<Vec<(Value, Value)>, CheckpointError> {
                ps.iter()
                    .map(|&(k, v)| {
                        Ok((
                            self.materialise(k, d, budget)?,
                            self.materialise(v, d, budget)?,
                        ))
                    })
                    .collect()
            };
        let boxed = |i: Id, budget: &mut usize| -> Result<Box<Value>, CheckpointError> {
            Ok(Box::new(self.materialise(i, d, budget)?))
        };
        Ok(match node {
            Node::Leaf(v) => v.clone(),
            Node::List(ids) => Value::List(seq(ids, budget)?),
            Node::Tuple(ids) => Value::Tuple(seq(ids, budget)?),
            Node::Set(ids) => Value::Set(seq(ids, budget)?),
            Node::Dict(ps) => Value::Dict(pairs(ps, budget)?),
            Node::Call { callable, args } => Value::Call {
                callable: boxed(*callable, budget)?,
                args: boxed(*args, budget)?,
            },
            Node::PersistentId(pid) => Value::PersistentId(boxed(*pid, budget)?),
            Node::Built { object, state } => Value::Built {
                object: boxed(*object, budget)?,
                state: boxed(*state, budget)?,
            },
            Node::Populated {
                object,
                dict_items,
                list_items,
            } => Value::Populated {
                object: boxed(*object, budget)?,
                dict_items: pairs(dict_items, budget)?,
                list_items: seq(list_items, budget)?,
            },
        })
    }
}

fn pairs_of(items: Vec<Id>, op: u8, at: usize) -> Result<Vec<(Id, Id)>, CheckpointError> {
    if items.len() % 2 != 0 {
        return Err(stack_error(
            op,
            at,
            &format!("needs key/value pairs, got {} items", items.len()),
        ));
    }
    Ok(items.chunks_exact(2).map(|kv| (kv[0], kv[1])).collect())
}

/// Decodes a LONG1/LONG4 payload: little-endian two's complement.
fn long_from_le(bytes: &[u8], op: u8, at: usize) -> Result<i64, CheckpointError> {
    if bytes.is_empty() {
        return Ok(0);
    }
    if bytes.len() > 8 {
        return Err(arg_error(
            op,
            at,
            &format!("integer of {} bytes does not fit in 64 bits", bytes.len()),
        ));
    }
    let negative = bytes[bytes.len() - 1] & 0x80 != 0;
    let mut buf = if negative { [0xffu8; 8] } else { [0u8; 8] };
    buf[..bytes.len()].copy_from_slice(bytes);
    Ok(i64::from_le_bytes(buf))
}

fn utf8(bytes: &[u8], op: u8, at: usize) -> Result<String, CheckpointError> {
    std::str::from_utf8(bytes)
        .map(str::to_string)
        .map_err(|e| arg_error(op, at, &format!("invalid UTF-8: {e}")))
}

fn stack_error(op: u8, at: usize, problem: &str) -> CheckpointError {
    CheckpointError::PickleStack {
        offset: at,
        opcode: opcode_name(op),
        problem: problem.to_string(),
    }
}

fn arg_error(op: u8, at: usize, problem: &str) -> CheckpointError {
    CheckpointError::PickleArgument {
        offset: at,
        opcode: opcode_name(op),
        problem: problem.to_string(),
    }
}

#[cfg(test)]
mod tests;

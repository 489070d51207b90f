//! A restricted unpickler: exactly the part of Python's pickle that `torch.save` writes for a
//! state dict, and nothing that can run code.
//!
//! A pickle is a program for a small stack machine whose `GLOBAL` opcode imports any Python
//! name and whose `REDUCE` opcode calls it; `torch.load(weights_only=False)` on an untrusted
//! file therefore runs whatever the file says. This machine never calls anything. `GLOBAL` and
//! `STACK_GLOBAL` resolve only the names in [`ALLOWED_GLOBALS`] (everything else is refused
//! by name, at the opcode), and `REDUCE` / `BUILD` only *interpret* those names: an
//! `OrderedDict()` becomes an empty dict, `_rebuild_tensor_v2(storage, offset, size, stride,
//! ...)` becomes a [`TensorRef`], a persistent id `('storage', FloatStorage, key, location,
//! numel)` becomes a [`StorageRef`]. Opcodes that build arbitrary objects (`INST`, `OBJ`,
//! `NEWOBJ`, `NEWOBJ_EX`, the extension registry, out-of-band buffers) are refused, and so
//! are the text opcodes of protocol 0/1 that `torch.save` (protocol 2) never writes.
//!
//! Resources are bounded by the input: every opcode reads its operands from the pickle's own
//! bytes (a length field is checked against the bytes left before anything is allocated),
//! pushes at most one value, and values live in one flat arena, so a pickle of `n` bytes
//! makes at most `n` values, and no nesting, sharing or cycle can make a deep recursion or an
//! exponential copy (memoised values are shared by index, never cloned).

use std::collections::HashMap;

use crate::pth::PthError;

/// Index of a value in the arena.
pub(crate) type Id = usize;

/// The element types of torch's typed storages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorageDtype {
    F32,
    F16,
    BF16,
    F64,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }

    /// torch's name of the dtype (`float32`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "float32",
            Self::F16 => "float16",
            Self::BF16 => "bfloat16",
            Self::F64 => "float64",
            Self::I64 => "int64",
            Self::I32 => "int32",
            Self::I16 => "int16",
            Self::I8 => "int8",
            Self::U8 => "uint8",
            Self::Bool => "bool",
        }
    }

    /// The safetensors dtype of the same elements.
    pub fn safetensors(self) -> safetensors::Dtype {
        use safetensors::Dtype as D;
        match self {
            Self::F32 => D::F32,
            Self::F16 => D::F16,
            Self::BF16 => D::BF16,
            Self::F64 => D::F64,
            Self::I64 => D::I64,
            Self::I32 => D::I32,
            Self::I16 => D::I16,
            Self::I8 => D::I8,
            Self::U8 => D::U8,
            Self::Bool => D::BOOL,
        }
    }

    fn from_storage_class(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => Self::F32,
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "DoubleStorage" => Self::F64,
            "LongStorage" => Self::I64,
            "IntStorage" => Self::I32,
            "ShortStorage" => Self::I16,
            "CharStorage" => Self::I8,
            "ByteStorage" => Self::U8,
            "BoolStorage" => Self::Bool,
            _ => return None,
        })
    }
}

/// Every Python name a state-dict pickle may refer to; any other `GLOBAL` is refused.
pub const ALLOWED_GLOBALS: &[&str] = &[
    "collections.OrderedDict",
    "torch._utils._rebuild_tensor_v2",
    "torch._utils._rebuild_tensor",
    "torch._utils._rebuild_parameter",
    "torch._utils._rebuild_parameter_with_state",
    "torch.FloatStorage",
    "torch.HalfStorage",
    "torch.BFloat16Storage",
    "torch.DoubleStorage",
    "torch.LongStorage",
    "torch.IntStorage",
    "torch.ShortStorage",
    "torch.CharStorage",
    "torch.ByteStorage",
    "torch.BoolStorage",
];

/// An allowed global, resolved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildTensor,
    RebuildParameter,
    RebuildParameterWithState,
    Storage(StorageDtype),
}

impl Global {
    fn resolve(module: &str, name: &str) -> Option<Self> {
        Some(match (module, name) {
            ("collections", "OrderedDict") => Self::OrderedDict,
            ("torch._utils", "_rebuild_tensor_v2") => Self::RebuildTensorV2,
            ("torch._utils", "_rebuild_tensor") => Self::RebuildTensor,
            ("torch._utils", "_rebuild_parameter") => Self::RebuildParameter,
            ("torch._utils", "_rebuild_parameter_with_state") => Self::RebuildParameterWithState,
            ("torch", class) => Self::Storage(StorageDtype::from_storage_class(class)?),
            _ => return None,
        })
    }
}

/// A storage as a persistent id names it: `('storage', <dtype>Storage, key, location, numel)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StorageRef {
    pub dtype: StorageDtype,
    /// The zip entry `<archive>/data/<key>` holds its bytes.
    pub key: String,
    /// Elements the storage holds, as declared.
    pub numel: u64,
}

/// A tensor view into a storage, as `_rebuild_tensor_v2` gets it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorRef {
    pub storage: StorageRef,
    /// In elements.
    pub offset: u64,
    pub shape: Vec<u64>,
    /// In elements, one per axis.
    pub stride: Vec<u64>,
}

/// A dict (or OrderedDict): entries in insertion order; a string key set twice keeps its
/// first position and its last value, as in Python.
#[derive(Debug, Default)]
pub(crate) struct Dict {
    pub entries: Vec<(Id, Id)>,
    by_str: HashMap<String, usize>,
}

/// A value of the restricted machine. Objects that state dicts do not need are kept only as
/// their kind (`Bytes`, `Set`, `BigInt`), so they cost no memory and cannot be misread.
#[derive(Debug)]
pub(crate) enum Value {
    None,
    Bool,
    Int(i64),
    /// An integer that does not fit in 64 bits.
    BigInt,
    Float,
    Str(String),
    Bytes,
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Box<Dict>),
    Set,
    Global(Global),
    Storage(Box<StorageRef>),
    Tensor(Box<TensorRef>),
}

impl Value {
    /// What the value is, in words, for errors.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool => "bool",
            Value::Int(_) | Value::BigInt => "int",
            Value::Float => "float",
            Value::Str(_) => "str",
            Value::Bytes => "bytes",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Set => "set",
            Value::Global(_) => "class or function",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
        }
    }
}

/// The result of a run: the arena and the object `STOP` returned.
#[derive(Debug)]
pub(crate) struct Unpickled {
    pub arena: Vec<Value>,
    pub root: Id,
}

impl Unpickled {
    pub fn get(&self, id: Id) -> &Value {
        &self.arena[id]
    }

    /// The value under the string key `key` of dict `dict`, if it is a dict with that key.
    pub fn dict_get(&self, dict: Id, key: &str) -> Option<Id> {
        match &self.arena[dict] {
            Value::Dict(d) => d.by_str.get(key).map(|&i| d.entries[i].1),
            _ => None,
        }
    }
}

/// Names of the opcodes this machine refuses, for the error message.
fn refused_opcode(op: u8) -> Option<&'static str> {
    Some(match op {
        b'I' => "INT (protocol 0 text)",
        b'L' => "LONG (protocol 0 text)",
        b'F' => "FLOAT (protocol 0 text)",
        b'S' => "STRING (protocol 0 text)",
        b'V' => "UNICODE (protocol 0 text)",
        b'g' => "GET (protocol 0 text)",
        b'p' => "PUT (protocol 0 text)",
        b'P' => "PERSID (protocol 0 text)",
        b'i' => "INST (builds an arbitrary object)",
        b'o' => "OBJ (builds an arbitrary object)",
        0x81 => "NEWOBJ (builds an arbitrary object)",
        0x92 => "NEWOBJ_EX (builds an arbitrary object)",
        0x82 => "EXT1 (extension registry)",
        0x83 => "EXT2 (extension registry)",
        0x84 => "EXT4 (extension registry)",
        0x97 => "NEXT_BUFFER (out-of-band data)",
        0x98 => "READONLY_BUFFER (out-of-band data)",
        _ => return None,
    })
}

/// Longest module or class name a GLOBAL may carry (Python's are far shorter).
const MAX_NAME: usize = 512;

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    /// Offset of the opcode being run, for errors.
    at: usize,
    arena: Vec<Value>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
}

/// Runs the pickle `data` on the restricted machine.
pub(crate) fn unpickle(data: &[u8]) -> Result<Unpickled, PthError> {
    let mut m = Machine {
        data,
        pos: 0,
        at: 0,
        arena: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
    };
    let root = m.run()?;
    Ok(Unpickled {
        arena: m.arena,
        root,
    })
}

impl<'a> Machine<'a> {
    fn err(&self, detail: impl Into<String>) -> PthError {
        PthError::Pickle {
            offset: self.at,
            detail: detail.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PthError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                self.err(format!(
                    "needs {n} more bytes, only {} are left (truncated?)",
                    self.data.len() - self.pos
                ))
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PthError> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, PthError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32, PthError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, PthError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A text line for GLOBAL: up to `\n`, at most MAX_NAME bytes.
    fn line(&mut self) -> Result<&'a str, PthError> {
        let rest = &self.data[self.pos..];
        let window = &rest[..rest.len().min(MAX_NAME + 1)];
        let n = window
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.err("GLOBAL name is not terminated by a newline"))?;
        let s =
            std::str::from_utf8(&rest[..n]).map_err(|_| self.err("GLOBAL name is not UTF-8"))?;
        self.pos += n + 1;
        Ok(s)
    }

    fn push(&mut self, v: Value) {
        self.arena.push(v);
        self.stack.push(self.arena.len() - 1);
    }

    fn pop(&mut self) -> Result<Id, PthError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("pops from an empty stack"));
        }
        Ok(self.stack.pop().unwrap_or_default())
    }

    fn top(&self) -> Result<Id, PthError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("reads an empty stack"));
        }
        Ok(self.stack.last().copied().unwrap_or_default())
    }

    /// Everything above the last MARK, removing the mark.
    fn pop_mark(&mut self) -> Result<Vec<Id>, PthError> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.err("needs a MARK, there is none"))?;
        Ok(self.stack.split_off(m))
    }

    fn pop_n(&mut self, n: usize) -> Result<Vec<Id>, PthError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() < floor + n {
            return Err(self.err(format!("needs {n} values on the stack")));
        }
        Ok(self.stack.split_off(self.stack.len() - n))
    }

    fn str_value(&self, bytes: &[u8]) -> Result<Value, PthError> {
        std::str::from_utf8(bytes)
            .map(|s| Value::Str(s.to_string()))
            .map_err(|_| self.err("a unicode string is not valid UTF-8"))
    }

    fn memo_put(&mut self, index: u64) -> Result<(), PthError> {
        let id = self.top()?;
        self.memo.insert(index, id);
        Ok(())
    }

    fn memo_get(&mut self, index: u64) -> Result<(), PthError> {
        let id = *self
            .memo
            .get(&index)
            .ok_or_else(|| self.err(format!("memo entry {index} is read before it is written")))?;
        self.stack.push(id);
        Ok(())
    }

    fn dict_insert(&mut self, dict: Id, pairs: &[Id]) -> Result<(), PthError> {
        if !pairs.len().is_multiple_of(2) {
            return Err(self.err("SETITEMS has an odd number of values"));
        }
        // Keys are read before the dict is borrowed mutably (a dict may be its own key).
        let mut new: Vec<(Id, Id, Option<String>)> = Vec::with_capacity(pairs.len() / 2);
        for kv in pairs.chunks_exact(2) {
            let key = match &self.arena[kv[0]] {
                Value::Str(s) => Some(s.clone()),
                _ => None,
            };
            new.push((kv[0], kv[1], key));
        }
        let Value::Dict(d) = &mut self.arena[dict] else {
            let kind = self.arena[dict].kind();
            return Err(self.err(format!("SETITEM(S) on a {kind}, not a dict")));
        };
        for (k, v, s) in new {
            match s {
                Some(s) => match d.by_str.get(&s) {
                    Some(&i) => d.entries[i].1 = v,
                    None => {
                        d.by_str.insert(s, d.entries.len());
                        d.entries.push((k, v));
                    }
                },
                None => d.entries.push((k, v)),
            }
        }
        Ok(())
    }

    fn run(&mut self) -> Result<Id, PthError> {
        loop {
            self.at = self.pos;
            let op = self
                .u8()
                .map_err(|_| self.err("ends without STOP (truncated?)"))?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(self.err(format!("pickle protocol {proto} is unknown")));
                    }
                }
                0x95 => {
                    // FRAME: a length hint only.
                    self.u64()?;
                }
                b'.' => {
                    let id = self.pop()?;
                    return Ok(id);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let id = self.top()?;
                    self.stack.push(id);
                }
                b'N' => self.push(Value::None),
                0x88 | 0x89 => self.push(Value::Bool),
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(i64::from(v)));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(i64::from(v)));
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Value::Int(i64::from(v)));
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        usize::from(self.u8()?)
                    } else {
                        len(u64::from(self.u32()?))
                    };
                    let b = self.take(n)?;
                    self.push(long_value(b));
                }
                b'G' => {
                    self.take(8)?;
                    self.push(Value::Float);
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => len(u64::from(self.u32()?)),
                        0x8c => usize::from(self.u8()?),
                        _ => {
                            let n = self.u64()?;
                            len(n)
                        }
                    };
                    let b = self.take(n)?;
                    let v = self.str_value(b)?;
                    self.push(v);
                }
                b'T' | b'U' => {
                    // Python 2 str: text when it is UTF-8.
                    let n = if op == b'T' {
                        let n = self.u32()? as i32;
                        usize::try_from(n)
                            .map_err(|_| self.err("BINSTRING has a negative length"))?
                    } else {
                        usize::from(self.u8()?)
                    };
                    let b = self.take(n)?;
                    let v = self.str_value(b).unwrap_or(Value::Bytes);
                    self.push(v);
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'B' => len(u64::from(self.u32()?)),
                        b'C' => usize::from(self.u8()?),
                        _ => {
                            let n = self.u64()?;
                            len(n)
                        }
                    };
                    self.take(n)?;
                    self.push(Value::Bytes);
                }
                b')' => self.push(Value::Tuple(Vec::new())),
                0x85..=0x87 => {
                    let items = self.pop_n(usize::from(op - 0x84))?;
                    self.push(Value::Tuple(items));
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Tuple(items));
                }
                b']' => self.push(Value::List(Vec::new())),
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(items));
                }
                b'a' | b'e' => {
                    let items = if op == b'a' {
                        vec![self.pop()?]
                    } else {
                        self.pop_mark()?
                    };
                    let list = self.top()?;
                    match &mut self.arena[list] {
                        Value::List(l) => l.extend(items),
                        other => {
                            let kind = other.kind();
                            return Err(self.err(format!("APPEND(S) to a {kind}, not a list")));
                        }
                    }
                }
                b'}' => self.push(Value::Dict(Box::default())),
                b'd' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Dict(Box::default()));
                    let dict = self.top()?;
                    self.dict_insert(dict, &items)?;
                }
                b's' => {
                    let kv = self.pop_n(2)?;
                    let dict = self.top()?;
                    self.dict_insert(dict, &kv)?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let dict = self.top()?;
                    self.dict_insert(dict, &items)?;
                }
                0x8f => self.push(Value::Set),
                0x90 => {
                    self.pop_mark()?;
                    let set = self.top()?;
                    if !matches!(self.arena[set], Value::Set) {
                        return Err(self.err("ADDITEMS to something that is not a set"));
                    }
                }
                0x91 => {
                    self.pop_mark()?;
                    self.push(Value::Set);
                }
                b'q' => {
                    let i = self.u8()?;
                    self.memo_put(u64::from(i))?;
                }
                b'r' => {
                    let i = self.u32()?;
                    self.memo_put(u64::from(i))?;
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = self.u8()?;
                    self.memo_get(u64::from(i))?;
                }
                b'j' => {
                    let i = self.u32()?;
                    self.memo_get(u64::from(i))?;
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = self.global(module, name)?;
                    self.push(Value::Global(g));
                }
                0x93 => {
                    let mn = self.pop_n(2)?;
                    let (m, n) = (mn[0], mn[1]);
                    let (Value::Str(module), Value::Str(name)) = (&self.arena[m], &self.arena[n])
                    else {
                        return Err(self.err("STACK_GLOBAL needs two strings"));
                    };
                    let (module, name) = (module.clone(), name.clone());
                    let g = self.global(&module, &name)?;
                    self.push(Value::Global(g));
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let s = self.persistent_storage(pid)?;
                    self.push(Value::Storage(Box::new(s)));
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    self.reduce(callable, args)?;
                }
                b'b' => {
                    let _state = self.pop()?;
                    let target = self.top()?;
                    // OrderedDict carries its `_metadata` attribute as BUILD state: ignored.
                    if !matches!(self.arena[target], Value::Dict(_)) {
                        let kind = self.arena[target].kind();
                        return Err(self.err(format!(
                            "BUILD sets the state of a {kind}: refused, only an OrderedDict's metadata is accepted"
                        )));
                    }
                }
                op => {
                    return Err(match refused_opcode(op) {
                        Some(name) => PthError::RefusedOpcode {
                            offset: self.at,
                            opcode: name,
                        },
                        None => self.err(format!("unknown opcode 0x{op:02x}")),
                    })
                }
            }
        }
    }

    fn global(&self, module: &str, name: &str) -> Result<Global, PthError> {
        Global::resolve(module, name).ok_or_else(|| PthError::RefusedGlobal {
            offset: self.at,
            name: format!("{module}.{name}"),
        })
    }

    /// `('storage', <dtype>Storage, key, location, numel)`.
    fn persistent_storage(&self, pid: Id) -> Result<StorageRef, PthError> {
        let bad = |what: &str| {
            self.err(format!(
                "persistent id is not ('storage', <dtype>Storage, key, location, numel): {what}"
            ))
        };
        let Value::Tuple(items) = &self.arena[pid] else {
            return Err(bad(&format!("a {}", self.arena[pid].kind())));
        };
        let [tag, class, key, _location, numel] = items[..] else {
            return Err(bad(&format!("a tuple of {} values", items.len())));
        };
        if !matches!(&self.arena[tag], Value::Str(s) if s == "storage") {
            return Err(bad("the first value is not 'storage'"));
        }
        let Value::Global(Global::Storage(dtype)) = self.arena[class] else {
            return Err(bad("the second value is not a storage type"));
        };
        let Value::Str(key) = &self.arena[key] else {
            return Err(bad("the key is not a string"));
        };
        let Value::Int(numel) = self.arena[numel] else {
            return Err(bad("the size is not an integer"));
        };
        let numel = u64::try_from(numel).map_err(|_| bad("the size is negative"))?;
        Ok(StorageRef {
            dtype,
            key: key.clone(),
            numel,
        })
    }

    fn reduce(&mut self, callable: Id, args: Id) -> Result<(), PthError> {
        let Value::Global(g) = self.arena[callable] else {
            let kind = self.arena[callable].kind();
            return Err(self.err(format!("REDUCE calls a {kind}")));
        };
        let Value::Tuple(a) = &self.arena[args] else {
            let kind = self.arena[args].kind();
            return Err(self.err(format!("REDUCE arguments are a {kind}, not a tuple")));
        };
        let a = a.clone();
        match g {
            Global::OrderedDict => {
                if !a.is_empty() {
                    return Err(self.err("OrderedDict(...) with arguments is not supported"));
                }
                self.push(Value::Dict(Box::default()));
            }
            Global::RebuildTensorV2 | Global::RebuildTensor => {
                let t = self.rebuild_tensor(g, &a)?;
                self.push(Value::Tensor(Box::new(t)));
            }
            Global::RebuildParameter | Global::RebuildParameterWithState => {
                let want = if g == Global::RebuildParameter { 3 } else { 4 };
                if a.len() != want {
                    return Err(self.err(format!(
                        "_rebuild_parameter takes {want} arguments, got {}",
                        a.len()
                    )));
                }
                if !matches!(self.arena[a[0]], Value::Tensor(_)) {
                    return Err(self.err("_rebuild_parameter of something that is not a tensor"));
                }
                self.check_no_hooks(a[2])?;
                self.stack.push(a[0]);
            }
            Global::Storage(d) => {
                return Err(self.err(format!(
                    "calls the storage type of {} directly (not a torch.save state dict)",
                    d.name()
                )))
            }
        }
        Ok(())
    }

    fn check_no_hooks(&self, id: Id) -> Result<(), PthError> {
        match &self.arena[id] {
            Value::Dict(d) if d.entries.is_empty() => Ok(()),
            Value::None => Ok(()),
            _ => Err(self.err("a tensor with backward hooks (hooks are code): refused")),
        }
    }

    fn rebuild_tensor(&self, g: Global, a: &[Id]) -> Result<TensorRef, PthError> {
        let name = if g == Global::RebuildTensor {
            "_rebuild_tensor"
        } else {
            "_rebuild_tensor_v2"
        };
        let ok_len = if g == Global::RebuildTensor {
            a.len() == 4
        } else {
            (6..=7).contains(&a.len())
        };
        if !ok_len {
            return Err(self.err(format!("{name} with {} arguments", a.len())));
        }
        let Value::Storage(storage) = &self.arena[a[0]] else {
            let kind = self.arena[a[0]].kind();
            return Err(self.err(format!("{name}: the storage is a {kind}")));
        };
        let offset = self.non_negative(a[1], name, "storage offset")?;
        let shape = self.int_tuple(a[2], name, "size")?;
        let stride = self.int_tuple(a[3], name, "stride")?;
        if shape.len() != stride.len() {
            return Err(self.err(format!(
                "{name}: size has {} axes, stride {}",
                shape.len(),
                stride.len()
            )));
        }
        if a.len() >= 6 {
            self.check_no_hooks(a[5])?;
        }
        Ok(TensorRef {
            storage: (**storage).clone(),
            offset,
            shape,
            stride,
        })
    }

    fn non_negative(&self, id: Id, f: &str, what: &str) -> Result<u64, PthError> {
        match self.arena[id] {
            Value::Int(v) if v >= 0 => Ok(v as u64),
            Value::Int(v) => Err(self.err(format!("{f}: {what} {v} is negative"))),
            _ => Err(self.err(format!(
                "{f}: {what} is a {}, not an integer",
                self.arena[id].kind()
            ))),
        }
    }

    fn int_tuple(&self, id: Id, f: &str, what: &str) -> Result<Vec<u64>, PthError> {
        let Value::Tuple(items) = &self.arena[id] else {
            return Err(self.err(format!(
                "{f}: {what} is a {}, not a tuple",
                self.arena[id].kind()
            )));
        };
        items
            .iter()
            .map(|&i| self.non_negative(i, f, what))
            .collect()
    }
}

/// A length read from the file, as usize; `take` then checks it against the bytes left.
fn len(n: u64) -> usize {
    usize::try_from(n).unwrap_or(usize::MAX)
}

/// LONG1 / LONG4: little-endian two's complement of any length.
fn long_value(b: &[u8]) -> Value {
    if b.is_empty() {
        return Value::Int(0);
    }
    if b.len() > 8 {
        // Fits when every extra byte is sign extension.
        let sign = if b[7] & 0x80 != 0 { 0xff } else { 0 };
        if b[8..].iter().any(|&x| x != sign) {
            return Value::BigInt;
        }
    }
    let n = b.len().min(8);
    let fill = if b[n - 1] & 0x80 != 0 { 0xff } else { 0 };
    let mut a = [fill; 8];
    a[..n].copy_from_slice(&b[..n]);
    Value::Int(i64::from_le_bytes(a))
}

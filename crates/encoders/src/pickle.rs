//! A bounded reader of the pickle inside a PyTorch state dict (`data.pkl` of a `.pth` archive):
//! the names, dtypes, shapes, strides and storages of its tensors, without reading any values.
//!
//! candle's pickle reader (0.11) is not used for this: it panics on a rebuild tuple shorter than
//! PyTorch writes, allocates a string at any length the file declares, and copies an object
//! each time the pickle refers back to it, so a few hundred bytes can ask for gigabytes. Here
//! objects are shared, not copied, every length is checked against the bytes that remain, and
//! nesting is bounded, so reading takes memory and time in proportion to the pickle's size.
//! Only the opcodes `torch.save` writes (its default protocol 2, and protocol 4 with
//! `pickle_protocol=4`) are understood; any other is refused.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::Rc;

use candle_core::DType;

/// One tensor of a state dict: where its values are and how they are laid out.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRecord {
    pub name: String,
    pub dtype: DType,
    /// The storage's key: its values are the archive's entry `data/<key>`.
    pub storage: String,
    /// The storage's length in values.
    pub storage_len: usize,
    /// The tensor's first value, counted in values from the storage's start.
    pub offset: usize,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

/// Nesting deeper than this is refused (a state dict needs about 6 levels); it bounds the
/// recursion of reading and of dropping the objects.
const MAX_DEPTH: u32 = 64;

#[derive(Clone)]
enum Obj {
    Mark,
    None,
    Bool,
    Int(i64),
    Float,
    Str(Rc<str>),
    Tuple(Rc<[Obj]>, u32),
    Dict(Rc<Container>),
    List(Rc<Container>),
    Global(Rc<(String, String)>),
    PersId(Rc<Obj>, u32),
    /// A call the pickle asks for (REDUCE or NEWOBJ) that is not constructed: the callable and
    /// its arguments.
    Call(Rc<(Obj, Obj)>, u32),
}

/// A dict (its keys and values in turn) or a list. It is filled while on the stack, and sealed
/// once it is inside another object, so that a depth recorded on insertion stays true.
struct Container {
    items: RefCell<Vec<Obj>>,
    depth: Cell<u32>,
    sealed: Cell<bool>,
}

impl Obj {
    fn depth(&self) -> u32 {
        match self {
            Obj::Tuple(_, d) | Obj::PersId(_, d) | Obj::Call(_, d) => *d,
            Obj::Dict(c) | Obj::List(c) => c.depth.get(),
            _ => 0,
        }
    }

    fn kind(&self) -> &'static str {
        match self {
            Obj::Mark => "a mark",
            Obj::None => "None",
            Obj::Bool => "a bool",
            Obj::Int(_) => "an int",
            Obj::Float => "a float",
            Obj::Str(_) => "a string",
            Obj::Tuple(..) => "a tuple",
            Obj::Dict(_) => "a dict",
            Obj::List(_) => "a list",
            Obj::Global(_) => "a global",
            Obj::PersId(..) => "a persistent id",
            Obj::Call(..) => "a call",
        }
    }

    /// Marks an object as inside another one, returning the depth its parent gets.
    fn contained(&self) -> Result<u32, String> {
        if let Obj::Dict(c) | Obj::List(c) = self {
            c.sealed.set(true);
        }
        let depth = self.depth() + 1;
        if depth > MAX_DEPTH {
            return Err(format!("objects nested more than {MAX_DEPTH} deep"));
        }
        Ok(depth)
    }

    fn global(&self) -> Option<(&str, &str)> {
        match self {
            Obj::Global(g) => Some((g.0.as_str(), g.1.as_str())),
            _ => None,
        }
    }
}

fn tuple(items: Vec<Obj>) -> Result<Obj, String> {
    let mut depth = 1;
    for item in &items {
        depth = depth.max(item.contained()?);
    }
    Ok(Obj::Tuple(items.into(), depth))
}

fn container(items: Vec<Obj>) -> Rc<Container> {
    Rc::new(Container { items: RefCell::new(items), depth: Cell::new(1), sealed: Cell::new(false) })
}

/// Adds `items` to the dict or list `target`.
fn extend(target: &Obj, items: Vec<Obj>, pairs: bool) -> Result<(), String> {
    let c = match target {
        Obj::Dict(c) if pairs => c,
        Obj::List(c) if !pairs => c,
        other => return Err(format!("items added to {}", other.kind())),
    };
    if c.sealed.get() {
        return Err("items added to a dict or list already inside another object".into());
    }
    if pairs && !items.len().is_multiple_of(2) {
        return Err("a dict given a key without a value".into());
    }
    let mut depth = c.depth.get();
    for item in &items {
        if let Obj::Dict(i) | Obj::List(i) = item {
            if Rc::ptr_eq(i, c) {
                return Err("a dict or list put inside itself".into());
            }
        }
        depth = depth.max(item.contained()?);
    }
    c.depth.set(depth);
    c.items.borrow_mut().extend(items);
    Ok(())
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or_else(|| {
            format!(
                "{n} bytes asked for at byte {} of {}: the pickle is cut short",
                self.at,
                self.bytes.len()
            )
        })?;
        let taken = &self.bytes[self.at..end];
        self.at = end;
        Ok(taken)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().expect("2 bytes")))
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }

    fn line(&mut self) -> Result<String, String> {
        let rest = &self.bytes[self.at..];
        let len = rest.iter().position(|&b| b == b'\n').ok_or("a GLOBAL name without its newline")?;
        let text =
            std::str::from_utf8(&rest[..len]).map_err(|_| "a GLOBAL name that is not UTF-8")?.to_string();
        self.at += len + 1;
        Ok(text)
    }
}

struct Machine {
    stack: Vec<Obj>,
    /// Stack heights at each MARK.
    marks: Vec<usize>,
    memo: HashMap<u32, Obj>,
}

impl Machine {
    fn pop(&mut self) -> Result<Obj, String> {
        if self.marks.last() == Some(&self.stack.len()) {
            return Err("an object asked for where the pickle has a mark".into());
        }
        self.stack.pop().ok_or_else(|| "an object asked for from an empty stack".into())
    }

    fn pop_n(&mut self, n: usize) -> Result<Vec<Obj>, String> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() < floor + n {
            return Err(format!("{n} objects asked for where the stack holds fewer"));
        }
        Ok(self.stack.split_off(self.stack.len() - n))
    }

    fn pop_to_mark(&mut self) -> Result<Vec<Obj>, String> {
        let mark = self.marks.pop().ok_or("a MARK asked for where there is none")?;
        let items = self.stack.split_off(mark);
        // The mark itself.
        self.stack.pop();
        Ok(items)
    }

    fn top(&self) -> Result<&Obj, String> {
        match self.stack.last() {
            Some(Obj::Mark) | None => Err("an object asked for from an empty stack".into()),
            Some(obj) => Ok(obj),
        }
    }

    fn push(&mut self, obj: Obj) {
        self.stack.push(obj);
    }
}

/// Runs the pickle to its STOP and returns the object it builds.
fn unpickle(bytes: &[u8]) -> Result<Obj, String> {
    let mut r = Reader { bytes, at: 0 };
    let mut m = Machine { stack: Vec::new(), marks: Vec::new(), memo: HashMap::new() };
    loop {
        let at = r.at;
        let op = r.u8().map_err(|_| "the pickle ends without its STOP".to_string())?;
        match op {
            0x80 => {
                let version = r.u8()?;
                if version > 5 {
                    return Err(format!("pickle protocol {version}; expected at most 5"));
                }
            }
            b'.' => {
                let obj = m.pop()?;
                return Ok(obj);
            }
            b'(' => {
                m.marks.push(m.stack.len() + 1);
                m.push(Obj::Mark);
            }
            b'N' => m.push(Obj::None),
            0x88 | 0x89 => m.push(Obj::Bool),
            b'K' => {
                let v = r.u8()?;
                m.push(Obj::Int(v.into()));
            }
            b'M' => {
                let v = r.u16()?;
                m.push(Obj::Int(v.into()));
            }
            b'J' => {
                let v = r.u32()? as i32;
                m.push(Obj::Int(v.into()));
            }
            0x8a => {
                let n = r.u8()? as usize;
                let digits = r.take(n)?;
                if n > 8 {
                    return Err(format!("an integer of {n} bytes at byte {at}; expected at most 8"));
                }
                let mut le = [if digits.last().is_some_and(|b| b & 0x80 != 0) { 0xff } else { 0 }; 8];
                le[..n].copy_from_slice(digits);
                m.push(Obj::Int(i64::from_le_bytes(le)));
            }
            b'G' => {
                r.take(8)?;
                m.push(Obj::Float);
            }
            b'X' => {
                let len = r.u32()? as usize;
                let text = std::str::from_utf8(r.take(len)?)
                    .map_err(|_| format!("a string at byte {at} that is not UTF-8"))?;
                m.push(Obj::Str(text.into()));
            }
            0x8c | 0x8d => {
                // SHORT_BINUNICODE, BINUNICODE8 (protocol 4).
                let len = if op == 0x8c {
                    r.u8()? as usize
                } else {
                    usize::try_from(r.u64()?).unwrap_or(usize::MAX)
                };
                let text = std::str::from_utf8(r.take(len)?)
                    .map_err(|_| format!("a string at byte {at} that is not UTF-8"))?;
                m.push(Obj::Str(text.into()));
            }
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                m.push(Obj::Global(Rc::new((module, name))));
            }
            0x93 => {
                // STACK_GLOBAL (protocol 4): the module and the name as strings on the stack.
                let (name, module) = (m.pop()?, m.pop()?);
                let (Obj::Str(module), Obj::Str(name)) = (module, name) else {
                    return Err(format!("STACK_GLOBAL at byte {at} without a module and a name"));
                };
                m.push(Obj::Global(Rc::new((module.to_string(), name.to_string()))));
            }
            0x95 => {
                // FRAME (protocol 4): a length hint for buffered readers.
                r.take(8)?;
            }
            b')' => m.push(tuple(Vec::new())?),
            b't' => {
                let items = m.pop_to_mark()?;
                m.push(tuple(items)?);
            }
            0x85..=0x87 => {
                let items = m.pop_n(usize::from(op - 0x84))?;
                m.push(tuple(items)?);
            }
            b'}' => m.push(Obj::Dict(container(Vec::new()))),
            b']' => m.push(Obj::List(container(Vec::new()))),
            b'd' => {
                let items = m.pop_to_mark()?;
                let dict = Obj::Dict(container(Vec::new()));
                extend(&dict, items, true)?;
                m.push(dict);
            }
            b's' | b'u' | b'a' | b'e' => {
                let items = match op {
                    b's' => m.pop_n(2)?,
                    b'a' => m.pop_n(1)?,
                    _ => m.pop_to_mark()?,
                };
                extend(m.top()?, items, matches!(op, b's' | b'u'))?;
            }
            b'R' | 0x81 => {
                let args = m.pop()?;
                let callable = m.pop()?;
                let ordered_dict = callable.global() == Some(("collections", "OrderedDict"));
                let no_args = matches!(&args, Obj::Tuple(items, _) if items.is_empty());
                if ordered_dict && no_args {
                    m.push(Obj::Dict(container(Vec::new())));
                } else {
                    let depth = callable.contained()?.max(args.contained()?);
                    m.push(Obj::Call(Rc::new((callable, args)), depth));
                }
            }
            b'b' => {
                // BUILD sets an object's state (an OrderedDict's `_metadata`): not needed here.
                m.pop()?;
                m.top()?;
            }
            b'Q' => {
                let id = m.pop()?;
                let depth = id.contained()?;
                m.push(Obj::PersId(Rc::new(id), depth));
            }
            b'q' | b'r' | 0x94 => {
                // BINPUT, LONG_BINPUT, MEMOIZE (protocol 4: the next index).
                let key = match op {
                    b'q' => r.u8()?.into(),
                    b'r' => r.u32()?,
                    _ => u32::try_from(m.memo.len()).map_err(|_| "a memo of more than 2^32 entries")?,
                };
                let obj = m.top()?.clone();
                m.memo.insert(key, obj);
            }
            b'h' | b'j' => {
                let key = if op == b'h' { r.u8()?.into() } else { r.u32()? };
                let obj =
                    m.memo.get(&key).ok_or_else(|| format!("memo entry {key} read before it is written"))?;
                let obj = obj.clone();
                m.push(obj);
            }
            other => {
                return Err(format!(
                    "opcode 0x{other:02x} at byte {at}, which a state dict saved by torch.save does not use"
                ))
            }
        }
    }
}

fn int(obj: &Obj, what: &str) -> Result<usize, String> {
    match obj {
        Obj::Int(v) => usize::try_from(*v).map_err(|_| format!("{what} is {v}; expected 0 or more")),
        other => Err(format!("{what} is {}; expected an int", other.kind())),
    }
}

fn ints(obj: &Obj, what: &str) -> Result<Vec<usize>, String> {
    match obj {
        Obj::Tuple(items, _) => items.iter().map(|i| int(i, what)).collect(),
        other => Err(format!("{what} is {}; expected a tuple of ints", other.kind())),
    }
}

fn args(obj: &Obj, least: usize, what: &str) -> Result<Rc<[Obj]>, String> {
    match obj {
        Obj::Tuple(items, _) if items.len() >= least => Ok(items.clone()),
        Obj::Tuple(items, _) => {
            Err(format!("{what} has {} arguments; expected at least {least}", items.len()))
        }
        other => Err(format!("{what}'s arguments are {}; expected a tuple", other.kind())),
    }
}

fn storage_dtype(class: &str) -> Result<DType, String> {
    Ok(match class {
        "FloatStorage" => DType::F32,
        "DoubleStorage" => DType::F64,
        "HalfStorage" => DType::F16,
        "BFloat16Storage" => DType::BF16,
        "ByteStorage" => DType::U8,
        "LongStorage" => DType::I64,
        other => {
            return Err(format!("storage type {other}; expected Float, Double, Half, BFloat16, Byte or Long"))
        }
    })
}

/// The tensor a value of the state dict rebuilds, `None` if it is not a tensor.
fn tensor_record(name: &str, value: &Obj) -> Result<Option<TensorRecord>, String> {
    let Obj::Call(call, _) = value else { return Ok(None) };
    let (callable, call_args) = (&call.0, &call.1);
    match callable.global() {
        Some(("torch._utils", "_rebuild_parameter")) => {
            let a = args(call_args, 1, "_rebuild_parameter")?;
            tensor_record(name, &a[0])?
                .ok_or_else(|| format!("a parameter of {}, not a tensor", a[0].kind()))
                .map(Some)
        }
        Some(("torch._tensor", "_rebuild_from_type_v2")) => {
            let a = args(call_args, 3, "_rebuild_from_type_v2")?;
            let depth = a[0].contained()?.max(a[2].contained()?);
            tensor_record(name, &Obj::Call(Rc::new((a[0].clone(), a[2].clone())), depth))
        }
        Some(("torch._utils", "_rebuild_tensor_v2")) => {
            let a = args(call_args, 4, "_rebuild_tensor_v2")?;
            let Obj::PersId(id, _) = &a[0] else {
                return Err(format!("the storage is {}; expected a persistent id", a[0].kind()));
            };
            let id = args(id, 5, "the storage's persistent id")?;
            if !matches!(&id[0], Obj::Str(s) if &**s == "storage") {
                return Err("the storage's persistent id does not start with 'storage'".into());
            }
            let dtype = match id[1].global() {
                Some(("torch", class)) => storage_dtype(class)?,
                _ => {
                    return Err(format!(
                        "the storage type is {}; expected a torch storage class",
                        id[1].kind()
                    ))
                }
            };
            let Obj::Str(key) = &id[2] else {
                return Err(format!("the storage key is {}; expected a string", id[2].kind()));
            };
            if key.is_empty() || !key.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') {
                return Err(format!("the storage key {key:?} is not a plain name"));
            }
            let shape = ints(&a[2], "the shape")?;
            let stride = ints(&a[3], "the stride")?;
            if shape.len() != stride.len() {
                return Err(format!("shape {shape:?} and stride {stride:?} differ in rank"));
            }
            Ok(Some(TensorRecord {
                name: name.to_string(),
                dtype,
                storage: key.to_string(),
                storage_len: int(&id[4], "the storage's length")?,
                offset: int(&a[1], "the storage offset")?,
                shape,
                stride,
            }))
        }
        _ => Ok(None),
    }
}

/// The tensors of the state dict pickled in `bytes`, in the dict's order. Values that are not
/// tensors (an `_extra_state`, a step count) are passed over; a tensor whose rebuild arguments
/// are malformed is an error naming it.
pub fn state_dict_records(bytes: &[u8]) -> Result<Vec<TensorRecord>, String> {
    let top = unpickle(bytes)?;
    let Obj::Dict(dict) = &top else {
        return Err(format!("the pickle holds {}; expected a state dict", top.kind()));
    };
    let items = dict.items.borrow();
    let mut records = Vec::new();
    let mut others = Vec::new();
    for pair in items.chunks(2) {
        let Obj::Str(name) = &pair[0] else {
            return Err(format!("a state dict key is {}; expected a string", pair[0].kind()));
        };
        match tensor_record(name, &pair[1]).map_err(|e| format!("tensor `{name}`: {e}"))? {
            Some(record) => records.push(record),
            None => others.push(format!("`{name}` ({})", pair[1].kind())),
        }
    }
    if records.is_empty() && !others.is_empty() {
        return Err(format!(
            "no tensors in the pickled dict, whose entries are {}; expected a state dict \
             (a checkpoint that wraps one should be saved as the state dict alone)",
            others.iter().take(8).cloned().collect::<Vec<_>>().join(", ")
        ));
    }
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refused(pickle: &[u8]) -> String {
        match state_dict_records(pickle) {
            Ok(records) => panic!("accepted: {records:?}"),
            Err(e) => e,
        }
    }

    /// `(x, x)` nested `levels` times through the memo: a copying reader doubles its memory at
    /// each level.
    fn doubling(levels: usize) -> Vec<u8> {
        let mut p = b"\x80\x02X\x01\x00\x00\x00aq\x00".to_vec();
        for _ in 0..levels {
            p.extend_from_slice(b"h\x00h\x00\x86q\x00");
        }
        p.push(b'.');
        p
    }

    #[test]
    fn references_are_shared_and_nesting_is_bounded() {
        // 2^60 strings for a reader that copies; here one string, shared, and an error.
        let started = std::time::Instant::now();
        assert_eq!(refused(&doubling(60)), "the pickle holds a tuple; expected a state dict");
        assert!(started.elapsed().as_secs_f64() < 1.0);
        assert_eq!(
            refused(&doubling(MAX_DEPTH as usize + 1)),
            format!("objects nested more than {MAX_DEPTH} deep")
        );
    }

    #[test]
    fn lengths_past_the_end_and_unknown_opcodes_are_refused() {
        let err = refused(b"\x80\x02X\xff\xff\xff\xffab.");
        assert!(err.contains("4294967295 bytes asked for at byte 7 of 10: the pickle is cut short"), "{err}");
        assert!(refused(b"\x80\x02}").contains("ends without its STOP"));
        assert!(refused(b"\x80\x02}0.").contains("opcode 0x30 at byte 3"));
        assert!(refused(b"\x80\x02\x8a\x09123456789.").contains("an integer of 9 bytes"));
        assert!(refused(b"\x80\x02cnone").contains("without its newline"));
        assert!(refused(b"\x80\x02t.").contains("a MARK asked for where there is none"));
        assert!(refused(b"\x80\x02(.").contains("where the pickle has a mark"));
        assert!(refused(b"\x80\x02h\x05.").contains("memo entry 5 read before it is written"));
        assert!(refused(b"\x80\x02K\x00K\x01K\x02s.").contains("items added to an int"));
    }

    #[test]
    fn containers_cannot_hold_themselves_or_change_once_inside_another() {
        // d = {}; d["a"] = d
        assert!(refused(b"\x80\x02}q\x00(X\x01\x00\x00\x00ah\x00u.").contains("inside itself"));
        // d = {}; t = (d,); d["a"] = 1
        let err = refused(b"\x80\x02}q\x00\x85h\x00(X\x01\x00\x00\x00aK\x01u.");
        assert!(err.contains("already inside another object"), "{err}");
    }

    #[test]
    fn a_dict_without_tensors_names_what_it_holds() {
        // {"epoch": 3, "model": {}}
        let err = refused(b"\x80\x02}(X\x05\x00\x00\x00epochK\x03X\x05\x00\x00\x00model}u.");
        assert!(err.contains("`epoch` (an int), `model` (a dict)"), "{err}");
        assert_eq!(state_dict_records(b"\x80\x02}.").unwrap(), vec![]);
    }
}

//! Decodes pickles (protocols 2-5, the opcodes torch files use plus a few more) into an
//! inert value graph. Nothing is ever imported or called: `GLOBAL` yields a name,
//! `REDUCE`/`NEWOBJ` a call node holding the callee and its arguments, `BINPERSID` a
//! persistent-id node, `BUILD` is ignored. The only special case is
//! `collections.OrderedDict()` (no arguments), which becomes an ordinary dict so that
//! `SETITEMS` can fill it.
//!
//! All composite values live in an arena and refer to each other by index, so shared or
//! even cyclic structure (memo `BINGET`) costs nothing and dropping never recurses.

use anyhow::{anyhow, bail, ensure, Result};
use std::collections::HashMap;

/// A value: an immediate or a reference into [`Pickle::nodes`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum V {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Ref(usize),
}

#[derive(Debug)]
pub enum Node {
    Str(String),
    /// A bytes object (contents not kept).
    Bytes,
    /// An integer that does not fit in i64 (value not kept).
    BigInt,
    Tuple(Vec<V>),
    List(Vec<V>),
    Dict(Vec<(V, V)>),
    Set(Vec<V>),
    Global(String, String),
    /// `func(*args)`, never evaluated.
    Call(V, V),
    PersId(V),
}

#[derive(Debug)]
pub struct Pickle {
    pub nodes: Vec<Node>,
    pub root: V,
}

impl Pickle {
    pub fn node(&self, v: V) -> Option<&Node> {
        match v {
            V::Ref(i) => self.nodes.get(i),
            _ => None,
        }
    }
    pub fn str(&self, v: V) -> Option<&str> {
        match self.node(v)? {
            Node::Str(s) => Some(s),
            _ => None,
        }
    }
    /// A tuple's or list's items.
    pub fn seq(&self, v: V) -> Option<&[V]> {
        match self.node(v)? {
            Node::Tuple(t) | Node::List(t) => Some(t),
            _ => None,
        }
    }
    pub fn dict(&self, v: V) -> Option<&[(V, V)]> {
        match self.node(v)? {
            Node::Dict(d) => Some(d),
            _ => None,
        }
    }
    pub fn global(&self, v: V) -> Option<(&str, &str)> {
        match self.node(v)? {
            Node::Global(m, n) => Some((m, n)),
            _ => None,
        }
    }
}

struct Parser<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<V>,
    marks: Vec<usize>,
    memo: HashMap<u64, V>,
    nodes: Vec<Node>,
}

pub fn parse(data: &[u8]) -> Result<Pickle> {
    let mut p = Parser {
        data,
        pos: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        nodes: Vec::new(),
    };
    let root = p.run()?;
    Ok(Pickle {
        nodes: p.nodes,
        root,
    })
}

impl<'a> Parser<'a> {
    fn take(&mut self, n: u64) -> Result<&'a [u8]> {
        let end = usize::try_from(n)
            .ok()
            .and_then(|n| self.pos.checked_add(n))
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| anyhow!("truncated pickle: {n} bytes wanted at offset {}", self.pos))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let s = self.take(N as u64)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.array::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    fn line(&mut self) -> Result<&'a str> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| anyhow!("unterminated line at offset {}", self.pos))?;
        let s = std::str::from_utf8(&rest[..n])
            .map_err(|_| anyhow!("non-UTF-8 name at offset {}", self.pos))?;
        self.pos += n + 1;
        Ok(s)
    }
    fn utf8(&mut self, n: u64) -> Result<V> {
        let at = self.pos;
        let s = self.take(n)?;
        let s =
            std::str::from_utf8(s).map_err(|_| anyhow!("invalid UTF-8 string at offset {at}"))?;
        Ok(self.alloc(Node::Str(s.to_string())))
    }
    fn bytes(&mut self, n: u64) -> Result<V> {
        self.take(n)?;
        Ok(self.alloc(Node::Bytes))
    }

    fn alloc(&mut self, n: Node) -> V {
        self.nodes.push(n);
        V::Ref(self.nodes.len() - 1)
    }
    fn fence(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }
    fn push(&mut self, v: V) {
        self.stack.push(v);
    }
    fn pop(&mut self) -> Result<V> {
        ensure!(
            self.stack.len() > self.fence(),
            "pickle stack underflow at offset {}",
            self.pos
        );
        self.stack
            .pop()
            .ok_or_else(|| anyhow!("pickle stack underflow"))
    }
    fn top(&self) -> Result<V> {
        ensure!(
            self.stack.len() > self.fence(),
            "pickle stack underflow at offset {}",
            self.pos
        );
        self.stack
            .last()
            .copied()
            .ok_or_else(|| anyhow!("pickle stack underflow"))
    }
    fn pop_mark(&mut self) -> Result<Vec<V>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| anyhow!("no MARK on the pickle stack at offset {}", self.pos))?;
        ensure!(m <= self.stack.len(), "corrupt MARK");
        Ok(self.stack.split_off(m))
    }
    fn node_mut(&mut self, v: V) -> Result<&mut Node> {
        match v {
            V::Ref(i) => self
                .nodes
                .get_mut(i)
                .ok_or_else(|| anyhow!("dangling reference")),
            other => bail!("cannot add items to {other:?}"),
        }
    }
    fn append(&mut self, target: V, items: Vec<V>) -> Result<()> {
        match self.node_mut(target)? {
            Node::List(l) | Node::Set(l) => l.extend(items),
            // Objects built by unknown calls: their items are irrelevant here.
            Node::Call(..) | Node::Global(..) => {}
            _ => bail!("APPEND(S)/ADDITEMS to a non-list"),
        }
        Ok(())
    }
    fn set_items(&mut self, target: V, items: Vec<V>) -> Result<()> {
        ensure!(
            items.len().is_multiple_of(2),
            "SETITEMS with an odd number of items"
        );
        match self.node_mut(target)? {
            Node::Dict(d) => d.extend(items.chunks_exact(2).map(|kv| (kv[0], kv[1]))),
            Node::Call(..) | Node::Global(..) => {}
            _ => bail!("SETITEM(S) on a non-dict"),
        }
        Ok(())
    }
    fn memo_put(&mut self, key: u64) -> Result<()> {
        let v = self.top()?;
        self.memo.insert(key, v);
        Ok(())
    }
    fn memo_get(&mut self, key: u64) -> Result<()> {
        let v = *self
            .memo
            .get(&key)
            .ok_or_else(|| anyhow!("memo key {key} not found at offset {}", self.pos))?;
        self.push(v);
        Ok(())
    }
    fn str_of(&self, v: V) -> Result<String> {
        match v {
            V::Ref(i) => match self.nodes.get(i) {
                Some(Node::Str(s)) => Ok(s.clone()),
                _ => bail!("STACK_GLOBAL with a non-string name"),
            },
            _ => bail!("STACK_GLOBAL with a non-string name"),
        }
    }
    fn call(&mut self, func: V, args: V) -> V {
        let ordered_dict = matches!(
            (self.node_of(func), self.node_of(args)),
            (Some(Node::Global(m, n)), Some(Node::Tuple(a)))
                if m == "collections" && n == "OrderedDict" && a.is_empty()
        );
        if ordered_dict {
            self.alloc(Node::Dict(Vec::new()))
        } else {
            self.alloc(Node::Call(func, args))
        }
    }
    fn node_of(&self, v: V) -> Option<&Node> {
        match v {
            V::Ref(i) => self.nodes.get(i),
            _ => None,
        }
    }

    fn run(&mut self) -> Result<V> {
        loop {
            let at = self.pos;
            ensure!(
                self.nodes.len() <= super::MAX_PICKLE_OBJECTS
                    && self.stack.len() <= super::MAX_PICKLE_OBJECTS
                    && self.memo.len() <= super::MAX_PICKLE_OBJECTS,
                "the pickle builds more than {} objects (at offset {at}): not a checkpoint",
                super::MAX_PICKLE_OBJECTS
            );
            let op = self.u8().map_err(|_| anyhow!("pickle ends without STOP"))?;
            match op {
                0x80 => {
                    // PROTO
                    let v = self.u8()?;
                    ensure!(v <= 5, "unsupported pickle protocol {v}");
                }
                0x95 => {
                    // FRAME: only a length hint.
                    self.u64()?;
                }
                b'.' => return self.pop(), // STOP
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?;
                    self.push(v);
                }
                b'N' => self.push(V::None),
                0x88 => self.push(V::Bool(true)),
                0x89 => self.push(V::Bool(false)),
                b'J' => {
                    let v = self.i32()?;
                    self.push(V::Int(v.into()));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(V::Int(v.into()));
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(V::Int(v.into()));
                }
                0x8a | 0x8b => {
                    // LONG1 / LONG4: little-endian two's complement.
                    let n = if op == 0x8a {
                        u64::from(self.u8()?)
                    } else {
                        let n = self.i32()?;
                        u64::try_from(n).map_err(|_| anyhow!("negative LONG4 length"))?
                    };
                    let b = self.take(n)?;
                    let v = if b.len() <= 8 {
                        let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) {
                            0xff
                        } else {
                            0
                        };
                        let mut a = [fill; 8];
                        a[..b.len()].copy_from_slice(b);
                        V::Int(i64::from_le_bytes(a))
                    } else {
                        self.alloc(Node::BigInt)
                    };
                    self.push(v);
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.array()?);
                    self.push(V::Float(v));
                }
                b'X' => {
                    let n = self.u32()?;
                    let v = self.utf8(n.into())?;
                    self.push(v);
                }
                0x8c => {
                    let n = self.u8()?;
                    let v = self.utf8(n.into())?;
                    self.push(v);
                }
                0x8d => {
                    let n = self.u64()?;
                    let v = self.utf8(n)?;
                    self.push(v);
                }
                b'T' | b'U' => {
                    // BINSTRING / SHORT_BINSTRING (Python 2 str): kept as text.
                    let n = if op == b'T' {
                        u64::try_from(self.i32()?)
                            .map_err(|_| anyhow!("negative BINSTRING length"))?
                    } else {
                        u64::from(self.u8()?)
                    };
                    let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                    let v = self.alloc(Node::Str(s));
                    self.push(v);
                }
                b'B' => {
                    let n = self.u32()?;
                    let v = self.bytes(n.into())?;
                    self.push(v);
                }
                b'C' => {
                    let n = self.u8()?;
                    let v = self.bytes(n.into())?;
                    self.push(v);
                }
                0x8e | 0x96 => {
                    // BINBYTES8 / BYTEARRAY8
                    let n = self.u64()?;
                    let v = self.bytes(n)?;
                    self.push(v);
                }
                b'}' => {
                    let v = self.alloc(Node::Dict(Vec::new()));
                    self.push(v);
                }
                b']' => {
                    let v = self.alloc(Node::List(Vec::new()));
                    self.push(v);
                }
                b')' => {
                    let v = self.alloc(Node::Tuple(Vec::new()));
                    self.push(v);
                }
                0x8f => {
                    let v = self.alloc(Node::Set(Vec::new()));
                    self.push(v);
                }
                b't' => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Node::Tuple(items));
                    self.push(v);
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    let v = self.alloc(Node::Tuple(items));
                    self.push(v);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Node::List(items));
                    self.push(v);
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Node::Set(items));
                    self.push(v);
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    ensure!(items.len() % 2 == 0, "DICT with an odd number of items");
                    let pairs = items.chunks_exact(2).map(|kv| (kv[0], kv[1])).collect();
                    let v = self.alloc(Node::Dict(pairs));
                    self.push(v);
                }
                b'a' => {
                    let item = self.pop()?;
                    let target = self.top()?;
                    self.append(target, vec![item])?;
                }
                b'e' | 0x90 => {
                    // APPENDS / ADDITEMS
                    let items = self.pop_mark()?;
                    let target = self.top()?;
                    self.append(target, items)?;
                }
                b's' => {
                    let value = self.pop()?;
                    let key = self.pop()?;
                    let target = self.top()?;
                    self.set_items(target, vec![key, value])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let target = self.top()?;
                    self.set_items(target, items)?;
                }
                b'q' => {
                    let k = self.u8()?;
                    self.memo_put(k.into())?;
                }
                b'r' => {
                    let k = self.u32()?;
                    self.memo_put(k.into())?;
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?;
                }
                b'h' => {
                    let k = self.u8()?;
                    self.memo_get(k.into())?;
                }
                b'j' => {
                    let k = self.u32()?;
                    self.memo_get(k.into())?;
                }
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    let v = self.alloc(Node::Global(module, name));
                    self.push(v);
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (module, name) = (self.str_of(module)?, self.str_of(name)?);
                    let v = self.alloc(Node::Global(module, name));
                    self.push(v);
                }
                b'R' | 0x81 => {
                    // REDUCE / NEWOBJ: record the call, never perform it.
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let v = self.call(func, args);
                    self.push(v);
                }
                0x92 => {
                    // NEWOBJ_EX: cls, args, kwargs
                    let _kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let v = self.call(cls, args);
                    self.push(v);
                }
                b'b' => {
                    // BUILD: the state (e.g. a state dict's `_metadata`) is ignored.
                    self.pop()?;
                    self.top()?;
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.alloc(Node::PersId(pid));
                    self.push(v);
                }
                _ => bail!("unsupported pickle opcode 0x{op:02x} at offset {at}"),
            }
        }
    }
}

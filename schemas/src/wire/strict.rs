//! Strict decoding of requests: MessagePack exactly as PROTOCOL.md writes
//! it. rmp-serde alone is lenient: it builds structs from positional
//! arrays, bytes from strings or lists of integers, enum variants from
//! their index, and ignores bytes after the message. A server decoding
//! requests with it would accept what the document forbids, and clients
//! written against such a server would break on a stricter one.
//!
//! [`from_slice`] reads the bytes into a value tree, refuses trailing
//! bytes, and hands serde only what the document allows: structs from maps
//! with string keys, `bin` for bytes, enums from their name (unit
//! variants) or a one-key map, `nil` for absent options. Unknown fields
//! are still ignored, as the document says.

use std::fmt::Display;

use rmpv::Value;
use serde::de::{self, DeserializeOwned, IntoDeserializer, Visitor};

/// Why a request does not decode.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StrictError {
    #[error("{0}")]
    Malformed(String),
    /// A dtype string the protocol does not have (`invalid_shape`).
    #[error("{0}")]
    UnknownDType(String),
    /// More values than any request of the protocol holds (`too_large`).
    #[error("the message holds more than {MAX_VALUES} values")]
    TooManyValues,
}

/// Values (map keys, entries, elements) a request may hold. Requests carry
/// their bulk in `bin` Arrays (one value each); a value tree costs tens of
/// bytes per value, so an unbounded count would let a message of many tiny
/// values cost far more memory than its size.
pub const MAX_VALUES: usize = 1 << 20;

/// Prefix of the message [`crate::DType`]'s decoder gives an unknown name.
pub(crate) const UNKNOWN_DTYPE: &str = "unknown dtype ";

impl de::Error for StrictError {
    fn custom<T: Display>(msg: T) -> Self {
        let m = msg.to_string();
        if m.starts_with(UNKNOWN_DTYPE) {
            StrictError::UnknownDType(m)
        } else {
            StrictError::Malformed(m)
        }
    }
}

fn malformed(m: impl Into<String>) -> StrictError {
    StrictError::Malformed(m.into())
}

/// Decodes one whole message, strictly.
pub fn from_slice<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, StrictError> {
    Message::parse(bytes)?.decode()
}

/// A message read into a value tree, not yet decoded.
pub struct Message {
    value: Value,
    /// Bytes after the first value (refused by [`Message::decode`]).
    trailing: usize,
}

impl Message {
    /// Reads the first MessagePack value of `bytes` (at most [`MAX_VALUES`]).
    pub fn parse(bytes: &[u8]) -> Result<Message, StrictError> {
        let end = scan(bytes)?;
        let mut first = &bytes[..end];
        let value = rmpv::decode::read_value(&mut first)
            .map_err(|e| malformed(format!("not a MessagePack value: {e}")))?;
        Ok(Message {
            value,
            trailing: bytes.len() - end,
        })
    }

    /// The top-level map's field `name`, if the message is a map holding it.
    pub fn field(&self, name: &str) -> Option<&Value> {
        match &self.value {
            Value::Map(m) => m
                .iter()
                .find(|(k, _)| k.as_str() == Some(name))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The message as a `T`, strictly.
    pub fn decode<T: DeserializeOwned>(self) -> Result<T, StrictError> {
        if self.trailing > 0 {
            return Err(malformed(format!(
                "{} bytes follow the message",
                self.trailing
            )));
        }
        T::deserialize(Strict(self.value))
    }
}

/// The length of the first MessagePack value of `bytes`, counting its
/// values without building them; more than [`MAX_VALUES`] is an error.
fn scan(bytes: &[u8]) -> Result<usize, StrictError> {
    let short = || malformed("not a MessagePack value: the message ends inside a value");
    let (mut at, mut pending, mut count) = (0usize, 1usize, 0usize);
    // The big-endian length of `n` bytes at `at`.
    let len = |at: usize, n: usize| -> Result<usize, StrictError> {
        let b = bytes.get(at..at + n).ok_or_else(short)?;
        Ok(b.iter().fold(0usize, |acc, &x| (acc << 8) | x as usize))
    };
    while pending > 0 {
        pending -= 1;
        count += 1;
        if count > MAX_VALUES {
            return Err(StrictError::TooManyValues);
        }
        let m = *bytes.get(at).ok_or_else(short)?;
        at += 1;
        // (bytes of payload to skip, values the container adds)
        let (skip, more) = match m {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0),
            0x80..=0x8f => (0, 2 * (m & 0x0f) as usize),
            0x90..=0x9f => (0, (m & 0x0f) as usize),
            0xa0..=0xbf => ((m & 0x1f) as usize, 0),
            0xc4 | 0xd9 => (len(at, 1)? + 1, 0),
            0xc5 | 0xda => (len(at, 2)? + 2, 0),
            0xc6 | 0xdb => (len(at, 4)? + 4, 0),
            0xc7 => (len(at, 1)? + 2, 0),
            0xc8 => (len(at, 2)? + 3, 0),
            0xc9 => (len(at, 4)? + 5, 0),
            0xca => (4, 0),
            0xcb => (8, 0),
            0xcc | 0xd0 => (1, 0),
            0xcd | 0xd1 => (2, 0),
            0xce | 0xd2 => (4, 0),
            0xcf | 0xd3 => (8, 0),
            0xd4 => (2, 0),
            0xd5 => (3, 0),
            0xd6 => (5, 0),
            0xd7 => (9, 0),
            0xd8 => (17, 0),
            0xdc => (2, len(at, 2)?),
            0xdd => (4, len(at, 4)?),
            0xde => (2, 2 * len(at, 2)?),
            0xdf => (4, 2 * len(at, 4)?),
            0xc1 => return Err(malformed("not a MessagePack value: byte 0xc1")),
        };
        at = at
            .checked_add(skip)
            .filter(|&a| a <= bytes.len())
            .ok_or_else(short)?;
        pending = pending.saturating_add(more);
    }
    Ok(at)
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a bool",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bin",
        Value::Array(_) => "an array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension type",
    }
}

struct Strict(Value);

impl Strict {
    fn expected(self, what: &str) -> StrictError {
        malformed(format!("expected {what}, found {}", kind(&self.0)))
    }
}

fn string(s: rmpv::Utf8String) -> Result<String, StrictError> {
    s.into_str()
        .ok_or_else(|| malformed("a string that is not UTF-8"))
}

impl<'de> de::Deserializer<'de> for Strict {
    type Error = StrictError;

    fn deserialize_any<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Nil => v.visit_unit(),
            Value::Boolean(b) => v.visit_bool(b),
            Value::Integer(i) => match (i.as_u64(), i.as_i64()) {
                (Some(u), _) => v.visit_u64(u),
                (None, Some(s)) => v.visit_i64(s),
                _ => Err(malformed("an integer out of range")),
            },
            Value::F32(f) => v.visit_f32(f),
            Value::F64(f) => v.visit_f64(f),
            Value::String(s) => v.visit_string(string(s)?),
            Value::Binary(b) => v.visit_byte_buf(b),
            Value::Array(a) => v.visit_seq(Seq(a.into_iter())),
            Value::Map(m) => v.visit_map(Map {
                entries: m.into_iter(),
                value: None,
            }),
            Value::Ext(..) => Err(malformed(
                "MessagePack extension types are not part of the protocol",
            )),
        }
    }

    fn deserialize_bool<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Boolean(b) => v.visit_bool(b),
            _ => Err(self.expected("a bool")),
        }
    }

    fn deserialize_u64<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Integer(_) => self.deserialize_any(v),
            _ => Err(self.expected("an integer")),
        }
    }

    fn deserialize_f64<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::F32(_) | Value::F64(_) | Value::Integer(_) => self.deserialize_any(v),
            _ => Err(self.expected("a number")),
        }
    }

    fn deserialize_string<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::String(s) => v.visit_string(string(s)?),
            _ => Err(self.expected("a string")),
        }
    }

    fn deserialize_byte_buf<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Binary(b) => v.visit_byte_buf(b),
            _ => Err(self.expected("bin")),
        }
    }

    fn deserialize_option<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Nil => v.visit_none(),
            _ => v.visit_some(self),
        }
    }

    fn deserialize_unit<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Nil => v.visit_unit(),
            _ => Err(self.expected("nil")),
        }
    }

    fn deserialize_unit_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        v: V,
    ) -> Result<V::Value, StrictError> {
        self.deserialize_unit(v)
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        v: V,
    ) -> Result<V::Value, StrictError> {
        v.visit_newtype_struct(self)
    }

    fn deserialize_seq<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Array(a) => v.visit_seq(Seq(a.into_iter())),
            _ => Err(self.expected("an array")),
        }
    }

    fn deserialize_tuple<V: Visitor<'de>>(
        self,
        _len: usize,
        v: V,
    ) -> Result<V::Value, StrictError> {
        self.deserialize_seq(v)
    }

    fn deserialize_tuple_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _len: usize,
        v: V,
    ) -> Result<V::Value, StrictError> {
        self.deserialize_seq(v)
    }

    fn deserialize_map<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Map(m) => v.visit_map(Map {
                entries: m.into_iter(),
                value: None,
            }),
            _ => Err(self.expected("a map")),
        }
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        _fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::Map(_) => self.deserialize_map(v),
            other => Err(malformed(format!(
                "{name} must be a map with named fields, not {}",
                kind(&other)
            ))),
        }
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        name: &'static str,
        _variants: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, StrictError> {
        match self.0 {
            Value::String(s) => v.visit_enum(string(s)?.into_deserializer()),
            Value::Map(m) if m.len() == 1 => {
                let (key, value) = m.into_iter().next().expect("one entry");
                match key {
                    Value::String(s) => v.visit_enum(Variant {
                        name: string(s)?,
                        value,
                    }),
                    other => Err(malformed(format!(
                        "{name}: a variant's name is a string, not {}",
                        kind(&other)
                    ))),
                }
            }
            other => Err(malformed(format!(
                "{name} must be a variant name (a string) or a map of one variant, not {}",
                kind(&other)
            ))),
        }
    }

    fn deserialize_identifier<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_string(v)
    }

    fn deserialize_ignored_any<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        v.visit_unit()
    }

    // The other integer and float widths go through the 64-bit ones; serde's
    // visitors refuse values out of their range.
    fn deserialize_i8<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_u64(v)
    }
    fn deserialize_i16<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_u64(v)
    }
    fn deserialize_i32<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_u64(v)
    }
    fn deserialize_i64<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_u64(v)
    }
    fn deserialize_u8<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_u64(v)
    }
    fn deserialize_u16<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_u64(v)
    }
    fn deserialize_u32<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_u64(v)
    }
    fn deserialize_f32<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_f64(v)
    }
    fn deserialize_char<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_string(v)
    }
    fn deserialize_str<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_string(v)
    }
    fn deserialize_bytes<V: Visitor<'de>>(self, v: V) -> Result<V::Value, StrictError> {
        self.deserialize_byte_buf(v)
    }
}

struct Seq(std::vec::IntoIter<Value>);

impl<'de> de::SeqAccess<'de> for Seq {
    type Error = StrictError;

    fn next_element_seed<T: de::DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, StrictError> {
        self.0
            .next()
            .map(|v| seed.deserialize(Strict(v)))
            .transpose()
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.0.len())
    }
}

struct Map {
    entries: std::vec::IntoIter<(Value, Value)>,
    value: Option<Value>,
}

impl<'de> de::MapAccess<'de> for Map {
    type Error = StrictError;

    fn next_key_seed<K: de::DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, StrictError> {
        match self.entries.next() {
            Some((key, value)) => {
                self.value = Some(value);
                seed.deserialize(Strict(key)).map(Some)
            }
            None => Ok(None),
        }
    }

    fn next_value_seed<T: de::DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<T::Value, StrictError> {
        let value = self
            .value
            .take()
            .ok_or_else(|| malformed("a map value without its key"))?;
        seed.deserialize(Strict(value))
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.entries.len())
    }
}

/// One variant of an enum given as a one-key map.
struct Variant {
    name: String,
    value: Value,
}

impl<'de> de::EnumAccess<'de> for Variant {
    type Error = StrictError;
    type Variant = Strict;

    fn variant_seed<V: de::DeserializeSeed<'de>>(
        self,
        seed: V,
    ) -> Result<(V::Value, Strict), StrictError> {
        let name: de::value::StringDeserializer<StrictError> = self.name.into_deserializer();
        let name = seed.deserialize(name)?;
        Ok((name, Strict(self.value)))
    }
}

impl<'de> de::VariantAccess<'de> for Strict {
    type Error = StrictError;

    fn unit_variant(self) -> Result<(), StrictError> {
        match self.0 {
            Value::Nil => Ok(()),
            _ => Err(self.expected("nil for a variant without data")),
        }
    }

    fn newtype_variant_seed<T: de::DeserializeSeed<'de>>(
        self,
        seed: T,
    ) -> Result<T::Value, StrictError> {
        seed.deserialize(self)
    }

    fn tuple_variant<V: Visitor<'de>>(self, _len: usize, v: V) -> Result<V::Value, StrictError> {
        de::Deserializer::deserialize_seq(self, v)
    }

    fn struct_variant<V: Visitor<'de>>(
        self,
        _fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, StrictError> {
        de::Deserializer::deserialize_map(self, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    struct Msg {
        n: u32,
        #[serde(with = "serde_bytes")]
        data: Vec<u8>,
        pick: Pick,
        maybe: Option<u64>,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(rename_all = "snake_case")]
    enum Pick {
        Best,
        Cell(u32),
    }

    fn map(entries: Vec<(&str, Value)>) -> Value {
        Value::Map(entries.into_iter().map(|(k, v)| (k.into(), v)).collect())
    }

    fn bytes(v: &Value) -> Vec<u8> {
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, v).unwrap();
        out
    }

    fn good() -> Vec<(&'static str, Value)> {
        vec![
            ("n", 3.into()),
            ("data", Value::Binary(vec![1, 2])),
            ("pick", "best".into()),
            ("maybe", Value::Nil),
            ("unknown_field", "ignored".into()),
        ]
    }

    fn with(key: &str, value: Value) -> Vec<u8> {
        let entries = good()
            .into_iter()
            .map(|(k, v)| if k == key { (k, value.clone()) } else { (k, v) })
            .collect();
        bytes(&map(entries))
    }

    #[test]
    fn what_the_document_writes_decodes() {
        let m: Msg = from_slice(&bytes(&map(good()))).unwrap();
        assert_eq!(
            m,
            Msg {
                n: 3,
                data: vec![1, 2],
                pick: Pick::Best,
                maybe: None
            }
        );
        let m: Msg = from_slice(&with("pick", map(vec![("cell", 7.into())]))).unwrap();
        assert_eq!(m.pick, Pick::Cell(7));
    }

    #[test]
    fn what_it_does_not_is_refused_with_a_reason() {
        let positional = Value::Array(vec![
            3.into(),
            Value::Binary(vec![1, 2]),
            "best".into(),
            Value::Nil,
        ]);
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (
                bytes(&positional),
                "Msg must be a map with named fields, not an array",
            ),
            (
                with("data", "\u{1}\u{2}".into()),
                "expected bin, found a string",
            ),
            (
                with("data", Value::Array(vec![1.into(), 2.into()])),
                "expected bin, found an array",
            ),
            (with("pick", 0.into()), "Pick must be a variant name"),
            (
                with("n", Value::Binary(vec![3])),
                "expected an integer, found bin",
            ),
            (with("n", (-1).into()), "invalid value"),
            (
                [bytes(&map(good())), vec![0xc0]].concat(),
                "1 bytes follow the message",
            ),
            (vec![0x92, 0x01], "not a MessagePack value"),
            (vec![0xc1], "byte 0xc1"),
        ];
        for (b, says) in cases {
            let e = from_slice::<Msg>(&b).unwrap_err().to_string();
            assert!(e.contains(says), "{e:?} should say {says:?}");
        }
    }

    #[test]
    fn a_message_of_many_tiny_values_is_refused_before_it_is_built() {
        // An array32 of MAX_VALUES + 1 nils: 1 MiB of bytes, far more as a tree.
        let n = MAX_VALUES as u32 + 1;
        let mut b = vec![0xdd];
        b.extend_from_slice(&n.to_be_bytes());
        b.resize(b.len() + n as usize, 0xc0);
        assert_eq!(
            from_slice::<Vec<()>>(&b).unwrap_err(),
            StrictError::TooManyValues
        );
        let e = from_slice::<Vec<()>>(&[0x93, 0xc0]).unwrap_err();
        assert!(e.to_string().contains("ends inside"), "{e}");
        // The scan measures exactly what rmpv reads.
        let ok = rmp_serde::to_vec_named(&vec![vec![1u64, 300, 70_000], vec![u64::MAX]]).unwrap();
        assert_eq!(scan(&ok).unwrap(), ok.len());
    }
}

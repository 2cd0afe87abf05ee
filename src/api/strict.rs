//! Request bodies read strictly: every struct of a request must come from a
//! JSON object.
//!
//! serde's derived `Deserialize` fills a struct from a JSON array by
//! position too (serde-rs/serde#1587, which serde keeps for compatibility),
//! so `[[3,4],3,5000]` would start a capture with its fields taken in
//! declaration order and get around `deny_unknown_fields`. No crate offers
//! a deserializer that refuses it, so this one is written here: it walks a
//! parsed [`Value`] like `serde_json`'s own, but answers a struct asked of
//! an array with an error, at every depth (its maps and sequences hand
//! their values on wrapped in it again). Everything else (numbers, strings,
//! options, enums, sequences where a `Vec` is wanted) behaves as
//! `serde_json::from_value` does.

use axum::Json;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use serde::de::{
    self, DeserializeSeed, Deserializer, IntoDeserializer, MapAccess, SeqAccess, Visitor,
};
use serde::forward_to_deserialize_any;
use serde_json::{Map, Value};

use super::error::ApiError;

/// JSON body extractor whose rejections are [`ApiError`]s. The body must be
/// a JSON object, and so must every struct nested in it
/// (this module: serde alone would fill a struct from an array by position).
#[derive(Debug)]
pub struct ApiJson<T>(pub T);

impl<T, S> FromRequest<S> for ApiJson<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        let Json(value) = Json::<serde_json::Value>::from_request(req, state).await?;
        from_value(&value).map(ApiJson).map_err(|e| {
            ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_request",
                e.to_string(),
            )
        })
    }
}

/// Deserializes `T` from `value`, refusing an array wherever `T` (or any
/// struct nested in it) wants an object. Errors name the path
/// (`solve.depths: …`).
pub fn from_value<T: de::DeserializeOwned>(
    value: &Value,
) -> Result<T, serde_path_to_error::Error<serde_json::Error>> {
    serde_path_to_error::deserialize(Strict(value))
}

/// A JSON number written with a fraction part of zero (`1342.0`, `2e3`).
enum Whole {
    Unsigned(u64),
    Signed(i64),
}

/// `n` as a whole number when it is one written as a float: JSON Schema
/// (and the OpenAPI document) call `1342.0` an integer, so an integer field
/// takes it. Beyond ±2^53 a float is not exact, and stays a float (which an
/// integer field refuses).
fn whole_number(n: &serde_json::Number) -> Option<Whole> {
    const EXACT: f64 = 9_007_199_254_740_992.0; // 2^53
    let f = n.as_f64().filter(|_| n.is_f64())?;
    if f.fract() != 0.0 || f.abs() > EXACT {
        return None;
    }
    Some(if f >= 0.0 {
        Whole::Unsigned(f as u64)
    } else {
        Whole::Signed(f as i64)
    })
}

/// A [`Value`] that fills structs only from objects.
#[derive(Clone, Copy)]
struct Strict<'a>(&'a Value);

impl<'de> Deserializer<'de> for Strict<'_> {
    type Error = serde_json::Error;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        match self.0 {
            Value::Null => visitor.visit_unit(),
            Value::Bool(b) => visitor.visit_bool(*b),
            Value::Number(n) => match whole_number(n) {
                Some(Whole::Unsigned(u)) => visitor.visit_u64(u),
                Some(Whole::Signed(i)) => visitor.visit_i64(i),
                None => n.deserialize_any(visitor),
            },
            Value::String(s) => visitor.visit_str(s),
            Value::Array(items) => {
                // As serde_json's own: a visitor that stops early (a
                // fixed-size array, a tuple) leaves elements over, which is
                // an error, not a silent truncation.
                let mut seq = Items(items.iter());
                let value = visitor.visit_seq(&mut seq)?;
                let left = seq.0.len();
                if left == 0 {
                    Ok(value)
                } else {
                    Err(de::Error::invalid_length(
                        items.len(),
                        &format!("an array of {} elements", items.len() - left).as_str(),
                    ))
                }
            }
            Value::Object(map) => visitor.visit_map(Fields::new(map)),
        }
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        _fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, Self::Error> {
        match self.0 {
            Value::Object(map) => visitor.visit_map(Fields::new(map)),
            other => Err(de::Error::custom(format!(
                "expected a JSON object ({name}), found {}",
                kind(other)
            ))),
        }
    }

    fn deserialize_map<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        match self.0 {
            Value::Object(map) => visitor.visit_map(Fields::new(map)),
            other => Err(de::Error::custom(format!(
                "expected a JSON object, found {}",
                kind(other)
            ))),
        }
    }

    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        match self.0 {
            Value::Null => visitor.visit_none(),
            _ => visitor.visit_some(self),
        }
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value, Self::Error> {
        visitor.visit_newtype_struct(self)
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        name: &'static str,
        variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, Self::Error> {
        // Externally tagged enums: a variant name, or `{variant: content}`.
        // Their content is not a request struct of ours; serde_json's own
        // handling is kept.
        self.0.clone().deserialize_enum(name, variants, visitor)
    }

    forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string
        bytes byte_buf unit unit_struct seq tuple tuple_struct identifier
        ignored_any
    }
}

/// What a JSON value is, for an error message.
fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// The elements of an array, each strict.
struct Items<'a>(std::slice::Iter<'a, Value>);

impl<'de> SeqAccess<'de> for Items<'_> {
    type Error = serde_json::Error;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, Self::Error> {
        self.0
            .next()
            .map(|v| seed.deserialize(Strict(v)))
            .transpose()
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.0.len())
    }
}

/// The entries of an object, each value strict.
struct Fields<'a> {
    entries: serde_json::map::Iter<'a>,
    value: Option<&'a Value>,
}

impl<'a> Fields<'a> {
    fn new(map: &'a Map<String, Value>) -> Self {
        Self {
            entries: map.iter(),
            value: None,
        }
    }
}

impl<'de> MapAccess<'de> for Fields<'_> {
    type Error = serde_json::Error;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, Self::Error> {
        match self.entries.next() {
            Some((key, value)) => {
                self.value = Some(value);
                let key: de::value::StrDeserializer<'_, serde_json::Error> =
                    key.as_str().into_deserializer();
                seed.deserialize(key).map(Some)
            }
            None => Ok(None),
        }
    }

    fn next_value_seed<V: DeserializeSeed<'de>>(
        &mut self,
        seed: V,
    ) -> Result<V::Value, Self::Error> {
        let value = self
            .value
            .take()
            .ok_or_else(|| de::Error::custom("a value asked for before its key"))?;
        seed.deserialize(Strict(value))
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.entries.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;
    use serde_json::json;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        depth: f64,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        pitches: Vec<u32>,
        label: Option<String>,
        inner: Option<Inner>,
        list: Option<Vec<Inner>>,
    }

    #[test]
    fn a_fixed_size_array_refuses_extra_elements() {
        #[derive(Debug, Deserialize)]
        struct Span {
            #[allow(dead_code)]
            x: [f64; 2],
        }
        assert!(from_value::<Span>(&json!({"x": [1.0, 2.0]})).is_ok());
        for bad in [json!([1.0, 2.0, 3.0]), json!([1.0])] {
            assert!(from_value::<Span>(&json!({ "x": bad })).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_whole_number_written_as_a_float_fills_an_integer_field() {
        let v: Outer = from_value(
            &json!({"pitches": [3.0, 4e0], "label": null, "inner": {"depth": 2.0},
                                          "list": null}),
        )
        .unwrap();
        assert_eq!(v.pitches, vec![3, 4]);
        assert_eq!(v.inner, Some(Inner { depth: 2.0 }));
        // A fraction, a negative or a float beyond 2^53 is still refused.
        for bad in [json!([3.5]), json!([-3.0]), json!([1e300])] {
            let e = from_value::<Outer>(
                &json!({"pitches": bad, "label": null, "inner": null, "list": null}),
            );
            assert!(e.is_err(), "{bad} was taken");
        }
    }

    #[test]
    fn objects_deserialize_as_serde_json_would() {
        let v = json!({"pitches": [3, 4], "label": "x", "inner": {"depth": 2.5},
                       "list": [{"depth": 1.0}]});
        let strict: Outer = from_value(&v).unwrap();
        let plain: Outer = serde_json::from_value(v).unwrap();
        assert_eq!(strict, plain);
        assert_eq!(strict.inner, Some(Inner { depth: 2.5 }));
    }

    #[test]
    fn an_array_where_a_struct_is_wanted_is_refused_at_every_depth() {
        // serde_json alone takes all three.
        for (v, path) in [
            (json!([[3, 4], "x", null, null]), "."),
            (json!({"pitches": [3], "inner": [2.5]}), "inner"),
            (json!({"pitches": [3], "list": [[1.0]]}), "list[0]"),
        ] {
            assert!(serde_json::from_value::<Outer>(v.clone()).is_ok(), "{v}");
            let e = from_value::<Outer>(&v).unwrap_err();
            assert_eq!(e.path().to_string(), path, "{v}: {e}");
            assert!(e.to_string().contains("expected a JSON object"), "{v}: {e}");
        }
    }

    #[test]
    fn unknown_fields_and_wrong_types_keep_their_messages_and_paths() {
        let e = from_value::<Outer>(&json!({"pitches": [3], "extra": 1})).unwrap_err();
        assert!(e.to_string().contains("unknown field `extra`"), "{e}");
        let e = from_value::<Outer>(&json!({"pitches": ["a"]})).unwrap_err();
        assert_eq!(e.path().to_string(), "pitches[0]", "{e}");
        let e = from_value::<Outer>(&json!("text")).unwrap_err();
        assert!(e.to_string().contains("a string"), "{e}");
    }
}

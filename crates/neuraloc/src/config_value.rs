//! The two types every stage's configuration is written with: [`Auto`], a value that is either
//! `"auto"` (derived from the data or the machine by the stage that uses it) or explicit, and
//! [`InvalidValue`], the typed error of a stage's `validate`, which names the key. A leaf
//! module: the stages import it, and it imports none of them.

use std::borrow::Cow;

use schemars::{json_schema, JsonSchema, Schema, SchemaGenerator};
use serde::de::{DeserializeOwned, IntoDeserializer};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A value of a configuration section that its `validate` refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {message}")]
pub struct InvalidValue {
    /// The dotted key within the section (`graph.alpha`), or within the whole configuration
    /// once [`InvalidValue::in_section`] has prefixed it (`localize.graph.alpha`).
    pub key: String,
    /// What the value must be.
    pub message: String,
}

impl InvalidValue {
    pub fn new(key: &str, message: &str) -> Self {
        Self {
            key: key.to_string(),
            message: message.to_string(),
        }
    }

    /// The same error with its key under `section`.
    pub fn in_section(self, section: &str) -> Self {
        Self {
            key: format!("{section}.{}", self.key),
            message: self.message,
        }
    }
}

/// The first failed check of a list of `(ok, key, message)`, as an error.
pub fn first_failure(checks: &[(bool, &str, &str)]) -> Result<(), InvalidValue> {
    match checks.iter().find(|(ok, _, _)| !ok) {
        Some((_, key, message)) => Err(InvalidValue::new(key, message)),
        None => Ok(()),
    }
}

/// `"auto"` or a value, in TOML as the string `"auto"` or the value itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Auto<T> {
    #[default]
    Auto,
    Value(T),
}

impl<T: Clone> Auto<T> {
    /// The explicit value, if any.
    pub fn get(&self) -> Option<T> {
        match self {
            Auto::Auto => None,
            Auto::Value(v) => Some(v.clone()),
        }
    }

    /// Overwrites `slot` with the explicit value; `"auto"` leaves it.
    pub fn set(&self, slot: &mut T) {
        if let Auto::Value(v) = self {
            *slot = v.clone();
        }
    }
}

impl<T: Serialize> Serialize for Auto<T> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Auto::Auto => s.serialize_str("auto"),
            Auto::Value(v) => v.serialize(s),
        }
    }
}

impl<'de, T: DeserializeOwned> Deserialize<'de> for Auto<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // Read the raw value first: a string is "auto" or a string-valued T (a path, a name).
        let raw = toml::Value::deserialize(d)?;
        match raw {
            toml::Value::String(s) if s == "auto" => Ok(Auto::Auto),
            toml::Value::String(s) => {
                let de: serde::de::value::StringDeserializer<D::Error> =
                    s.clone().into_deserializer();
                T::deserialize(de).map(Auto::Value).map_err(|_| {
                    serde::de::Error::custom(format!("expected \"auto\" or a value, got {s:?}"))
                })
            }
            other => {
                let shown = other.to_string();
                other
                    .try_into()
                    .map(Auto::Value)
                    .map_err(|e: toml::de::Error| {
                        serde::de::Error::custom(format!(
                            "expected \"auto\" or a value, got {shown}: {}",
                            e.message()
                        ))
                    })
            }
        }
    }
}

impl<T: JsonSchema> JsonSchema for Auto<T> {
    fn schema_name() -> Cow<'static, str> {
        format!("Auto_{}", T::schema_name()).into()
    }

    fn json_schema(generator: &mut SchemaGenerator) -> Schema {
        json_schema!({
            "anyOf": [generator.subschema_for::<T>(), { "const": "auto" }]
        })
    }
}

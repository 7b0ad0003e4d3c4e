//! A setting that is either `"auto"` (derived from the data or the machine by the stage that
//! uses it) or an explicit value.

use serde::de::{DeserializeOwned, IntoDeserializer};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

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

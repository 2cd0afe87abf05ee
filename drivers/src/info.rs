//! [`DeviceInfo`] (what a factory lists) and [`Selector`] (how a config or the
//! command line names one device).

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::DriverError;

/// The role a device plays in the rig.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceRole {
    /// Shows the patterns.
    Projector,
    /// Grabs the frames.
    Camera,
    /// Moves the object (XY stage).
    Stage,
    /// Hardware trigger controller.
    Trigger,
    /// White reference target the rig puts in front of the object.
    Reference,
}

impl DeviceRole {
    /// Lower-case name (`camera`, …).
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Projector => "projector",
            Self::Camera => "camera",
            Self::Stage => "stage",
            Self::Trigger => "trigger",
            Self::Reference => "reference",
        }
    }
}

/// One device as a factory sees it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeviceInfo {
    /// What it does in the rig.
    pub role: DeviceRole,
    /// Backend name (`mock`, `aravis`, `v4l`, `kms`, `x11`, `dlpc350`, `serial`).
    pub backend: String,
    /// Backend-specific stable id (serial number, device path, connector).
    pub id: String,
    /// Vendor name, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vendor: Option<String>,
    /// Model name, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// Serial number, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub serial: Option<String>,
}

impl DeviceInfo {
    /// A human-readable name: `backend:id (vendor model)`.
    pub fn display_name(&self) -> String {
        let mut s = format!("{}:{}", self.backend, self.id);
        let label: Vec<&str> = [self.vendor.as_deref(), self.model.as_deref()]
            .into_iter()
            .flatten()
            .collect();
        if !label.is_empty() {
            s.push_str(&format!(" ({})", label.join(" ")));
        }
        s
    }
}

/// Names one device: `backend` or `backend:key=value,key=value`.
///
/// A bare value after the colon (`v4l:/dev/video0`) is the key `id`. Keys a
/// factory understands are its own (`serial`, `ip`, `model`, `path`…); the
/// generic [`matches`](Self::matches) compares `id`, `vendor`, `model` and
/// `serial` against a [`DeviceInfo`].
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Selector {
    /// Backend name.
    pub backend: String,
    /// Key/value constraints.
    pub keys: BTreeMap<String, String>,
}

impl Selector {
    /// A selector for any device of `backend`.
    pub fn backend(backend: impl Into<String>) -> Self {
        Self {
            backend: backend.into(),
            keys: BTreeMap::new(),
        }
    }

    /// The value of `key`, if constrained.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.keys.get(key).map(String::as_str)
    }

    /// Whether `info` satisfies the generic keys (`id`, `vendor`, `model`,
    /// `serial`) of this selector and has its backend. Other keys are left to
    /// the factory.
    pub fn matches(&self, info: &DeviceInfo) -> bool {
        if info.backend != self.backend {
            return false;
        }
        let check = |key: &str, value: Option<&str>| match self.get(key) {
            None => true,
            Some(want) => value == Some(want),
        };
        check("id", Some(&info.id))
            && check("vendor", info.vendor.as_deref())
            && check("model", info.model.as_deref())
            && check("serial", info.serial.as_deref())
    }
}

impl FromStr for Selector {
    type Err = DriverError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |reason: &str| DriverError::BadSelector {
            selector: s.to_string(),
            reason: reason.to_string(),
        };
        let (backend, rest) = match s.split_once(':') {
            Some((b, r)) => (b, Some(r)),
            None => (s, None),
        };
        if backend.is_empty()
            || !backend
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return Err(bad("the backend name must be letters, digits, '-' or '_'"));
        }
        let mut keys = BTreeMap::new();
        if let Some(rest) = rest {
            if rest.is_empty() {
                return Err(bad("nothing after ':'"));
            }
            if !rest.contains('=') {
                keys.insert("id".to_string(), rest.to_string());
            } else {
                for part in rest.split(',') {
                    let (k, v) = part
                        .split_once('=')
                        .ok_or_else(|| bad("expected key=value pairs separated by ','"))?;
                    if k.is_empty() || v.is_empty() {
                        return Err(bad("empty key or value"));
                    }
                    if keys.insert(k.to_string(), v.to_string()).is_some() {
                        return Err(bad("a key appears twice"));
                    }
                }
            }
        }
        Ok(Self {
            backend: backend.to_string(),
            keys,
        })
    }
}

impl TryFrom<String> for Selector {
    type Error = DriverError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<Selector> for String {
    fn from(s: Selector) -> String {
        s.to_string()
    }
}

impl fmt::Display for Selector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.backend)?;
        if self.keys.is_empty() {
            return Ok(());
        }
        f.write_str(":")?;
        let parts: Vec<String> = self.keys.iter().map(|(k, v)| format!("{k}={v}")).collect();
        f.write_str(&parts.join(","))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> DeviceInfo {
        DeviceInfo {
            role: DeviceRole::Camera,
            backend: "aravis".into(),
            id: "Aravis-Fake-GV01".into(),
            vendor: Some("Aravis".into()),
            model: Some("Fake".into()),
            serial: Some("GV01".into()),
        }
    }

    #[test]
    fn parses_bare_keyed_and_id_forms() {
        let s: Selector = "mock".parse().unwrap();
        assert_eq!(s, Selector::backend("mock"));
        let s: Selector = "v4l:/dev/video0".parse().unwrap();
        assert_eq!(s.get("id"), Some("/dev/video0"));
        let s: Selector = "aravis:serial=GV01,model=Fake".parse().unwrap();
        assert_eq!(s.get("serial"), Some("GV01"));
        assert_eq!(s.to_string(), "aravis:model=Fake,serial=GV01");
        assert_eq!(s.to_string().parse::<Selector>().unwrap(), s);
    }

    #[test]
    fn rejects_malformed_selectors_with_the_reason() {
        for bad in ["", ":x", "a b", "x:", "x:k=", "x:k=1,k=2", "x:a=1,b"] {
            let e = bad.parse::<Selector>().unwrap_err();
            assert_eq!(e.code(), "device_bad_selector", "{bad}");
        }
    }

    #[test]
    fn matching_checks_backend_and_generic_keys() {
        let i = info();
        assert!("aravis".parse::<Selector>().unwrap().matches(&i));
        assert!(
            "aravis:serial=GV01"
                .parse::<Selector>()
                .unwrap()
                .matches(&i)
        );
        assert!(
            !"aravis:serial=GV02"
                .parse::<Selector>()
                .unwrap()
                .matches(&i)
        );
        assert!(!"v4l".parse::<Selector>().unwrap().matches(&i));
        assert_eq!(i.display_name(), "aravis:Aravis-Fake-GV01 (Aravis Fake)");
    }

    #[test]
    fn serde_uses_the_string_form() {
        let s: Selector = serde_json::from_str("\"aravis:ip=127.0.0.1\"").unwrap();
        assert_eq!(s.get("ip"), Some("127.0.0.1"));
        assert_eq!(
            serde_json::to_string(&s).unwrap(),
            "\"aravis:ip=127.0.0.1\""
        );
        assert!(serde_json::from_str::<Selector>("\"a b\"").is_err());
    }
}

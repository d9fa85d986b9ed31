//! A config as TOML text: printing it, embedding it in binary formats
//! ([`as_toml`]), and comparing two configs field by field (dotted TOML
//! paths). Named `toml_text`, not `toml`, so that it never shadows the
//! `toml` crate it uses.

use super::sections::Config;

/// Serde adapter that stores a [`Config`] as its TOML text inside binary
/// formats (policy files). Postcard is not self-describing, so a struct
/// field added to `Config` later (with a serde default) would make every
/// older file undecodable; TOML text keeps them readable.
pub mod as_toml {
    use super::Config;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(c: &Config, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&c.to_toml())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Config, D::Error> {
        let text = String::deserialize(d)?;
        Config::from_toml_str(&text, "embedded config").map_err(serde::de::Error::custom)
    }
}

impl Config {
    /// The resolved configuration as TOML (round-trips through `from_toml_str`).
    pub fn to_toml(&self) -> String {
        // Serialising plain data structs to TOML cannot fail: no maps with
        // non-string keys, no NaN-only constraints.
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialise config: {e}\n"))
    }

    /// The config as a user edits it (`tandem config show`): [`to_toml`]
    /// with each field that is at its value derived from the aircraft
    /// commented out, so that editing the aircraft moves it. Reads back as
    /// the same config.
    ///
    /// [`to_toml`]: Self::to_toml
    pub fn to_toml_for_editing(&self) -> String {
        let derived = self.fields_at_derived_values();
        let mut section = String::new();
        let mut out = String::new();
        for line in self.to_toml().lines() {
            if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                section = name.to_string();
            }
            let key = line.split_once(" = ").map(|(k, _)| k.trim());
            if derived.iter().any(|(s, k)| *s == section && Some(*k) == key) {
                out.push_str(&format!(
                    "# {line}  # derived from the aircraft (uav, target); set it to fix it\n"
                ));
            } else {
                out.push_str(line);
                out.push('\n');
            }
        }
        out
    }

    /// The model fields (vehicles, roll library, `Ts`, target, sensor) in
    /// which `self` and `other` differ, as [`Config::diff`] words them: a
    /// baseline or feature source must share these with the job it serves.
    pub fn model_differences(&self, other: &Config) -> Vec<String> {
        const MODEL_FIELDS: &[&str] = &["uav.", "roll_library.", "timing.ts", "target.", "sensor."];
        self.diff(other)
            .into_iter()
            .filter(|d| MODEL_FIELDS.iter().any(|f| d.starts_with(f)))
            .collect()
    }

    /// The fields whose values differ, as `field: old -> new` with dotted
    /// TOML paths (what a refused resume reports).
    pub fn diff(&self, other: &Config) -> Vec<String> {
        fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        let key = if prefix.is_empty() {
                            k.clone()
                        } else {
                            format!("{prefix}.{k}")
                        };
                        flatten(&key, v, out);
                    }
                }
                other => {
                    out.insert(prefix.to_string(), other.to_string());
                }
            }
        }
        let table = |c: &Config| {
            let mut m = std::collections::BTreeMap::new();
            if let Ok(v) = toml::Value::try_from(c) {
                flatten("", &v, &mut m);
            }
            m
        };
        let (a, b) = (table(self), table(other));
        let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        keys.into_iter()
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| {
                let show = |m: &std::collections::BTreeMap<String, String>| {
                    m.get(k).cloned().unwrap_or_else(|| "(unset)".into())
                };
                format!("{k}: {} -> {}", show(&a), show(&b))
            })
            .collect()
    }
}

//! The config as documented TOML: every key under a comment saying what it does and its
//! default. The descriptions are the doc comments of the sections' fields, read from the JSON
//! schema that `schemars` derives from them ([`describe`]): a key's description is written once,
//! on its field. A test checks that every key has one.

use std::collections::BTreeMap;

use serde_json::Value;

use super::Config;

/// The description of every section and key of [`Config`], by dotted path.
pub fn describe() -> BTreeMap<String, String> {
    let schema = schemars::schema_for!(Config);
    let root = schema.as_value();
    let mut out = BTreeMap::new();
    walk(root, root, "", &mut out);
    out
}

/// The object schema that `schema` is, or refers to with `$ref` (within `root`'s `$defs`).
fn resolve<'a>(root: &'a Value, schema: &'a Value) -> &'a Value {
    match schema.get("$ref").and_then(Value::as_str) {
        Some(r) => r
            .strip_prefix("#/")
            .map(|p| p.split('/').fold(root, |v, k| &v[k]))
            .unwrap_or(schema),
        None => schema,
    }
}

fn walk(root: &Value, schema: &Value, path: &str, out: &mut BTreeMap<String, String>) {
    let Some(props) = resolve(root, schema)
        .get("properties")
        .and_then(Value::as_object)
    else {
        return;
    };
    for (key, prop) in props {
        let p = if path.is_empty() {
            key.clone()
        } else {
            format!("{path}.{key}")
        };
        // The field's own doc comment, else (a section without one) its type's.
        let text = prop
            .get("description")
            .or_else(|| resolve(root, prop).get("description"))
            .and_then(Value::as_str);
        if let Some(text) = text {
            out.insert(
                p.clone(),
                text.split_whitespace().collect::<Vec<_>>().join(" "),
            );
        }
        walk(root, prop, &p, out);
    }
}

/// A TOML value as written in the file; f32 settings print with their own shortest digits.
fn format_value(v: &toml::Value) -> String {
    match v {
        toml::Value::Float(f) if f.is_finite() => {
            let narrow = *f as f32;
            if narrow as f64 == *f {
                format!("{narrow:?}")
            } else {
                format!("{f:?}")
            }
        }
        other => other.to_string(),
    }
}

fn lookup<'a>(t: Option<&'a toml::Table>, key: &str) -> Option<&'a toml::Value> {
    t.and_then(|t| t.get(key))
}

fn comment(out: &mut String, text: &str) {
    // Wrapped at about 96 columns so that the file reads in a terminal.
    let mut line = String::from("#");
    for word in text.split_whitespace() {
        if line.len() + word.len() > 96 && line.len() > 1 {
            out.push_str(&line);
            out.push('\n');
            line = String::from("#");
        }
        line.push(' ');
        line.push_str(word);
    }
    out.push_str(&line);
    out.push('\n');
}

fn table(
    out: &mut String,
    docs: &BTreeMap<String, String>,
    path: &str,
    t: &toml::Table,
    defaults: Option<&toml::Table>,
) {
    let join = |k: &str| {
        if path.is_empty() {
            k.to_string()
        } else {
            format!("{path}.{k}")
        }
    };
    for (k, v) in t.iter().filter(|(_, v)| !v.is_table()) {
        let p = join(k);
        let mut text = docs
            .get(&p)
            .map_or("(no description)", String::as_str)
            .to_string();
        if let Some(d) = lookup(defaults, k) {
            text.push_str(&format!(" Default: {}.", format_value(d)));
        }
        comment(out, &text);
        out.push_str(&format!("{k} = {}\n", format_value(v)));
    }
    for (k, v) in t.iter() {
        let Some(sub) = v.as_table() else { continue };
        let p = join(k);
        out.push('\n');
        match (p.as_str(), docs.get(&p)) {
            ("provenance", _) => comment(
                out,
                "What produced this file: written by runs, ignored when read (rerun with --config).",
            ),
            (_, Some(d)) => comment(out, d),
            _ => {}
        }
        out.push_str(&format!("[{p}]\n"));
        let sub_defaults = lookup(defaults, k).and_then(|d| d.as_table());
        table(out, docs, &p, sub, sub_defaults);
    }
}

/// The config as commented TOML (parses back to the same config).
pub fn render(config: &Config) -> String {
    let value = toml::Table::try_from(config).expect("the config serializes to a TOML table");
    let defaults = toml::Table::try_from(Config::default()).expect("defaults serialize");
    let mut out = String::new();
    comment(
        &mut out,
        "neuraloc configuration. Every key is optional: a file may hold any subset, the rest \
         takes the defaults shown here. Command-line flags win over the file. \
         `neuraloc config print [--config FILE]` prints the effective configuration.",
    );
    table(&mut out, &describe(), "", &value, Some(&defaults));
    out
}

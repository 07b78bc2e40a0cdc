//! `matchingd config`: the effective config as TOML that reads back as the same config, every key
//! under its doc line (the field's doc comment, through the config's JSON schema), with its
//! default beside it where the value differs, and the keys left unset as comments.

use anyhow::Context;
use serde_json::Value as Json;
use toml::{Table, Value};

use crate::config::Config;

/// Comment lines are wrapped at this many columns.
const WIDTH: usize = 99;

/// The annotated TOML of `config` (see the module doc).
pub fn annotated(config: &Config) -> anyhow::Result<String> {
    let schema =
        serde_json::to_value(schemars::schema_for!(Config)).context("the config's JSON schema")?;
    let effective = table_of(config)?;
    let default = table_of(&Config::default())?;
    let mut out = String::new();
    write_table(&mut out, &schema, &schema, &[], &effective, Some(&default))?;
    Ok(out)
}

/// `config` as a TOML table, keys in their declared order.
fn table_of(config: &Config) -> anyhow::Result<Table> {
    Table::try_from(config).context("the config as TOML")
}

/// The object schema `node` stands for: itself, or the definition its `$ref` names.
fn resolve<'a>(root: &'a Json, node: &'a Json) -> &'a Json {
    match node.get("$ref").and_then(Json::as_str) {
        Some(reference) => reference
            .strip_prefix("#/")
            .map(|pointer| format!("/{pointer}"))
            .and_then(|pointer| root.pointer(&pointer))
            .unwrap_or(node),
        None => node,
    }
}

/// The doc line of property `key` of `node`.
fn description<'a>(node: &'a Json, key: &str) -> Option<&'a str> {
    node.get("properties")?
        .get(key)?
        .get("description")?
        .as_str()
}

/// `text` as `# ` comment lines of at most [`WIDTH`] columns.
fn write_comment(out: &mut String, text: &str) {
    for paragraph in text.lines() {
        let mut line = String::from("#");
        for word in paragraph.split_whitespace() {
            if line.len() > 1 && line.len() + 1 + word.len() > WIDTH {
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
}

/// Writes the keys of `table` (schema `node`, at `path`): its plain keys, then the unset ones,
/// then its sub-tables under their headers.
fn write_table(
    out: &mut String,
    root: &Json,
    node: &Json,
    path: &[&str],
    table: &Table,
    default: Option<&Table>,
) -> anyhow::Result<()> {
    let node = resolve(root, node);
    let name = |key: &str| [path, &[key]].concat().join(".");
    let doc = |key: &str| {
        description(node, key).with_context(|| format!("config key {} has no doc", name(key)))
    };
    for (key, value) in table.iter().filter(|(_, v)| !v.is_table()) {
        write_comment(out, doc(key)?);
        let single = is_single_precision(&node["properties"][key.as_str()]);
        let default = default.and_then(|d| d.get(key));
        let assignment = format!("{} = {}", toml_key(key), spelt(value, single));
        match default {
            Some(d) if d == value => out.push_str(&assignment),
            Some(d) => out.push_str(&format!("{assignment}   # default: {}", spelt(d, single))),
            None => out.push_str(&format!("{assignment}   # default: unset")),
        }
        out.push('\n');
    }
    let properties = node
        .get("properties")
        .and_then(Json::as_object)
        .with_context(|| format!("the schema of [{}] has no properties", path.join(".")))?;
    for key in properties.keys().filter(|k| !table.contains_key(*k)) {
        write_comment(out, doc(key)?);
        out.push_str(&format!("# {} = (unset)\n", toml_key(key)));
    }
    for (key, value) in table.iter() {
        let Some(sub) = value.as_table() else {
            continue;
        };
        let sub_path = [path, &[key.as_str()]].concat();
        out.push('\n');
        write_comment(out, doc(key)?);
        out.push_str(&format!("[{}]\n", sub_path.join(".")));
        let sub_node = &properties[key.as_str()];
        let sub_default = default.and_then(|d| d.get(key)).and_then(Value::as_table);
        write_table(out, root, sub_node, &sub_path, sub, sub_default)?;
    }
    Ok(())
}

/// Whether the numbers of property schema `property` (or of its items) are `f32`: they are
/// written with the digits that read back as that `f32`, not its `f64` widening.
fn is_single_precision(property: &Json) -> bool {
    let format = |s: &Json| s.get("format").and_then(Json::as_str) == Some("float");
    format(property) || property.get("items").is_some_and(format)
}

/// `value` as TOML, its floats as `f32` when `single`.
fn spelt(value: &Value, single: bool) -> String {
    match value {
        Value::Float(x) if single => {
            let text = (*x as f32).to_string();
            if text.contains(['.', 'e', 'i', 'n']) {
                text
            } else {
                format!("{text}.0")
            }
        }
        Value::Array(items) if single => {
            let items: Vec<String> = items.iter().map(|v| spelt(v, true)).collect();
            format!("[{}]", items.join(", "))
        }
        _ => value.to_string(),
    }
}

/// `key` as TOML spells it (bare when it can be).
fn toml_key(key: &str) -> String {
    let bare = !key.is_empty()
        && key
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if bare {
        key.to_owned()
    } else {
        Value::String(key.to_owned()).to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_annotated_config_reads_back_the_same_and_documents_every_key() {
        let dir = tempfile::tempdir().unwrap();
        let checkpoint = dir.path().join("policy.safetensors");
        std::fs::write(&checkpoint, matching_policy::checkpoint::EMBEDDED).unwrap();
        let mut config = Config {
            data_dir: "/var/lib/matchingd".into(),
            ..Config::default()
        };
        config.policy.checkpoint = Some(checkpoint);
        config.sim.scenario.cameras = 2;
        config.planner.workspace_min = [0.0, -0.5, 0.01];
        let text = annotated(&config).unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(
            Config::parse(&text).unwrap_or_else(|e| panic!("{e:#}\n{text}")),
            config
        );
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            if !line.is_empty() && !line.starts_with('#') {
                assert!(
                    i > 0 && lines[i - 1].starts_with('#'),
                    "no doc line above {line:?}:\n{text}"
                );
            }
        }
        assert!(
            text.contains("data-dir = \"/var/lib/matchingd\"   # default: \"out/matchingd\""),
            "{text}"
        );
        assert!(text.contains("cameras = 2   # default: 3"), "{text}");
        assert!(
            text.contains("workspace-min = [0.0, -0.5, 0.01]   # default: [-0.1, -0.7, 0.0]"),
            "{text}"
        );
        assert!(text.contains("max-speed-m-s = 0.25\n"), "{text}");
        assert!(text.contains("# descriptor = (unset)"), "{text}");
        assert!(text.contains("\n[sim.scenario]\n"), "{text}");
        assert!(
            text.contains("# DDIM steps per chunk (METHOD.md: 4).\ndenoising-steps = 4\n"),
            "{text}"
        );
    }

    #[test]
    fn long_doc_lines_are_wrapped() {
        let mut out = String::new();
        write_comment(&mut out, &"word ".repeat(60));
        assert!(out.lines().count() > 1);
        assert!(out.lines().all(|l| l.len() <= WIDTH && l.starts_with("# ")));
    }
}

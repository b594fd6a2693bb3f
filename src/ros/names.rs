//! ROS 2 command-line arguments and name resolution, as rcl parses and applies them:
//! `--ros-args` … (`--` or the end) with `-r`/`--remap from:=to` (node-specific `node:from:=to`;
//! `__ns:=/ns` and `__node:=name` rename the node), `-p`/`--param name:=value`,
//! `--params-file FILE` (rcl's YAML: `/**`, `node`, `/ns/node` or `/**/node` keys holding
//! `ros__parameters`), and `--log-level`/`--enclave`/`-e`, which are accepted and ignored.
//!
//! Names: an absolute name (`/x`) stays; a relative one (`x`) is resolved against the node's
//! namespace; `~/x` against the node's fully qualified name. Remaps then apply to the resolved
//! name (both sides of a rule are resolved the same way). Every topic of [`crate::protocol::topics`] is
//! used as a relative name, so in namespace `/fleet_a` the world publishes
//! `/fleet_a/ride/requests`, and two namespaced episodes share a domain without seeing each other.
//!
//! Parameters are the nodes' own options: `-p policy:=fixed:30` on `match_maker` is
//! `--policy fixed:30`; a boolean `true` sets a flag; a YAML list repeats the option.

use anyhow::{bail, ensure, Context, Result};
use std::ffi::OsString;
use std::path::Path;

/// One `-r` rule.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Remap {
    /// Only for this node (`node:from:=to`), else every node of the process.
    pub node: Option<String>,
    pub from: String,
    pub to: String,
}

/// Everything after `--ros-args`, parsed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RosCliArgs {
    pub remaps: Vec<Remap>,
    /// `-p name:=value`, in order (later wins, after every params file).
    pub params: Vec<(String, String)>,
    pub params_files: Vec<std::path::PathBuf>,
}

/// Splits a command line into the application's arguments and the ROS arguments of every
/// `--ros-args` … `--` section (rcl allows several).
pub fn split_ros_args(argv: impl IntoIterator<Item = OsString>) -> (Vec<OsString>, Vec<String>) {
    let (mut app, mut ros) = (Vec::new(), Vec::new());
    let mut in_ros = false;
    for a in argv {
        let s = a.to_string_lossy();
        if s == "--ros-args" {
            in_ros = true;
        } else if in_ros && s == "--" {
            in_ros = false;
        } else if in_ros {
            ros.push(s.into_owned());
        } else {
            app.push(a);
        }
    }
    (app, ros)
}

/// `a:=b` → (a, b).
fn assignment<'a>(flag: &str, s: &'a str) -> Result<(&'a str, &'a str)> {
    let (a, b) = s
        .split_once(":=")
        .with_context(|| format!("{flag} takes `name:=value`, got `{s}`"))?;
    ensure!(!a.is_empty(), "{flag} `{s}`: empty name");
    Ok((a, b))
}

/// Parses the ROS arguments ([`split_ros_args`]'s second half).
pub fn parse(args: &[String]) -> Result<RosCliArgs> {
    let mut out = RosCliArgs::default();
    let mut it = args.iter();
    while let Some(flag) = it.next() {
        let mut value = |what: &str| {
            it.next()
                .cloned()
                .with_context(|| format!("--ros-args {flag} needs {what}"))
        };
        match flag.as_str() {
            "-r" | "--remap" => {
                let rule = value("a rule `from:=to`")?;
                let (lhs, to) = assignment(flag, &rule)?;
                let (node, from) = match lhs.split_once(':') {
                    Some((n, f)) if !n.is_empty() => (Some(n.to_string()), f),
                    _ => (None, lhs),
                };
                ensure!(!to.is_empty(), "{flag} `{rule}`: empty replacement");
                out.remaps.push(Remap {
                    node,
                    from: from.to_string(),
                    to: to.to_string(),
                });
            }
            "-p" | "--param" => {
                let p = value("`name:=value`")?;
                let (k, v) = assignment(flag, &p)?;
                out.params.push((k.to_string(), v.to_string()));
            }
            "--params-file" => out.params_files.push(value("a YAML file")?.into()),
            "--log-level" | "-e" | "--enclave" => {
                value("a value")?;
            }
            "--disable-rosout-logs" | "--disable-stdout-logs" | "--disable-external-lib-logs" => {}
            other => bail!("unknown ROS argument `{other}` (supported: -r/--remap, -p/--param, --params-file, --log-level, -e/--enclave)"),
        }
    }
    Ok(out)
}

/// Checks one name token the way rcl does: letters, digits and `_`, not starting with a digit.
fn check_tokens(name: &str, what: &str) -> Result<()> {
    for tok in name.trim_start_matches('/').split('/') {
        ensure!(
            !tok.is_empty()
                && tok.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                && !tok.starts_with(|c: char| c.is_ascii_digit()),
            "{what} `{name}` is not a valid ROS name (tokens of letters, digits and _, not starting with a digit)"
        );
    }
    Ok(())
}

/// A namespace as rcl normalises it: absolute, no trailing slash (`/` for the root).
pub fn normalise_namespace(ns: &str) -> Result<String> {
    let trimmed = ns.trim_end_matches('/');
    if trimmed.is_empty() {
        return Ok("/".into());
    }
    let abs = if trimmed.starts_with('/') {
        trimmed.to_string()
    } else {
        format!("/{trimmed}")
    };
    check_tokens(&abs, "namespace")?;
    Ok(abs)
}

/// Resolves `name` for a node `node` in namespace `ns` (absolute, relative or `~`).
pub fn resolve(name: &str, ns: &str, node: &str) -> Result<String> {
    let ns = normalise_namespace(ns)?;
    let join = |a: &str, b: &str| {
        if a == "/" {
            format!("/{b}")
        } else {
            format!("{a}/{b}")
        }
    };
    let full = if let Some(rest) = name.strip_prefix("~/") {
        join(&join(&ns, node), rest)
    } else if name == "~" {
        join(&ns, node)
    } else if name.starts_with('/') {
        name.to_string()
    } else {
        join(&ns, name)
    };
    check_tokens(&full, "name")?;
    Ok(full)
}

impl RosCliArgs {
    fn applies(r: &Remap, node: &str) -> bool {
        r.node.as_deref().is_none_or(|n| n == node)
    }

    /// The node's name after `__node` remaps (the last matching rule wins, as in rcl).
    pub fn node_name(&self, default: &str) -> String {
        self.remaps
            .iter()
            .rev()
            .find(|r| r.from == "__node" && Self::applies(r, default))
            .map_or_else(|| default.to_string(), |r| r.to.clone())
    }

    /// The node's namespace after `__ns` remaps, else `given`.
    pub fn namespace(&self, node: &str, given: &str) -> Result<String> {
        let ns = self
            .remaps
            .iter()
            .rev()
            .find(|r| r.from == "__ns" && Self::applies(r, node))
            .map_or(given, |r| r.to.as_str());
        normalise_namespace(ns)
    }

    /// The name a topic or service `name` has for the node: resolved, then remapped (the first
    /// matching rule wins, as in rcl).
    pub fn topic_name(&self, name: &str, ns: &str, node: &str) -> Result<String> {
        let resolved = resolve(name, ns, node)?;
        for r in &self.remaps {
            if r.from.starts_with("__") || !Self::applies(r, node) {
                continue;
            }
            if resolve(&r.from, ns, node)? == resolved {
                return resolve(&r.to, ns, node);
            }
        }
        Ok(resolved)
    }

    /// The parameters for node `node` in namespace `ns`: every matching section of every params
    /// file (in order), then `-p`. Values as the command line would spell them.
    pub fn parameters(&self, ns: &str, node: &str) -> Result<Vec<(String, Vec<String>)>> {
        let mut out: Vec<(String, Vec<String>)> = Vec::new();
        let mut set = |k: String, v: Vec<String>| {
            out.retain(|(name, _)| *name != k);
            out.push((k, v));
        };
        for file in &self.params_files {
            for (k, v) in params_file(file, ns, node)? {
                set(k, v);
            }
        }
        for (k, v) in &self.params {
            set(k.clone(), vec![v.clone()]);
        }
        Ok(out)
    }
}

/// The parameters of one rcl params file that apply to `node` in `ns`.
fn params_file(path: &Path, ns: &str, node: &str) -> Result<Vec<(String, Vec<String>)>> {
    use yaml_rust2::{Yaml, YamlLoader};
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let docs = YamlLoader::load_from_str(&text)
        .with_context(|| format!("{} is not YAML", path.display()))?;
    let fq = resolve(node, ns, node)?;
    let matches = |key: &str| {
        key == "/**"
            || key == node
            || key == fq
            || key.strip_prefix("/**/").is_some_and(|n| n == node)
            || key.trim_start_matches('/') == fq.trim_start_matches('/')
    };
    fn scalar(y: &Yaml) -> Option<String> {
        Some(match y {
            Yaml::String(s) => s.clone(),
            Yaml::Integer(i) => i.to_string(),
            Yaml::Real(r) => r.clone(),
            Yaml::Boolean(b) => b.to_string(),
            _ => return None,
        })
    }
    let mut out = Vec::new();
    for doc in &docs {
        let Some(map) = doc.as_hash() else {
            bail!("{}: expected a mapping of node names", path.display());
        };
        for (key, section) in map {
            let key = key.as_str().unwrap_or_default();
            if !matches(key) {
                continue;
            }
            let params = &section["ros__parameters"];
            let Some(params) = params.as_hash() else {
                bail!("{}: `{key}` has no ros__parameters mapping", path.display());
            };
            for (k, v) in params {
                let k = k.as_str().with_context(|| {
                    format!("{}: a parameter name is not a string", path.display())
                })?;
                let values = match v {
                    Yaml::Array(items) => items.iter().map(scalar).collect::<Option<Vec<_>>>(),
                    other => scalar(other).map(|s| vec![s]),
                }
                .with_context(|| {
                    format!(
                        "{}: parameter `{k}` is not a scalar or a list of scalars",
                        path.display()
                    )
                })?;
                out.push((k.to_string(), values));
            }
        }
    }
    Ok(out)
}

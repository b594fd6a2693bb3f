// Compiled into build.rs (`#[path]`), not into the crate.
//! Generates the Rust message types from the ROS 2 interface files (`.msg`, `.srv`) so the two can
//! never drift: `msg/` (package `ridematch_msgs`) and the few standard ROS definitions the project
//! uses, vendored under `src/msgs/std/<package>/msg/`.
//!
//! Supported subset of the ROS 2 interface language (everything the project's files use; anything
//! else is a build error, never a silent mistranslation): primitive types, `string`, unbounded
//! `T[]` and fixed `T[N]` arrays, nested types (`pkg/Type`, or `Type` of the same package),
//! constants of primitive types (`uint8 IDLE=0`), `#` comments. Field default values are refused.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One interface file, parsed.
pub struct Interface {
    pub package: String,
    /// "msg" or "srv".
    pub kind: &'static str,
    pub name: String,
    /// File text (for a service: the part before / after `---` as two messages).
    pub text: String,
    pub fields: Vec<Field>,
    pub constants: Vec<Constant>,
    pub path: PathBuf,
}

pub struct Field {
    pub name: String,
    pub ty: FieldType,
}

pub struct Constant {
    pub name: String,
    pub rust_type: &'static str,
    pub value: String,
}

pub enum Base {
    Primitive(&'static str),
    String,
    /// (package, type name)
    Nested(String, String),
}

pub struct FieldType {
    pub base: Base,
    /// None: scalar; Some(None): unbounded sequence; Some(Some(n)): fixed array.
    pub array: Option<Option<usize>>,
}

fn primitive(name: &str) -> Option<&'static str> {
    Some(match name {
        "bool" => "bool",
        "byte" | "char" | "uint8" => "u8",
        "int8" => "i8",
        "int16" => "i16",
        "uint16" => "u16",
        "int32" => "i32",
        "uint32" => "u32",
        "int64" => "i64",
        "uint64" => "u64",
        "float32" => "f32",
        "float64" => "f64",
        _ => return None,
    })
}

fn parse_body(
    package: &str,
    text: &str,
    origin: &Path,
) -> Result<(Vec<Field>, Vec<Constant>), String> {
    let mut fields = Vec::new();
    let mut constants = Vec::new();
    for (lineno, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let at = || format!("{}:{}", origin.display(), lineno + 1);
        let (ty, rest) = line
            .split_once(char::is_whitespace)
            .ok_or_else(|| format!("{}: expected `type name`", at()))?;
        let rest = rest.trim();
        if let Some((name, value)) = rest.split_once('=') {
            let rust_type = primitive(ty)
                .ok_or_else(|| format!("{}: constants must have a primitive type", at()))?;
            constants.push(Constant {
                name: name.trim().to_string(),
                rust_type,
                value: value.trim().to_string(),
            });
            continue;
        }
        if rest.contains(char::is_whitespace) {
            return Err(format!("{}: field default values are not supported", at()));
        }
        let (base_name, array) = match ty.split_once('[') {
            Some((b, dims)) => {
                let dims = dims
                    .strip_suffix(']')
                    .ok_or_else(|| format!("{}: bad array type {ty}", at()))?;
                let array = if dims.is_empty() {
                    Some(None)
                } else if let Some(bound) = dims.strip_prefix("<=") {
                    bound
                        .parse::<usize>()
                        .map_err(|_| format!("{}: bad bound {dims}", at()))?;
                    Some(None)
                } else {
                    Some(Some(
                        dims.parse::<usize>()
                            .map_err(|_| format!("{}: bad array size {dims}", at()))?,
                    ))
                };
                (b, array)
            }
            None => (ty, None),
        };
        let base = if let Some(p) = primitive(base_name) {
            Base::Primitive(p)
        } else if base_name == "string" || base_name.starts_with("string<=") {
            Base::String
        } else if let Some((pkg, name)) = base_name.split_once('/') {
            Base::Nested(pkg.to_string(), name.trim_start_matches("msg/").to_string())
        } else if base_name
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_uppercase())
        {
            Base::Nested(package.to_string(), base_name.to_string())
        } else {
            return Err(format!("{}: unsupported type {base_name}", at()));
        };
        fields.push(Field {
            name: rest.to_string(),
            ty: FieldType { base, array },
        });
    }
    Ok((fields, constants))
}

/// Reads every `.msg` of `<dir>/msg` and `.srv` of `<dir>/srv` for `package`.
pub fn read_package(package: &str, dir: &Path) -> Result<Vec<Interface>, String> {
    let mut out = Vec::new();
    for kind in ["msg", "srv"] {
        let Ok(entries) = std::fs::read_dir(dir.join(kind)) else {
            continue;
        };
        let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        for path in paths {
            if path.extension().and_then(|e| e.to_str()) != Some(kind) {
                continue;
            }
            let name = path.file_stem().unwrap().to_string_lossy().to_string();
            let text =
                std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            if kind == "msg" {
                let (fields, constants) = parse_body(package, &text, &path)?;
                out.push(Interface {
                    package: package.into(),
                    kind: "msg",
                    name,
                    text,
                    fields,
                    constants,
                    path,
                });
            } else {
                let (req, resp) = split_service(&text)
                    .ok_or_else(|| format!("{}: a service needs one `---` line", path.display()))?;
                for (suffix, part) in [("_Request", req), ("_Response", resp)] {
                    let (fields, constants) = parse_body(package, &part, &path)?;
                    out.push(Interface {
                        package: package.into(),
                        kind: "srv",
                        name: format!("{name}{suffix}"),
                        text: part,
                        fields,
                        constants,
                        path: path.clone(),
                    });
                }
            }
        }
    }
    Ok(out)
}

fn split_service(text: &str) -> Option<(String, String)> {
    let mut parts = text.split("\n---\n");
    let (a, b) = (parts.next()?, parts.next()?);
    parts
        .next()
        .is_none()
        .then(|| (format!("{a}\n"), b.to_string()))
}

/// A field name as a Rust identifier (`r#match` for a keyword; serde still names it `match`).
fn field_ident(name: &str) -> String {
    const KEYWORDS: &[&str] = &[
        "as", "async", "await", "break", "const", "continue", "crate", "dyn", "else", "enum",
        "extern", "false", "fn", "for", "if", "impl", "in", "let", "loop", "match", "mod", "move",
        "mut", "pub", "ref", "return", "static", "struct", "trait", "true", "type", "unsafe",
        "use", "where", "while", "yield", "box", "final", "macro", "override", "priv", "try",
        "typeof", "unsized", "virtual", "become", "abstract", "do",
    ];
    if KEYWORDS.contains(&name) {
        format!("r#{name}")
    } else {
        name.to_string()
    }
}

fn rust_name(name: &str) -> String {
    name.replace('_', "")
}

fn rust_type(ty: &FieldType) -> String {
    let base = match &ty.base {
        Base::Primitive(p) => p.to_string(),
        Base::String => "String".into(),
        Base::Nested(pkg, name) => format!("crate::msgs::{pkg}::{}", rust_name(name)),
    };
    match ty.array {
        None => base,
        Some(None) => format!("Vec<{base}>"),
        Some(Some(n)) => format!("[{base}; {n}]"),
    }
}

/// The ros2msg schema text: the type's own definition, then every (transitive) dependency after a
/// line of 80 `=` and `MSG: pkg/Type`, as rosbag2 writes them.
fn full_definition(
    ty: &Interface,
    all: &BTreeMap<(String, String), &Interface>,
) -> Result<String, String> {
    let mut text = ty.text.clone();
    let mut seen = Vec::new();
    let mut stack: Vec<(String, String)> = deps(ty);
    while let Some(dep) = stack.pop() {
        if seen.contains(&dep) {
            continue;
        }
        let d = all
            .get(&dep)
            .ok_or_else(|| format!("{}: unknown type {}/{}", ty.path.display(), dep.0, dep.1))?;
        if !text.ends_with('\n') {
            text.push('\n');
        }
        write!(
            text,
            "{}\nMSG: {}/{}\n{}",
            "=".repeat(80),
            dep.0,
            dep.1,
            d.text
        )
        .unwrap();
        let mut more = deps(d);
        more.reverse();
        stack.extend(more);
        seen.push(dep);
    }
    Ok(text)
}

fn deps(ty: &Interface) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = Vec::new();
    for f in &ty.fields {
        if let Base::Nested(p, n) = &f.ty.base {
            if !v.contains(&(p.clone(), n.clone())) {
                v.push((p.clone(), n.clone()));
            }
        }
    }
    v.reverse(); // popped from a stack: first field's dependency first
    v
}

/// Rust source of all modules.
pub fn generate(interfaces: &[Interface]) -> Result<String, String> {
    let all: BTreeMap<(String, String), &Interface> = interfaces
        .iter()
        .map(|i| ((i.package.clone(), i.name.clone()), i))
        .collect();
    let mut by_pkg: BTreeMap<&str, Vec<&Interface>> = BTreeMap::new();
    for i in interfaces {
        by_pkg.entry(&i.package).or_default().push(i);
    }
    let mut out =
        String::from("// Generated by build.rs from the ROS 2 interface files. Do not edit.\n");
    for (pkg, types) in by_pkg {
        writeln!(out, "pub mod {pkg} {{").unwrap();
        for ty in types {
            let name = rust_name(&ty.name);
            let ros_name = match ty.kind {
                "msg" => format!("{pkg}/msg/{}", ty.name),
                _ => format!("{pkg}/srv/{}", ty.name),
            };
            writeln!(
                out,
                "    /// `{ros_name}`, generated from `{}`.",
                ty.path.file_name().unwrap().to_string_lossy()
            )
            .unwrap();
            for line in ty.text.lines().take_while(|l| l.starts_with('#')) {
                writeln!(out, "    ///{}", line.trim_start_matches('#')).unwrap();
            }
            writeln!(out, "    #[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]").unwrap();
            writeln!(out, "    pub struct {name} {{").unwrap();
            for f in &ty.fields {
                writeln!(
                    out,
                    "        pub {}: {},",
                    field_ident(&f.name),
                    rust_type(&f.ty)
                )
                .unwrap();
            }
            writeln!(out, "    }}").unwrap();
            writeln!(out, "    impl {name} {{").unwrap();
            for c in &ty.constants {
                writeln!(
                    out,
                    "        pub const {}: {} = {};",
                    c.name, c.rust_type, c.value
                )
                .unwrap();
            }
            writeln!(out, "    }}").unwrap();
            let def = full_definition(ty, &all)?;
            writeln!(out, "    impl crate::msgs::RosMessage for {name} {{").unwrap();
            writeln!(out, "        const PACKAGE: &'static str = {pkg:?};").unwrap();
            writeln!(out, "        const KIND: &'static str = {:?};", ty.kind).unwrap();
            writeln!(out, "        const NAME: &'static str = {:?};", ty.name).unwrap();
            writeln!(out, "        const DEFINITION: &'static str = {def:?};").unwrap();
            let fields: Vec<String> = ty.fields.iter().map(|f| format!("{:?}", f.name)).collect();
            writeln!(
                out,
                "        const FIELDS: &'static [&'static str] = &[{}];",
                fields.join(", ")
            )
            .unwrap();
            writeln!(out, "    }}").unwrap();
            writeln!(
                out,
                "    #[cfg(feature = \"ros\")]\n    impl ros2_client::Message for {name} {{}}"
            )
            .unwrap();
        }
        writeln!(out, "}}").unwrap();
    }
    Ok(out)
}

// Compiled into build.rs (`#[path]`), not into the crate.
//! Generates the Rust message types from the ROS 2 interface files (`.msg`, `.srv`) so the two can
//! never drift: `msg/` (package `ridematch_msgs`) and the few standard ROS definitions the project
//! uses, vendored under `src/protocol/msgs/std/<package>/msg/`.
//!
//! Supported subset of the ROS 2 interface language (everything the project's files use; anything
//! else is a build error, never a silent mistranslation): primitive types, `string` and bounded
//! `string<=N`, unbounded `T[]`, bounded `T[<=N]` and fixed `T[N]` arrays, nested types
//! (`pkg/Type`, or `Type` of the same package), constants of primitive types (`uint8 IDLE=0`), `#`
//! comments. Field default values are refused. Bounded fields become `String`/`Vec` (CDR carries
//! them like unbounded ones) plus a generated `RosMessage::check_bounds`.
//!
//! Each type also gets its RIHS01 type hash, as rosidl computes it for Jazzy and later (REP 2011):
//! SHA-256 of the JSON of its type description (fields as type ids, capacities and nested type
//! names; the referenced types sorted by name), the hash discovery and rosbag2 metadata carry.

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
    /// (ROS type name, Rust type)
    Primitive(&'static str, &'static str),
    /// `string`, or `string<=N` with its bound.
    String(Option<usize>),
    /// (package, type name)
    Nested(String, String),
}

pub struct FieldType {
    pub base: Base,
    pub array: Option<Array>,
}

/// How a field repeats.
#[derive(Clone, Copy)]
pub enum Array {
    /// `T[]`
    Unbounded,
    /// `T[<=N]`
    Bounded(usize),
    /// `T[N]`
    Fixed(usize),
}

/// (ROS name, Rust type, rosidl type id) of each primitive type.
const PRIMITIVES: &[(&str, &str, u8)] = &[
    ("int8", "i8", 2),
    ("uint8", "u8", 3),
    ("int16", "i16", 4),
    ("uint16", "u16", 5),
    ("int32", "i32", 6),
    ("uint32", "u32", 7),
    ("int64", "i64", 8),
    ("uint64", "u64", 9),
    ("float32", "f32", 10),
    ("float64", "f64", 11),
    ("char", "u8", 13),
    ("bool", "bool", 15),
    ("byte", "u8", 16),
];
/// rosidl type ids (`type_description_interfaces/msg/FieldType`) of `string`, `string<=N`, a
/// nested type, and the offsets of fixed arrays, bounded and unbounded sequences.
const TYPE_ID_STRING: u8 = 17;
const TYPE_ID_BOUNDED_STRING: u8 = 21;
const TYPE_ID_NESTED: u8 = 1;
const TYPE_ID_ARRAY_OFFSET: u8 = 48;
const TYPE_ID_BOUNDED_SEQUENCE_OFFSET: u8 = 96;
const TYPE_ID_SEQUENCE_OFFSET: u8 = 144;

fn primitive(name: &str) -> Option<(&'static str, &'static str)> {
    PRIMITIVES
        .iter()
        .find(|(ros, _, _)| *ros == name)
        .map(|&(ros, rust, _)| (ros, rust))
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
            let (_, rust_type) = primitive(ty)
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
                let size = |d: &str| {
                    d.parse::<usize>()
                        .map_err(|_| format!("{}: bad array size {dims}", at()))
                };
                let array = if dims.is_empty() {
                    Array::Unbounded
                } else if let Some(n) = dims.strip_prefix("<=") {
                    Array::Bounded(size(n)?)
                } else {
                    Array::Fixed(size(dims)?)
                };
                let array = Some(array);
                (b, array)
            }
            None => (ty, None),
        };
        let base = if let Some((ros, rust)) = primitive(base_name) {
            Base::Primitive(ros, rust)
        } else if base_name == "string" {
            Base::String(None)
        } else if let Some(n) = base_name.strip_prefix("string<=") {
            Base::String(Some(
                n.parse::<usize>()
                    .map_err(|_| format!("{}: bad string bound {n}", at()))?,
            ))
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

/// Request and response of a `.srv`: the text before and after its one `---` line (either may
/// be empty, e.g. a request without fields).
fn split_service(text: &str) -> Option<(String, String)> {
    let mut req = String::new();
    let mut resp = String::new();
    let mut separators = 0;
    for line in text.lines() {
        if line.trim_end() == "---" {
            separators += 1;
        } else if separators == 0 {
            req += line;
            req.push('\n');
        } else {
            resp += line;
            resp.push('\n');
        }
    }
    (separators == 1).then_some((req, resp))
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
        Base::Primitive(_, rust) => rust.to_string(),
        Base::String(_) => "String".into(),
        Base::Nested(pkg, name) => format!("crate::protocol::msgs::{pkg}::{}", rust_name(name)),
    };
    match ty.array {
        None => base,
        Some(Array::Unbounded | Array::Bounded(_)) => format!("Vec<{base}>"),
        Some(Array::Fixed(n)) => format!("[{base}; {n}]"),
    }
}

/// The body of a type's `check_bounds`: every `string<=N` and `T[<=N]` of its fields, and of the
/// nested types it holds, within its bound (empty when the type has none to check).
fn bound_checks(ty: &Interface) -> String {
    let mut out = String::new();
    for f in &ty.fields {
        let id = field_ident(&f.name);
        let name = &f.name;
        if let Some(Array::Bounded(n)) = f.ty.array {
            writeln!(
                out,
                "            if self.{id}.len() > {n} {{ return Err(format!(\"{name} has {{}} elements (at most {n})\", self.{id}.len())); }}"
            )
            .unwrap();
        }
        let element = match &f.ty.base {
            Base::String(Some(n)) => format!(
                "if x.len() > {n} {{ return Err(format!(\"{name} is {{}} bytes long (at most {n})\", x.len())); }}"
            ),
            Base::Nested(..) => format!(
                "x.check_bounds().map_err(|e| format!(\"{name}: {{e}}\"))?;"
            ),
            _ => continue,
        };
        if matches!(&f.ty.base, Base::Nested(p, _) if p == "builtin_interfaces") {
            continue;
        }
        match f.ty.array {
            None => writeln!(out, "            {{ let x = &self.{id}; {element} }}").unwrap(),
            Some(_) => {
                writeln!(out, "            for x in self.{id}.iter() {{ {element} }}").unwrap()
            }
        }
    }
    out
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

/// `pkg/msg/Name` (or `pkg/srv/Name_Request`) of a type.
fn ros_name(ty: &Interface) -> String {
    format!("{}/{}/{}", ty.package, ty.kind, ty.name)
}

/// The type description of one type as rosidl's JSON (`json.dumps` with default separators).
fn description_json(
    ty: &Interface,
    all: &BTreeMap<(String, String), &Interface>,
) -> Result<String, String> {
    let mut fields = Vec::new();
    for f in &ty.fields {
        let (base_id, nested) = match &f.ty.base {
            Base::Primitive(ros, _) => {
                let id = PRIMITIVES
                    .iter()
                    .find(|p| p.0 == *ros)
                    .map(|p| p.2)
                    .expect("known primitive");
                (id, String::new())
            }
            Base::String(None) => (TYPE_ID_STRING, String::new()),
            Base::String(Some(_)) => (TYPE_ID_BOUNDED_STRING, String::new()),
            Base::Nested(p, n) => {
                let d = all
                    .get(&(p.clone(), n.clone()))
                    .ok_or_else(|| format!("{}: unknown type {p}/{n}", ty.path.display()))?;
                (TYPE_ID_NESTED, ros_name(d))
            }
        };
        let (type_id, capacity) = match f.ty.array {
            None => (base_id, 0),
            Some(Array::Fixed(n)) => (base_id + TYPE_ID_ARRAY_OFFSET, n),
            Some(Array::Bounded(n)) => (base_id + TYPE_ID_BOUNDED_SEQUENCE_OFFSET, n),
            Some(Array::Unbounded) => (base_id + TYPE_ID_SEQUENCE_OFFSET, 0),
        };
        let string_capacity = match f.ty.base {
            Base::String(Some(n)) => n,
            _ => 0,
        };
        fields.push(format!(
            "{{\"name\": \"{}\", \"type\": {{\"type_id\": {type_id}, \"capacity\": {capacity}, \"string_capacity\": {string_capacity}, \"nested_type_name\": \"{nested}\"}}}}",
            f.name
        ));
    }
    if fields.is_empty() {
        // rosidl gives an empty message one placeholder member.
        fields.push(format!(
            "{{\"name\": \"structure_needs_at_least_one_member\", \"type\": {{\"type_id\": {}, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": \"\"}}}}",
            PRIMITIVES.iter().find(|p| p.0 == "uint8").expect("uint8").2
        ));
    }
    Ok(format!(
        "{{\"type_name\": \"{}\", \"fields\": [{}]}}",
        ros_name(ty),
        fields.join(", ")
    ))
}

/// RIHS01 hash of a type: its description and every type it references (transitively), sorted.
fn type_hash(
    ty: &Interface,
    all: &BTreeMap<(String, String), &Interface>,
) -> Result<String, String> {
    use sha2::{Digest, Sha256};
    let mut referenced: BTreeMap<String, String> = BTreeMap::new();
    let mut stack = deps(ty);
    while let Some(dep) = stack.pop() {
        let d = all
            .get(&dep)
            .ok_or_else(|| format!("{}: unknown type {}/{}", ty.path.display(), dep.0, dep.1))?;
        if referenced.contains_key(&ros_name(d)) {
            continue;
        }
        referenced.insert(ros_name(d), description_json(d, all)?);
        stack.extend(deps(d));
    }
    let json = format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
        description_json(ty, all)?,
        referenced.into_values().collect::<Vec<_>>().join(", ")
    );
    let digest = Sha256::digest(json.as_bytes());
    Ok(format!(
        "RIHS01_{}",
        digest
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    ))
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
            writeln!(
                out,
                "    impl crate::protocol::msgs::RosMessage for {name} {{"
            )
            .unwrap();
            writeln!(out, "        const PACKAGE: &'static str = {pkg:?};").unwrap();
            writeln!(out, "        const KIND: &'static str = {:?};", ty.kind).unwrap();
            writeln!(out, "        const NAME: &'static str = {:?};", ty.name).unwrap();
            writeln!(out, "        const DEFINITION: &'static str = {def:?};").unwrap();
            writeln!(
                out,
                "        const TYPE_HASH: &'static str = {:?};",
                type_hash(ty, &all)?
            )
            .unwrap();
            let fields: Vec<String> = ty.fields.iter().map(|f| format!("{:?}", f.name)).collect();
            writeln!(
                out,
                "        const FIELDS: &'static [&'static str] = &[{}];",
                fields.join(", ")
            )
            .unwrap();
            // The simulated time a message belongs to: its `stamp` (or a Clock's `clock`).
            let stamp_field = ty.fields.iter().find(|f| {
                (f.name == "stamp" || (ty.package == "rosgraph_msgs" && f.name == "clock"))
                    && f.ty.array.is_none()
                    && matches!(&f.ty.base, Base::Nested(p, n) if p == "builtin_interfaces" && n == "Time")
            });
            if let Some(f) = stamp_field {
                writeln!(
                    out,
                    "        fn sim_stamp(&self) -> Option<&crate::protocol::msgs::builtin_interfaces::Time> {{ Some(&self.{}) }}",
                    field_ident(&f.name)
                )
                .unwrap();
            }
            let checks = bound_checks(ty);
            if !checks.is_empty() {
                writeln!(
                    out,
                    "        fn check_bounds(&self) -> Result<(), String> {{\n{checks}            Ok(())\n        }}"
                )
                .unwrap();
            }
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

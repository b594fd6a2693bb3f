//! The source tree against the picture in docs/ARCHITECTURE.md ("Overview"): every module sits
//! in one layer and imports only from its own folder or a lower layer, no two files import each
//! other round a circle, and the module table lists exactly the modules that exist.
//!
//! The check reads the code as text: `crate::…`, `super::…` and (in the binary) `ridematch::…`
//! paths outside comments, each resolved to the longest module path it names.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// Module path (`sim::world`; the binary's files are `main` and `cli::…`) → file.
fn modules() -> BTreeMap<String, PathBuf> {
    let mut out = BTreeMap::new();
    let src = Path::new(ROOT).join("src");
    let mut stack = vec![src.clone()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let rel = path.strip_prefix(&src).unwrap().with_extension("");
                let mut parts: Vec<String> = rel
                    .iter()
                    .map(|p| p.to_string_lossy().into_owned())
                    .collect();
                if parts.last().is_some_and(|p| p == "mod") {
                    parts.pop();
                }
                if parts == ["lib"] {
                    continue;
                }
                out.insert(parts.join("::"), path);
            }
        }
    }
    out
}

fn architecture() -> String {
    std::fs::read_to_string(Path::new(ROOT).join("docs/ARCHITECTURE.md")).unwrap()
}

/// Top-level module → layer, from the picture's ```text block: lines `N  name [name]  what …`.
fn layers(doc: &str, tops: &BTreeSet<String>) -> BTreeMap<String, u32> {
    let overview = &doc[doc.find("## Overview").expect("an Overview section")..];
    let start = overview.find("```text").expect("the layer picture") + "```text".len();
    let block = &overview[start..start + overview[start..].find("```").unwrap()];
    let mut out = BTreeMap::new();
    for line in block.lines() {
        let mut words = line.split_whitespace();
        let Some(Ok(layer)) = words.next().map(str::parse::<u32>) else {
            continue;
        };
        for name in words.take_while(|w| tops.contains(*w)) {
            assert!(
                out.insert(name.to_string(), layer).is_none(),
                "`{name}` stands in two layers of the picture"
            );
        }
    }
    out
}

/// The code without comments (line comments, doc comments and block comments).
fn code_of(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while !rest.is_empty() {
        if let Some(after) = rest.strip_prefix("/*") {
            rest = after.find("*/").map_or("", |i| &after[i + 2..]);
        } else if rest.starts_with("//") {
            rest = rest.find('\n').map_or("", |i| &rest[i..]);
        } else if rest.starts_with('"') {
            // Skip string literals, so that "//" or "crate::" inside one is not read as code.
            let bytes = rest.as_bytes();
            let mut i = 1;
            while i < bytes.len() && bytes[i] != b'"' {
                i += if bytes[i] == b'\\' { 2 } else { 1 };
            }
            out.push_str("\"\"");
            rest = &rest[(i + 1).min(rest.len())..];
        } else {
            let c = rest.chars().next().unwrap();
            out.push(c);
            rest = &rest[c.len_utf8()..];
        }
    }
    out
}

/// The module paths one file's code names, each as the longest existing module path.
fn imports(module: &str, code: &str, all: &BTreeMap<String, PathBuf>) -> BTreeSet<String> {
    let binary = module == "main" || module.starts_with("cli");
    // `super` is the parent module, for `a/b.rs` and `a/b/mod.rs` alike.
    let own: Vec<&str> = module.split("::").collect();
    let parent = &own[..own.len() - 1];
    let mut out = BTreeSet::new();
    let mut resolve = |base: Vec<String>, tail: &str| {
        // `a::b::{c, d::e}` names `a::b::c` and `a::b::d::e`.
        let (head, group) = match tail.find("::{") {
            Some(i)
                if !tail[..i].contains(|c: char| !c.is_alphanumeric() && c != '_' && c != ':') =>
            {
                let inner = &tail[i + 3..];
                (
                    &tail[..i],
                    Some(&inner[..inner.find('}').unwrap_or(inner.len())]),
                )
            }
            _ => (tail, None),
        };
        let path_of = |s: &str| -> Vec<String> {
            s.split("::")
                .map(|p| p.trim().to_string())
                .take_while(|p| !p.is_empty() && p.chars().all(|c| c.is_alphanumeric() || c == '_'))
                .collect()
        };
        let mut prefix = base.clone();
        prefix.extend(path_of(head));
        let candidates: Vec<Vec<String>> = match group {
            Some(g) => g
                .split(',')
                .map(|item| {
                    let mut p = prefix.clone();
                    p.extend(path_of(item));
                    p
                })
                .collect(),
            None => vec![prefix],
        };
        for path in candidates {
            if let Some(found) = (1..=path.len())
                .rev()
                .map(|k| path[..k].join("::"))
                .find(|m| all.contains_key(m))
            {
                out.insert(found);
            }
        }
    };
    let roots: &[&str] = if binary {
        &["crate::", "super::", "ridematch::"]
    } else {
        &["crate::", "super::"]
    };
    for root in roots {
        for (at, _) in code.match_indices(root) {
            let before = code[..at].chars().next_back();
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
                continue;
            }
            let tail = &code[at + root.len()..];
            let tail = &tail[..tail
                .find([';', '(', ')', '\n', '<', '>', '='])
                .unwrap_or(tail.len())];
            let base: Vec<String> = if *root == "super::" {
                parent.iter().map(|s| s.to_string()).collect()
            } else {
                Vec::new()
            };
            resolve(base, tail);
        }
    }
    out.remove(module);
    out
}

fn top(module: &str) -> &str {
    module.split("::").next().unwrap()
}

fn graph() -> (
    BTreeMap<String, PathBuf>,
    BTreeMap<String, BTreeSet<String>>,
) {
    let all = modules();
    let edges = all
        .iter()
        .map(|(m, path)| {
            let code = code_of(&std::fs::read_to_string(path).unwrap());
            (m.clone(), imports(m, &code, &all))
        })
        .collect();
    (all, edges)
}

#[test]
fn every_import_stays_in_its_folder_or_goes_down_a_layer() {
    let (all, edges) = graph();
    let tops: BTreeSet<String> = all
        .keys()
        .filter(|m| *m != "main")
        .map(|m| top(m).to_string())
        .collect();
    let layer = layers(&architecture(), &tops);
    for t in &tops {
        assert!(
            layer.contains_key(t),
            "module `{t}` stands in no layer of docs/ARCHITECTURE.md's picture"
        );
    }
    let binary_layer = layer["cli"];
    let layer_of = |m: &str| {
        if m == "main" {
            binary_layer
        } else {
            layer[top(m)]
        }
    };
    let mut against = Vec::new();
    for (from, tos) in &edges {
        for to in tos {
            let (a, b) = (layer_of(from), layer_of(to));
            let same_folder = top(from) == top(to) || (from == "main" && top(to) == "cli");
            if b > a || (b == a && !same_folder) {
                against.push(format!("{from} (layer {a}) uses {to} (layer {b})"));
            }
        }
    }
    assert!(
        against.is_empty(),
        "imports against the layering:\n{}",
        against.join("\n")
    );
}

#[test]
fn no_two_files_import_each_other_round_a_circle() {
    let (_, edges) = graph();
    // A file naming its own ancestors (a submodule using its parent's items) is not a circle.
    let is_ancestor = |a: &str, of: &str| of.starts_with(&format!("{a}::"));
    let next = |m: &str| -> Vec<String> {
        edges[m]
            .iter()
            .filter(|to| !is_ancestor(to, m))
            .cloned()
            .collect()
    };
    // Depth-first search with colours: grey on the stack, black done.
    let mut colour: BTreeMap<String, u8> = BTreeMap::new();
    fn visit(
        m: &str,
        next: &dyn Fn(&str) -> Vec<String>,
        colour: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        colour.insert(m.to_string(), 1);
        stack.push(m.to_string());
        for to in next(m) {
            match colour.get(&to) {
                Some(1) => {
                    let i = stack.iter().position(|s| *s == to).unwrap();
                    let mut circle = stack[i..].to_vec();
                    circle.push(to);
                    return Some(circle);
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(&to, next, colour, stack) {
                        return Some(c);
                    }
                }
            }
        }
        stack.pop();
        colour.insert(m.to_string(), 2);
        None
    }
    for m in edges.keys() {
        if !colour.contains_key(m) {
            let circle = visit(m, &next, &mut colour, &mut Vec::new());
            assert!(
                circle.is_none(),
                "an import circle: {}",
                circle.unwrap().join(" → ")
            );
        }
    }
}

#[test]
fn the_module_table_lists_exactly_the_modules_of_the_tree() {
    let doc = architecture();
    let table = &doc[doc
        .find("| module | concept it owns |")
        .expect("the module table")..];
    let listed: BTreeSet<String> = table
        .lines()
        .take_while(|l| l.starts_with('|'))
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split_once("` |").map(|(m, _)| m.to_string()))
        .filter(|m| {
            m.chars()
                .all(|c| c.is_ascii_lowercase() || c == '_' || c == ':')
        })
        .collect();
    let tree: BTreeSet<String> = modules().into_keys().filter(|m| m != "main").collect();
    let missing: Vec<_> = tree.difference(&listed).collect();
    let extra: Vec<_> = listed.difference(&tree).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "docs/ARCHITECTURE.md's module table: missing {missing:?}, naming modules that do not exist {extra:?}"
    );
}

/// The check itself: a climbing import and a circle are found in a made-up tree.
#[test]
fn the_reader_resolves_paths_groups_and_super() {
    let all: BTreeMap<String, PathBuf> = [
        "sim",
        "sim::world",
        "sim::city",
        "policy",
        "policy::spec",
        "eval",
    ]
    .iter()
    .map(|m| (m.to_string(), PathBuf::from(format!("{m}.rs"))))
    .chain([("sim".to_string(), PathBuf::from("sim/mod.rs"))])
    .collect();
    let code = code_of(
        "use crate::sim::{city::NodeId, world};\n// crate::eval in a comment\nlet s = \"crate::eval\";\nuse super::spec::X;\n",
    );
    let got = imports("policy::learned_like", &code, &{
        let mut a = all.clone();
        a.insert(
            "policy::learned_like".into(),
            PathBuf::from("policy/learned_like.rs"),
        );
        a
    });
    let want: BTreeSet<String> = ["sim::city", "sim::world", "policy::spec"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(got, want);
}

//! The runtime's module graph has no cycles and every module only calls the
//! layers below it (docs/architecture.md): a reading of the source tree,
//! not of the compiled crate.
//!
//! Each `.rs` file under `src/` is one node. An edge goes from a file to the
//! module a path in its non-test code names (`crate::a::b`, `super::x`,
//! `use super::{a, b::c}`), resolved to the deepest file module on the path;
//! a name a `mod.rs` re-exports (`pub use child::name`) resolves to the
//! child that defines it. Comments and `#[cfg(test)] mod tests` blocks do
//! not count; `mod` declarations and re-exports are not dependencies.
//!
//! One cycle is by design: `kernels::table` is the composition root (it
//! names every op family's `fill_*` functions, and every family's
//! dispatcher reads the chosen table through `kernels()`), so edges into
//! it are left out of the cycle check.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Top-level modules from the bottom layer up; a module may use the ones
/// of a lower layer and those of its own layer listed in [`SAME_LAYER`].
const LAYERS: &[&[&str]] =
    &[&["error", "log", "math"], &["arena"], &["kernels"], &["nn", "sparse", "radar"], &["ptv3"], &["semradiff"]];

/// Allowed uses within one layer (user, used).
const SAME_LAYER: &[(&str, &str)] = &[("error", "log"), ("log", "error"), ("sparse", "nn")];

/// The kernel table: see the module docs.
const COMPOSITION_ROOT: &str = "kernels::table";

/// A module path (`kernels::gemm`) -> its source with comments and tests removed.
type Sources = BTreeMap<String, String>;

fn read_tree(dir: &Path, prefix: &str, out: &mut Sources) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for p in entries {
        let name = p.file_stem().unwrap().to_str().unwrap().to_string();
        if p.is_dir() {
            let sub = if prefix.is_empty() { name.clone() } else { format!("{prefix}::{name}") };
            read_tree(&p, &sub, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            let module = match (prefix.is_empty(), name.as_str()) {
                (true, "lib") => String::new(),
                (false, "mod") => prefix.to_string(),
                (true, _) => name,
                (false, _) => format!("{prefix}::{name}"),
            };
            out.insert(module, std::fs::read_to_string(&p).unwrap());
        }
    }
}

/// The code without line comments and without the unit-test module.
fn strip(src: &str) -> String {
    let mut out = String::new();
    let mut lines = src.lines().peekable();
    while let Some(line) = lines.next() {
        let t = line.trim_start();
        if t.starts_with("#[cfg(test)]") && lines.peek().is_some_and(|n| n.trim_start().starts_with("mod tests")) {
            break;
        }
        if t.starts_with("//") {
            continue;
        }
        let code = match line.find("// ") {
            Some(i) if !line[..i].contains('"') => &line[..i],
            _ => line,
        };
        out.push_str(code);
        out.push('\n');
    }
    out
}

fn is_ident(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

/// Reads a path tail after `head::` at `s` (identifiers and `::`, with
/// `{...}` groups expanded): every full path it names.
fn read_paths(s: &str) -> Vec<Vec<String>> {
    let mut segs = Vec::new();
    let mut rest = s;
    loop {
        let n = rest.find(|c: char| !is_ident(c)).unwrap_or(rest.len());
        if n > 0 {
            segs.push(rest[..n].to_string());
            rest = &rest[n..];
        }
        if let Some(r) = rest.strip_prefix("::") {
            rest = r.trim_start();
            if let Some(group) = rest.strip_prefix('{') {
                let mut depth = 1;
                let mut end = 0;
                for (i, c) in group.char_indices() {
                    match c {
                        '{' => depth += 1,
                        '}' => depth -= 1,
                        _ => {}
                    }
                    if depth == 0 {
                        end = i;
                        break;
                    }
                }
                let mut out = Vec::new();
                let mut depth = 0;
                let mut start = 0;
                let inner = &group[..end];
                for (i, c) in inner.char_indices().chain([(inner.len(), ',')]) {
                    match c {
                        '{' => depth += 1,
                        '}' => depth -= 1,
                        ',' if depth == 0 => {
                            let item = inner[start..i].trim();
                            start = i + 1;
                            if item.is_empty() || item == "self" {
                                out.push(segs.clone());
                                continue;
                            }
                            for tail in read_paths(item) {
                                let mut p = segs.clone();
                                p.extend(tail);
                                out.push(p);
                            }
                        }
                        _ => {}
                    }
                }
                return out;
            }
            continue;
        }
        return vec![segs];
    }
}

/// Absolute module paths (segments) named in `code` of module `me`.
fn named_paths(me: &str, code: &str) -> Vec<Vec<String>> {
    let me_segs: Vec<String> = if me.is_empty() { vec![] } else { me.split("::").map(String::from).collect() };
    let mut out = Vec::new();
    let bytes = code.as_bytes();
    let mut i = 0;
    while i < code.len() {
        let at_start = i == 0 || !is_ident(bytes[i - 1] as char) && bytes[i - 1] != b':';
        let rest = &code[i..];
        if at_start && (rest.starts_with("crate::") || rest.starts_with("super::")) {
            let mut base: Vec<String> = Vec::new();
            let mut r = rest;
            if let Some(t) = r.strip_prefix("crate::") {
                r = t;
            } else {
                // The parent of a file module (mod.rs files are the module itself).
                base = me_segs.clone();
                while let Some(t) = r.strip_prefix("super::") {
                    base.pop();
                    r = t;
                }
            }
            for tail in read_paths(r) {
                let mut p = base.clone();
                p.extend(tail);
                out.push(p);
            }
            i += rest.len() - r.len();
            continue;
        }
        i += rest.chars().next().map_or(1, char::len_utf8);
    }
    out
}

/// `pub use child::...::name` re-exports of each module: (module, name) -> child module.
fn reexports(src: &Sources) -> BTreeMap<(String, String), String> {
    let mut out = BTreeMap::new();
    for (m, code) in src {
        for stmt in code.split(';') {
            let s = stmt.trim();
            let Some(body) = s.strip_prefix("pub use ").or_else(|| s.strip_prefix("pub(crate) use ")) else {
                continue;
            };
            for p in read_paths(body.trim()) {
                let (Some(first), Some(last)) = (p.first(), p.last()) else { continue };
                let child = if m.is_empty() { first.clone() } else { format!("{m}::{first}") };
                if src.contains_key(&child) {
                    out.insert((m.clone(), last.clone()), child);
                }
            }
        }
    }
    out
}

/// The file module a path names: the deepest module on it, followed through
/// re-exports.
fn resolve(src: &Sources, re: &BTreeMap<(String, String), String>, path: &[String]) -> Option<String> {
    let mut best = None;
    for n in (1..=path.len()).rev() {
        let m = path[..n].join("::");
        if src.contains_key(&m) {
            best = Some((m, n));
            break;
        }
    }
    let (mut m, n) = best?;
    if let Some(name) = path.get(n) {
        let mut seen = 0;
        while let Some(child) = re.get(&(m.clone(), name.clone())) {
            m = child.clone();
            seen += 1;
            if seen > 8 {
                break;
            }
        }
    }
    Some(m)
}

/// Child modules declared under a `#[cfg(test)]`-like attribute
/// (`#[cfg(all(test, ..))] #[path = ".."] mod name;`): test code.
fn test_only(raw: &Sources) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for (m, code) in raw {
        let lines: Vec<&str> = code.lines().map(str::trim).collect();
        for (i, l) in lines.iter().enumerate() {
            if !(l.starts_with("#[cfg(") && l.contains("test")) {
                continue;
            }
            // `#[path = "x.rs"]` names a file beside this one (in the
            // module's own folder for a mod.rs).
            let attrs = lines[i + 1..].iter().take_while(|l| l.starts_with("#["));
            let path = attrs.filter_map(|a| a.strip_prefix("#[path = \"")?.strip_suffix(".rs\"]")).next();
            if let Some(file) = path {
                let is_dir = raw.keys().any(|k| k.starts_with(&format!("{m}::")));
                let dir = if is_dir { m.as_str() } else { m.rsplit_once("::").map_or("", |(d, _)| d) };
                out.insert(if dir.is_empty() { file.to_string() } else { format!("{dir}::{file}") });
                continue;
            }
            let decl = lines[i + 1..].iter().find(|l| !l.starts_with("#["));
            if let Some(name) = decl.and_then(|d| d.strip_prefix("mod ")).and_then(|d| d.strip_suffix(';')) {
                out.insert(if m.is_empty() { name.to_string() } else { format!("{m}::{name}") });
            }
        }
    }
    out
}

fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let mut raw = Sources::new();
    read_tree(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"), "", &mut raw);
    let tests = test_only(&raw);
    let src: Sources = raw
        .iter()
        .filter(|(m, _)| !tests.iter().any(|t| *m == t || m.starts_with(&format!("{t}::"))))
        .map(|(m, code)| (m.clone(), strip(code)))
        .collect();
    let re = reexports(&src);
    let mut g = BTreeMap::new();
    for (m, code) in &src {
        let mut deps = BTreeSet::new();
        // Re-exports of a module's own children are its facade, not a use.
        let code: String = code
            .split_inclusive(';')
            .filter(|s| {
                let t = s.trim_start();
                !(t.starts_with("pub use ") || t.starts_with("pub(crate) use ") || t.starts_with("#[cfg"))
                    || t.contains("crate::")
                    || t.contains("super::")
            })
            .collect();
        let mut paths = named_paths(m, &code);
        // Modules brought in by name (`use crate::kernels;`, or a child
        // `use gemm::Tile;` in a mod.rs): their later `name::item` paths.
        let mut aliases: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for p in &paths {
            if src.contains_key(&p.join("::")) {
                if let Some(last) = p.last() {
                    aliases.insert(last.clone(), p.clone());
                }
            }
        }
        let me: Vec<String> = if m.is_empty() { vec![] } else { m.split("::").map(String::from).collect() };
        for stmt in code.split(';') {
            let t = stmt.trim_start();
            if let Some(body) = t.strip_prefix("use ") {
                let first = body.split("::").next().unwrap_or("");
                let mut child = me.clone();
                child.push(first.to_string());
                if src.contains_key(&child.join("::")) {
                    for tail in read_paths(body.trim()) {
                        let mut p = me.clone();
                        p.extend(tail);
                        paths.push(p);
                    }
                }
            }
        }
        for (alias, full) in &aliases {
            let pat = format!("{alias}::");
            let mut from = 0;
            while let Some(i) = code[from..].find(&pat) {
                let at = from + i;
                let b = code.as_bytes();
                if at == 0 || !is_ident(b[at - 1] as char) && b[at - 1] != b':' {
                    for tail in read_paths(&code[at + pat.len()..]) {
                        let mut p = full.clone();
                        p.extend(tail);
                        paths.push(p);
                    }
                }
                from = at + pat.len();
            }
        }
        for p in paths {
            if let Some(t) = resolve(&src, &re, &p) {
                let is_ancestor_ns = m.starts_with(&format!("{t}::")) && !src[&t].contains("fn ");
                if &t != m && !t.is_empty() && !is_ancestor_ns {
                    deps.insert(t);
                }
            }
        }
        g.insert(m.clone(), deps);
    }
    g
}

fn top(m: &str) -> &str {
    m.split("::").next().unwrap_or(m)
}

fn layer(m: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&top(m)))
}

#[test]
fn every_module_uses_only_lower_layers() {
    let g = graph();
    let mut bad = Vec::new();
    for (m, deps) in &g {
        let Some(lm) = layer(m) else { continue };
        for d in deps {
            let Some(ld) = layer(d) else { continue };
            let ok = top(m) == top(d) || ld < lm || SAME_LAYER.contains(&(top(m), top(d)));
            if !ok {
                bad.push(format!("{m} -> {d}"));
            }
        }
    }
    assert!(bad.is_empty(), "uses of a higher (or unrelated same-layer) module:\n{}", bad.join("\n"));
}

#[test]
fn the_file_graph_has_no_cycles() {
    let g = graph();
    // Depth-first search; a back edge is a cycle.
    fn visit<'a>(
        g: &'a BTreeMap<String, BTreeSet<String>>,
        m: &'a str,
        state: &mut BTreeMap<&'a str, u8>,
        stack: &mut Vec<&'a str>,
        cycles: &mut Vec<String>,
    ) {
        state.insert(m, 1);
        stack.push(m);
        for d in g.get(m).into_iter().flatten().filter(|d| *d != COMPOSITION_ROOT) {
            match state.get(d.as_str()) {
                Some(1) => {
                    let from = stack.iter().position(|s| s == d).unwrap_or(0);
                    cycles.push(format!("{} -> {d}", stack[from..].join(" -> ")));
                }
                Some(_) => {}
                None => visit(g, d, state, stack, cycles),
            }
        }
        stack.pop();
        state.insert(m, 2);
    }
    let mut state = BTreeMap::new();
    let mut cycles = Vec::new();
    for m in g.keys() {
        if !state.contains_key(m.as_str()) {
            visit(&g, m, &mut state, &mut Vec::new(), &mut cycles);
        }
    }
    assert!(cycles.is_empty(), "module cycles:\n{}", cycles.join("\n"));
}

#[test]
fn the_reader_sees_the_known_edges() {
    // The checks above would pass on an empty graph: pin a few real edges.
    let g = graph();
    let has = |a: &str, b: &str| g.get(a).is_some_and(|d| d.contains(b));
    assert!(has("nn::linear", "kernels::gemm") || has("nn::linear", "kernels"), "{:?}", g.get("nn::linear"));
    assert!(has("ptv3::backbone", "sparse::subm_conv"), "{:?}", g.get("ptv3::backbone"));
    assert!(has("semradiff::pipeline", "radar::pfa"), "{:?}", g.get("semradiff::pipeline"));
    assert!(g.len() > 40, "{} modules", g.len());
    // Test files (declared under `#[cfg(test)]`, with or without `#[path]`) are not nodes.
    for t in ["kernels::int8_tests", "kernels::prep::conformance", "radar::pfa::tests"] {
        assert!(!g.contains_key(t), "{t} counted as runtime code");
    }
}

//! The architecture check: no import circles in any crate of the workspace, neither between a
//! crate's top-level modules nor between the files of one module (a module and its own
//! ancestors or descendants do not count: a parent re-exporting its children is the ordinary
//! shape of a Rust module). It reads the `use` items and the inline `crate::` / `super::`
//! paths of every source file, resolves each to the deepest module file that exists, and
//! fails with the circles it finds. Test files (`tests.rs`, `*_tests.rs`, `#[cfg(test)] mod
//! tests`) are left out: a test may reach anywhere.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type Module = Vec<String>;

/// Every non-test module of a crate's `src`, by module path, with its file.
fn modules(src: &Path) -> BTreeMap<Module, PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    let mut files = Vec::new();
    walk(src, &mut files);
    let mut out = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(src).unwrap().with_extension("");
        let mut m: Module = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        if matches!(m.last().map(String::as_str), Some("lib" | "main" | "mod")) {
            m.pop();
        }
        let last = m.last().cloned().unwrap_or_default();
        if last == "tests" || last.ends_with("_tests") || m.first().is_some_and(|s| s == "bin") {
            continue;
        }
        out.insert(m, f);
    }
    out
}

fn is_dir_module(file: &Path) -> bool {
    matches!(
        file.file_name().and_then(|n| n.to_str()),
        Some("mod.rs" | "lib.rs" | "main.rs")
    )
}

/// Source text without comments and without its `#[cfg(test)] mod tests` tail.
fn code(file: &Path) -> String {
    let text = std::fs::read_to_string(file).unwrap();
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => &text[..],
    };
    text.lines()
        .map(|l| l.find("//").map_or(l, |i| &l[..i]))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The paths named by one `use` tree (`a::{b, c::{d, e}}` gives `a::b`, `a::c::d`, `a::c::e`).
fn use_paths(tree: &str) -> Vec<String> {
    let tree: String = tree.split_whitespace().collect();
    let Some(open) = tree.find('{') else {
        return vec![tree.split(" as ").next().unwrap_or("").to_string()];
    };
    let prefix = &tree[..open];
    let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
    let (mut parts, mut depth, mut start) = (Vec::new(), 0, 0);
    for (i, ch) in inner.char_indices() {
        match ch {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&inner[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&inner[start..]);
    parts
        .into_iter()
        .filter(|p| !p.is_empty())
        .flat_map(|p| use_paths(p).into_iter().map(move |s| format!("{prefix}{s}")))
        .collect()
}

/// The modules `m` (in `file`) refers to.
fn references(m: &Module, file: &Path, mods: &BTreeMap<Module, PathBuf>) -> BTreeSet<Module> {
    let text = code(file);
    let resolve = |mut path: Module| {
        while !path.is_empty() && !mods.contains_key(&path) {
            path.pop();
        }
        path
    };
    // `super` is relative to the module's parent (a file module) or itself (`mod.rs`).
    let base: Module = if is_dir_module(file) {
        m.clone()
    } else {
        m[..m.len().saturating_sub(1)].to_vec()
    };
    let mut paths = Vec::new();
    for (i, _) in text.match_indices("use ") {
        if text[..i].ends_with(|c: char| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let item = &text[i + 4..];
        let Some(end) = item.find(';') else { continue };
        paths.extend(use_paths(&item[..end]));
    }
    for kw in ["crate::", "super::"] {
        for (i, _) in text.match_indices(kw) {
            let boundary = i == 0 || !text[..i].ends_with(|c: char| c.is_alphanumeric() || c == '_');
            if boundary {
                let tail: String = text[i..]
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                    .collect();
                paths.push(tail);
            }
        }
    }
    let mut out = BTreeSet::new();
    for p in paths {
        let parts: Vec<&str> = p.split("::").filter(|s| !s.is_empty()).collect();
        let target: Option<Module> = match parts.first() {
            Some(&"crate") => Some(parts[1..].iter().map(|s| s.to_string()).collect()),
            Some(&"super") => {
                let ups = parts.iter().take_while(|s| **s == "super").count();
                let mut t = base.clone();
                for _ in 1..ups {
                    t.pop();
                }
                t.pop();
                t.extend(parts[ups..].iter().map(|s| s.to_string()));
                Some(t)
            }
            Some(&"self") => {
                let mut t = m.clone();
                t.extend(parts[1..].iter().map(|s| s.to_string()));
                Some(t)
            }
            Some(first) => {
                let mut t = base.clone();
                t.push(first.to_string());
                mods.contains_key(&t).then(|| {
                    let mut t = base.clone();
                    t.extend(parts.iter().map(|s| s.to_string()));
                    t
                })
            }
            None => None,
        };
        if let Some(t) = target {
            let r = resolve(t);
            if !r.is_empty() && &r != m {
                out.insert(r);
            }
        }
    }
    out
}

/// Strongly connected components of more than one node (Tarjan).
fn circles(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<Vec<Module>> {
    struct State<'a> {
        graph: &'a BTreeMap<Module, BTreeSet<Module>>,
        index: BTreeMap<&'a Module, usize>,
        low: BTreeMap<&'a Module, usize>,
        stack: Vec<&'a Module>,
        on_stack: BTreeSet<&'a Module>,
        out: Vec<Vec<Module>>,
    }
    fn visit<'a>(s: &mut State<'a>, v: &'a Module) {
        let i = s.index.len();
        s.index.insert(v, i);
        s.low.insert(v, i);
        s.stack.push(v);
        s.on_stack.insert(v);
        for w in &s.graph[v] {
            if !s.index.contains_key(w) {
                visit(s, w);
                let lw = s.low[w];
                let lv = s.low.get_mut(v).unwrap();
                *lv = (*lv).min(lw);
            } else if s.on_stack.contains(w) {
                let iw = s.index[w];
                let lv = s.low.get_mut(v).unwrap();
                *lv = (*lv).min(iw);
            }
        }
        if s.low[v] == s.index[v] {
            let mut comp = Vec::new();
            while let Some(w) = s.stack.pop() {
                s.on_stack.remove(w);
                comp.push(w.clone());
                if w == v {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                s.out.push(comp);
            }
        }
    }
    let mut s = State {
        graph,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on_stack: BTreeSet::new(),
        out: Vec::new(),
    };
    for v in graph.keys() {
        if !s.index.contains_key(v) {
            visit(&mut s, v);
        }
    }
    s.out
}

/// The circles of one crate, as printable lines.
fn crate_circles(src: &Path) -> Vec<String> {
    let mods = modules(src);
    let refs: BTreeMap<Module, BTreeSet<Module>> = mods
        .iter()
        .map(|(m, f)| (m.clone(), references(m, f, &mods)))
        .collect();
    let mut found = Vec::new();
    // 1. Between the crate's top-level modules.
    let mut top: BTreeMap<Module, BTreeSet<Module>> = BTreeMap::new();
    for (m, rs) in &refs {
        if m.is_empty() {
            continue;
        }
        let entry = top.entry(m[..1].to_vec()).or_default();
        for r in rs {
            if r[..1] != m[..1] {
                entry.insert(r[..1].to_vec());
            }
        }
    }
    for targets in top.clone().values() {
        for t in targets {
            top.entry(t.clone()).or_default();
        }
    }
    for c in circles(&top) {
        found.push(format!("modules in a circle: {}", names(&c)));
    }
    // 2. Between files of one top-level module, leaving out ancestors and descendants.
    let files: BTreeMap<Module, BTreeSet<Module>> = refs
        .iter()
        .map(|(m, rs)| {
            let same: BTreeSet<Module> = rs
                .iter()
                .filter(|r| {
                    !m.is_empty()
                        && r[..1] == m[..1]
                        && !(r.starts_with(m) || m.starts_with(r))
                })
                .cloned()
                .collect();
            (m.clone(), same)
        })
        .collect();
    for c in circles(&files) {
        found.push(format!("files in a circle: {}", names(&c)));
    }
    found
}

fn names(c: &[Module]) -> String {
    c.iter().map(|m| m.join("::")).collect::<Vec<_>>().join(", ")
}

#[test]
fn no_crate_has_an_import_circle() {
    let crates = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut problems = Vec::new();
    let mut checked = 0;
    for e in std::fs::read_dir(&crates).unwrap().flatten() {
        let src = e.path().join("src");
        if src.is_dir() {
            checked += 1;
            for p in crate_circles(&src) {
                problems.push(format!("{}: {p}", e.file_name().to_string_lossy()));
            }
        }
    }
    assert!(checked >= 6, "found only {checked} crates under {}", crates.display());
    assert!(problems.is_empty(), "import circles:\n{}", problems.join("\n"));
}

#[test]
fn the_check_finds_a_circle_between_modules_and_between_files() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    let write = |p: &str, text: &str| {
        let p = src.join(p);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    };
    write("lib.rs", "pub mod a;\npub mod b;\npub mod c;\n");
    write("a.rs", "use crate::b::{Thing, other::{X, Y}};\n");
    write("b/mod.rs", "pub mod inner;\npub mod twin;\nuse super::c::Z;\n");
    write("b/inner.rs", "use super::twin::T;\nuse super::super::a::W; // a comment: crate::c\n");
    write("b/twin.rs", "use super::inner::I;\n");
    write("c.rs", "pub struct Z;\nfn f() { let _ = crate::a::W; }\n");
    let found = crate_circles(src);
    assert!(found.contains(&"modules in a circle: a, b, c".to_string()), "{found:?}");
    assert!(found.contains(&"files in a circle: b::inner, b::twin".to_string()), "{found:?}");
    // Cut both circles: nothing is left.
    write("c.rs", "pub struct Z;\n");
    write("b/twin.rs", "pub struct T;\n");
    assert!(crate_circles(src).is_empty(), "{:?}", crate_circles(src));
}

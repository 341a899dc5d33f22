//! The house rules a newcomer relies on. The deployed actor links no evaluation or plotting
//! crates. No crate of the workspace has a module import circle: the top-level modules of each
//! crate, joined by their `crate::…` paths, form a graph without cycles. A child module (`dvac/step.rs`)
//! counts as part of its top-level module; a name re-exported by the crate root
//! (`crate::AgentError`) counts as a use of the module it comes from.
#![allow(missing_docs)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

/// Each module's uses of other top-level modules of its crate.
type Graph = BTreeMap<String, BTreeSet<String>>;

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The source without `//` comments (doc comments included), so prose naming a path is no use.
fn code_of(text: &str) -> String {
    text.lines().map(|line| line.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

fn ident_at(s: &str) -> &str {
    let end = s.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(s.len());
    &s[..end]
}

/// The first segments named after every `crate::` in `code`: `crate::a::b` gives `a`,
/// `crate::{a, b::c}` gives `a` and `b`.
fn crate_paths(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(pos) = rest.find("crate::") {
        let preceded = rest[..pos].chars().next_back();
        rest = &rest[pos + "crate::".len()..];
        if preceded.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_') {
            continue; // `dvac_crate::` or the like
        }
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 1;
            let mut segment_start = true;
            for (i, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' => {
                        depth -= 1;
                        if depth == 0 {
                            break;
                        }
                    }
                    ',' if depth == 1 => segment_start = true,
                    c if depth == 1 && segment_start && !c.is_whitespace() => {
                        out.push(ident_at(&group[i..]).to_owned());
                        segment_start = false;
                    }
                    _ => {}
                }
            }
        } else {
            out.push(ident_at(rest).to_owned());
        }
    }
    out
}

/// Names the crate root re-exports, mapped to the top-level module they come from.
fn reexports(root_code: &str) -> BTreeMap<String, String> {
    let mut map = BTreeMap::new();
    for statement in root_code.split(';') {
        let statement = statement.trim();
        let Some(path) = statement.strip_prefix("pub use ") else { continue };
        let module = ident_at(path).to_owned();
        let Some(tail) = path.strip_prefix(module.as_str()).and_then(|t| t.strip_prefix("::")) else { continue };
        let names = tail.trim_start_matches('{').trim_end_matches('}');
        for name in names.split(',') {
            let last = name.trim().rsplit("::").next().unwrap_or("").trim();
            let last = last.rsplit(" as ").next().unwrap_or(last).trim();
            if !last.is_empty() {
                map.insert(last.to_owned(), module.clone());
            }
        }
    }
    map
}

/// The module graph of the crate whose sources are under `src`.
fn graph_of(src: &Path) -> Graph {
    let root_file = ["lib.rs", "main.rs"].iter().map(|f| src.join(f)).find(|p| p.is_file());
    let Some(root_file) = root_file else { return Graph::new() };
    let root_code = code_of(&std::fs::read_to_string(&root_file).unwrap_or_default());
    let names = reexports(&root_code);
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeSet<String> = files
        .iter()
        .filter_map(|f| f.strip_prefix(src).ok())
        .filter_map(|rel| rel.components().next())
        .map(|c| c.as_os_str().to_string_lossy().trim_end_matches(".rs").to_owned())
        .filter(|m| m != "lib" && m != "main" && m != "bin")
        .collect();
    let mut graph = Graph::new();
    for file in &files {
        let Ok(rel) = file.strip_prefix(src) else { continue };
        let Some(first) = rel.components().next() else { continue };
        let module = first.as_os_str().to_string_lossy().trim_end_matches(".rs").to_owned();
        if !modules.contains(&module) {
            continue; // the crate root and binaries use everything by definition
        }
        let code = code_of(&std::fs::read_to_string(file).unwrap_or_default());
        let uses = graph.entry(module.clone()).or_default();
        for segment in crate_paths(&code) {
            let target = if modules.contains(&segment) { Some(segment) } else { names.get(&segment).cloned() };
            if let Some(target) = target.filter(|t| *t != module) {
                uses.insert(target);
            }
        }
    }
    graph
}

/// A cycle of `graph`, as the modules along it, if there is one.
fn find_cycle(graph: &Graph) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        graph: &Graph,
        state: &mut BTreeMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(node.to_owned(), 1);
        path.push(node.to_owned());
        for next in graph.get(node).into_iter().flatten() {
            match state.get(next.as_str()).copied().unwrap_or(0) {
                1 => {
                    let start = path.iter().position(|p| p == next).unwrap_or(0);
                    let mut cycle = path[start..].to_vec();
                    cycle.push(next.clone());
                    return Some(cycle);
                }
                0 => {
                    if let Some(cycle) = visit(next, graph, state, path) {
                        return Some(cycle);
                    }
                }
                _ => {}
            }
        }
        path.pop();
        state.insert(node.to_owned(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for node in graph.keys() {
        if state.get(node.as_str()).copied().unwrap_or(0) == 0
            && let Some(cycle) = visit(node, graph, &mut state, &mut Vec::new())
        {
            return Some(cycle);
        }
    }
    None
}

/// The `src` folders of every workspace crate.
fn crate_sources() -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![PathBuf::from(ROOT)];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for entry in entries.flatten() {
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if !path.is_dir() || name.starts_with('.') || ["target", "runs", "node_modules"].contains(&name.as_str()) {
                continue;
            }
            if name == "src" && dir.join("Cargo.toml").is_file() {
                out.push(path);
            } else {
                stack.push(path);
            }
        }
    }
    out.sort();
    out
}

#[test]
fn no_crate_has_a_module_import_circle() {
    let sources = crate_sources();
    assert!(sources.len() >= 8, "found only {sources:?}");
    let mut circles = Vec::new();
    for src in &sources {
        if let Some(cycle) = find_cycle(&graph_of(src)) {
            circles.push(format!("{}: {}", src.display(), cycle.join(" → ")));
        }
    }
    assert!(circles.is_empty(), "module import circles:\n{}", circles.join("\n"));
}

#[test]
fn the_checker_sees_a_circle_and_resolves_reexports() {
    // Its parts on a crate made up here, so a checker that sees nothing cannot pass the test above.
    let dir = tempfile::tempdir().expect("temp dir");
    let src = dir.path().join("src");
    std::fs::create_dir_all(src.join("a")).expect("src");
    std::fs::write(src.join("lib.rs"), "mod a;\nmod b;\nmod c;\npub use c::{Thing, other::Deep as D};\n").expect("lib");
    std::fs::write(src.join("a.rs"), "mod inner;\nuse crate::{b::X, c};\n").expect("a");
    std::fs::write(src.join("a/inner.rs"), "use super::*; // crate::c::nothing\n").expect("inner");
    std::fs::write(src.join("b.rs"), "type T = crate::Thing;\n").expect("b");
    std::fs::write(src.join("c.rs"), "use crate::a::inner;\n").expect("c");
    let graph = graph_of(&src);
    assert_eq!(graph["a"], BTreeSet::from(["b".to_owned(), "c".to_owned()]));
    assert_eq!(graph["b"], BTreeSet::from(["c".to_owned()]), "crate::Thing is c's");
    let cycle = find_cycle(&graph).expect("a → c → a");
    assert!(cycle.contains(&"a".to_owned()) && cycle.contains(&"c".to_owned()), "{cycle:?}");

    std::fs::write(src.join("c.rs"), "pub struct Thing;\n").expect("c");
    assert_eq!(find_cycle(&graph_of(&src)), None);
}

#[test]
fn the_deployed_actor_links_no_evaluation_or_plotting_crates() {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let output = std::process::Command::new(cargo)
        .args(["tree", "-p", "dvac-actor", "-e", "normal", "--prefix", "none", "--format", "{p}"])
        .current_dir(ROOT)
        .output()
        .expect("cargo tree runs");
    assert!(output.status.success(), "cargo tree: {}", String::from_utf8_lossy(&output.stderr));
    let tree = String::from_utf8_lossy(&output.stdout);
    let crates: BTreeSet<&str> = tree.lines().filter_map(|l| l.split_whitespace().next()).collect();
    assert!(crates.contains("dvac-agent") && crates.contains("mujoco-rs"), "not the actor's tree: {crates:?}");
    for banned in ["plotters", "png", "dejavu", "ab_glyph", "dvac-eval"] {
        assert!(!crates.contains(banned), "dvac-actor links {banned}");
    }
}

//! The crates' files form no import circle: within `learner` and `sim`, no file uses another
//! that (directly or through others) uses it back, so each file can be read and changed on top
//! of the ones below it (docs/ARCHITECTURE.md).
//!
//! A file is a module (`a/b.rs` and `a/b/mod.rs` are `crate::a::b`); it uses another when its
//! text names a path `crate::x::y…` (in a `use`, grouped or not, or inline) whose longest module
//! prefix is that file, or a top-level `use super::…`. `mod` declarations, comments and a file's
//! own `#[cfg(test)] mod tests` (whose `super` is the file itself) are not uses.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every `.rs` file under `src` by module path (`["run", "launch"]`; the crate root is `[]`).
fn modules(src: &Path) -> BTreeMap<Vec<String>, PathBuf> {
    let mut found = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let relative = path.strip_prefix(src).unwrap().with_extension("");
            let mut segments: Vec<String> = relative
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            if matches!(
                segments.last().map(String::as_str),
                Some("mod" | "lib" | "main")
            ) {
                segments.pop();
            }
            if segments.is_empty() && path.file_name().is_some_and(|n| n == "main.rs") {
                continue; // the binary is its own crate
            }
            found.insert(segments, path);
        }
    }
    found
}

/// The paths a `use` tree starting right after `crate::` names: `a::b::{c, d::e}` → `a::b::c`,
/// `a::b::d::e`. Returns them and how many bytes of `text` the tree took.
fn use_tree(text: &str) -> (Vec<Vec<String>>, usize) {
    let bytes = text.as_bytes();
    let mut prefix = Vec::new();
    let mut i = 0;
    loop {
        let start = i;
        while i < bytes.len() && (bytes[i].is_ascii_alphanumeric() || bytes[i] == b'_') {
            i += 1;
        }
        if i > start {
            prefix.push(text[start..i].to_string());
        }
        if text[i..].starts_with("::{") {
            i += 3;
            let mut paths = Vec::new();
            loop {
                while i < bytes.len() && (bytes[i] == b' ' || bytes[i] == b'\n' || bytes[i] == b',')
                {
                    i += 1;
                }
                if i >= bytes.len() || bytes[i] == b'}' {
                    i += 1;
                    break;
                }
                let (inner, used) = use_tree(&text[i..]);
                for path in inner {
                    paths.push(prefix.iter().cloned().chain(path).collect());
                }
                i += used.max(1);
                // Skip an `as name` or anything else up to the next item.
                while i < bytes.len() && bytes[i] != b',' && bytes[i] != b'}' {
                    i += 1;
                }
            }
            return (paths, i);
        }
        if text[i..].starts_with("::") {
            i += 2;
            continue;
        }
        return (vec![prefix], i);
    }
}

/// The modules `file` (module `own`) uses, among `known`.
fn uses(
    own: &[String],
    file: &Path,
    known: &BTreeMap<Vec<String>, PathBuf>,
) -> BTreeSet<Vec<String>> {
    let text = std::fs::read_to_string(file).unwrap();
    // A file's own unit tests look at the file itself: they are not part of its imports.
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(at) => &text[..at],
        None => &text[..],
    };
    // Comments (and the intra-doc links in them) name modules without using them.
    let text: String = text
        .lines()
        .filter(|line| !line.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n");
    let mut paths = Vec::new();
    for (at, _) in text.match_indices("crate::") {
        paths.extend(use_tree(&text[at + "crate::".len()..]).0);
    }
    for line in text.lines().filter(|l| l.starts_with("use super::")) {
        let parent = &own[..own.len().saturating_sub(1)];
        for path in use_tree(&line["use super::".len()..]).0 {
            paths.push(parent.iter().cloned().chain(path).collect());
        }
    }
    paths
        .into_iter()
        .filter_map(|path| {
            (1..=path.len())
                .rev()
                .map(|n| path[..n].to_vec())
                .find(|prefix| known.contains_key(prefix))
        })
        .filter(|target| target != own)
        .collect()
}

/// A circle of modules in the graph, if there is one.
fn circle(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Option<Vec<String>> {
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        Open,
        Done,
    }
    fn visit(
        node: &Vec<String>,
        graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        marks: &mut BTreeMap<Vec<String>, Mark>,
        path: &mut Vec<Vec<String>>,
    ) -> Option<Vec<String>> {
        match marks.get(node) {
            Some(Mark::Done) => return None,
            Some(Mark::Open) => {
                let from = path.iter().position(|n| n == node).unwrap();
                return Some(
                    path[from..]
                        .iter()
                        .chain(std::iter::once(node))
                        .map(|n| format!("crate::{}", n.join("::")))
                        .collect(),
                );
            }
            None => {}
        }
        marks.insert(node.clone(), Mark::Open);
        path.push(node.clone());
        for next in graph.get(node).into_iter().flatten() {
            if let Some(found) = visit(next, graph, marks, path) {
                return Some(found);
            }
        }
        path.pop();
        marks.insert(node.clone(), Mark::Done);
        None
    }
    let mut marks = BTreeMap::new();
    graph
        .keys()
        .find_map(|node| visit(node, graph, &mut marks, &mut Vec::new()))
}

fn import_graph(crate_dir: &str) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(crate_dir)
        .join("src");
    let known = modules(&src);
    known
        .iter()
        .map(|(module, file)| (module.clone(), uses(module, file, &known)))
        .collect()
}

#[test]
fn the_learner_crate_has_no_import_circle() {
    let graph = import_graph("learner");
    assert!(
        graph.contains_key(&vec!["run".to_string(), "launch".to_string()]),
        "the learner's modules were found"
    );
    assert_eq!(
        circle(&graph),
        None,
        "an import circle among the learner's files"
    );
}

#[test]
fn the_sim_crate_has_no_import_circle() {
    let graph = import_graph("sim");
    assert_eq!(
        circle(&graph),
        None,
        "an import circle among the simulator's files"
    );
}

#[test]
fn a_circle_is_found_when_there_is_one() {
    let module = |name: &str| vec![name.to_string()];
    let graph: BTreeMap<_, _> = [
        (module("a"), BTreeSet::from([module("b")])),
        (module("b"), BTreeSet::from([module("c")])),
        (module("c"), BTreeSet::from([module("a")])),
    ]
    .into();
    assert_eq!(
        circle(&graph),
        Some(vec![
            "crate::a".to_string(),
            "crate::b".into(),
            "crate::c".into(),
            "crate::a".into()
        ])
    );
}

#[test]
fn grouped_uses_name_every_module() {
    let (paths, _) = use_tree("run::{launch::{ActorLaunch, run_id}, train};");
    let joined: Vec<String> = paths.iter().map(|p| p.join("::")).collect();
    assert_eq!(
        joined,
        [
            "run::launch::ActorLaunch",
            "run::launch::run_id",
            "run::train"
        ]
    );
}

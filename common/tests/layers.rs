//! The layering of `mlcd-common` is one-way (docs/architecture.md, "Layers of mlcd-common"):
//! every module's non-test code names only modules of lower layers through `crate::`.
//! This reads the sources as text, the way a reviewer would grep them.

use std::collections::BTreeMap;
use std::path::Path;

/// Layer of each top-level module, bottom first. A module may use any module of a strictly
/// lower layer, never one of its own or a higher layer.
const LAYERS: &[(&str, u32)] = &[
    // 0: leaf utilities and wire data, no other module.
    ("jet", 0),
    ("spatial", 0),
    ("stats", 0),
    ("pool", 0),
    ("telemetry", 0),
    ("naming", 0),
    // 1: models that carry their own configuration.
    ("trajectory", 1),
    ("quad", 1),
    ("wire", 1),
    // 2: scenario data: parse and field validation.
    ("scenario", 2),
    // 3: the formation built from it.
    ("formation", 3),
    // 4: safety (bounds, σ_min, pairs), 5: the planner on those bounds.
    ("safety", 4),
    ("planner", 5),
    // 6: faults (policies use the planner's prefilter).
    ("faults", 6),
    // 7: the steps on top: loading-and-validating, the certificate, the engine, generation.
    ("load", 7),
    ("certificate", 7),
    ("engine", 7),
    ("generate", 7),
];

/// The `crate::x` module names in the non-test code of `text` (comments and `#[cfg(test)]`
/// modules skipped).
fn uses(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        if line.starts_with("#[cfg(test)]") {
            break;
        }
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            let name: String = rest.chars().take_while(|c| c.is_ascii_lowercase() || *c == '_').collect();
            if !name.is_empty() {
                out.push(name);
            }
        }
    }
    out
}

/// Top-level module of a file under src/ (`safety/pairs.rs` → `safety`).
fn module_of(rel: &Path) -> String {
    let first = rel.components().next().map(|c| c.as_os_str().to_string_lossy().into_owned()).unwrap_or_default();
    first.trim_end_matches(".rs").to_string()
}

fn walk(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).expect("src dir readable") {
        let p = e.expect("dir entry").path();
        if p.is_dir() {
            walk(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn every_module_uses_only_lower_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let layer: BTreeMap<&str, u32> = LAYERS.iter().copied().collect();
    let mut files = Vec::new();
    walk(&src, &mut files);
    let mut seen = 0;
    let mut wrong = Vec::new();
    for p in &files {
        let rel = p.strip_prefix(&src).expect("under src");
        let m = module_of(rel);
        if m == "lib" {
            continue;
        }
        let Some(&own) = layer.get(m.as_str()) else {
            wrong.push(format!("{}: module `{m}` has no layer in this test", rel.display()));
            continue;
        };
        seen += 1;
        let text = std::fs::read_to_string(p).expect("source readable");
        for u in uses(&text) {
            if u == m {
                continue;
            }
            match layer.get(u.as_str()) {
                Some(&l) if l < own => {}
                Some(&l) => wrong.push(format!("{}: `{m}` (layer {own}) uses `{u}` (layer {l})", rel.display())),
                None => wrong.push(format!("{}: uses unknown module `{u}`", rel.display())),
            }
        }
    }
    assert!(seen >= LAYERS.len(), "read {seen} files, expected at least one per module");
    assert!(wrong.is_empty(), "layering broken:\n{}", wrong.join("\n"));
}

#[test]
fn the_checker_sees_a_use_and_skips_comments_and_tests() {
    let text = "use crate::formation::Formation;\n// crate::load\nlet x = crate::jet::Jet3::default(); // crate::faults\n#[cfg(test)]\nmod tests { use crate::load; }\n";
    assert_eq!(uses(text), vec!["formation".to_string(), "jet".to_string()]);
}

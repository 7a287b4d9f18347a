//! The benchmark examples' sections of docs/benchmarks.md (feature `introspection`, which the
//! examples turn on): each example rewrites only the text between its own markers.
use std::path::PathBuf;

/// Replaces the text between `<!-- BEGIN {key} -->` and `<!-- END {key} -->` in
/// docs/benchmarks.md with `text` (appending the section when the markers are absent).
pub fn write_section(key: &str, text: &str) -> std::io::Result<PathBuf> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../docs/benchmarks.md");
    let (begin, end) = (
        format!("<!-- BEGIN {key} -->"),
        format!("<!-- END {key} -->"),
    );
    let old = std::fs::read_to_string(&path).unwrap_or_else(|_| "# Benchmarks\n\n".into());
    let block = format!("{begin}\n{text}{end}");
    let new = match (old.find(&begin), old.find(&end)) {
        (Some(b), Some(e)) if e > b => format!("{}{block}{}", &old[..b], &old[e + end.len()..]),
        _ => format!("{}\n\n{block}\n", old.trim_end()),
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&path, new)?;
    Ok(path)
}

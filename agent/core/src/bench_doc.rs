//! What the benchmark examples share (feature `introspection`, which the examples turn on):
//! their sections of docs/benchmarks.md, each rewritten only between its own markers, and their
//! `--flag value` arguments.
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

/// The value after `--name` in `args` (`--rounds 5` gives "5"), if given.
pub fn flag_value<'a>(args: &'a [String], name: &str) -> Option<&'a String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
}

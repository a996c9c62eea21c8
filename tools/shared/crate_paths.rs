// The paths a Rust source names after a prefix such as `crate::` or `super::`, read from its
// code and not its comments. One scanner for build.rs (which code a stage reaches) and for the
// layering test (which modules a module names), both of which include this file.

/// Per occurrence of `prefix` in the code of `text` (what follows `//` on a line is skipped):
/// its line (from 1), the identifier after it and, where `::` follows, the next one.
fn paths_after(text: &str, prefix: &str) -> Vec<(usize, String, Option<String>)> {
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(at) = rest.find(prefix) {
            rest = &rest[at + prefix.len()..];
            let first = ident(rest);
            let second = rest[first.len()..]
                .strip_prefix("::")
                .map(ident)
                .filter(|s| !s.is_empty());
            out.push((n + 1, first, second));
        }
    }
    out
}

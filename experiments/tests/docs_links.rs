//! The relative links of the repository's markdown (`README.md` and everything under `docs/`)
//! point at files that exist: every `[text](target)` / `![alt](target)` and every reference
//! definition `[label]: target` outside fenced code blocks and code spans, whose target is not a
//! URL (`scheme:`). The anchor of a link to a markdown file (`file.md#heading`, or `#heading` on
//! the same page) must be one of that file's headings, slugged as GitHub does (lower case,
//! everything but letters, digits, spaces, `-` and `_` dropped, spaces → `-`, a repeated
//! heading gets `-1`, `-2`, …), or an HTML `id` / `name` attribute in it.

use std::path::{Path, PathBuf};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("experiments/ has a parent").to_path_buf()
}

/// The markdown files checked: README.md and every `*.md` under docs/, sorted.
fn markdown_files(root: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<PathBuf> =
            std::fs::read_dir(dir).expect("a readable directory").map(|e| e.expect("an entry").path()).collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|e| e == "md") {
                out.push(p);
            }
        }
    }
    let mut files = vec![root.join("README.md")];
    walk(&root.join("docs"), &mut files);
    files
}

/// `text` with every code span (`` `…` ``, any number of backticks) replaced by spaces.
fn without_code_spans(line: &str) -> String {
    let chars: Vec<char> = line.chars().collect();
    let mut out = String::with_capacity(line.len());
    let mut i = 0;
    while i < chars.len() {
        if chars[i] == '`' {
            let run = chars[i..].iter().take_while(|&&c| c == '`').count();
            // Find the closing run of the same length.
            let mut j = i + run;
            let mut close = None;
            while j < chars.len() {
                if chars[j] == '`' {
                    let r = chars[j..].iter().take_while(|&&c| c == '`').count();
                    if r == run {
                        close = Some(j);
                        break;
                    }
                    j += r;
                } else {
                    j += 1;
                }
            }
            match close {
                Some(j) => {
                    out.extend(std::iter::repeat_n(' ', j + run - i));
                    i = j + run;
                }
                None => {
                    out.extend(&chars[i..i + run]);
                    i += run;
                }
            }
        } else {
            out.push(chars[i]);
            i += 1;
        }
    }
    out
}

/// The link targets of one markdown document, with their 1-based line numbers.
fn link_targets(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut fence: Option<String> = None;
    for (n, raw) in text.lines().enumerate() {
        let trimmed = raw.trim_start();
        if let Some(f) = &fence {
            if trimmed.starts_with(f.as_str()) {
                fence = None;
            }
            continue;
        }
        if trimmed.starts_with("```") || trimmed.starts_with("~~~") {
            let c = trimmed.chars().next().expect("non-empty");
            fence = Some(trimmed.chars().take_while(|&x| x == c).collect());
            continue;
        }
        let line = without_code_spans(raw);
        // Reference definitions: `[label]: target`.
        let t = line.trim_start();
        if let Some(end) = t.strip_prefix('[').and_then(|r| r.find(']')).filter(|&e| t[e + 2..].starts_with(':')) {
            if let Some(target) = t[end + 3..].split_whitespace().next() {
                out.push((n + 1, target.trim_matches(['<', '>']).to_string()));
            }
            continue;
        }
        // Inline links and images: `](target)` with balanced parentheses inside the target.
        let bytes = line.as_bytes();
        let mut i = 0;
        while let Some(k) = line[i..].find("](") {
            let start = i + k + 2;
            let mut depth = 1;
            let mut j = start;
            while j < bytes.len() && depth > 0 {
                match bytes[j] {
                    b'(' => depth += 1,
                    b')' => depth -= 1,
                    _ => {}
                }
                j += 1;
            }
            if depth == 0 {
                let inner = line[start..j - 1].trim();
                // A title after the target: `(target "title")`.
                let target = if let Some(rest) = inner.strip_prefix('<') {
                    rest.split('>').next().unwrap_or("")
                } else {
                    inner.split_whitespace().next().unwrap_or("")
                };
                out.push((n + 1, target.to_string()));
            }
            i = start;
        }
    }
    out
}

/// Whether a target is a path inside the repository (not a URL, not a same-page anchor).
fn is_relative(target: &str) -> bool {
    let scheme = target.split_once(':').is_some_and(|(s, _)| {
        !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '+' | '-' | '.'))
    });
    !(target.is_empty() || target.starts_with('#') || scheme)
}

/// GitHub's anchor of a heading's text: links reduced to their text, lower case, only letters,
/// digits, spaces, `-` and `_` kept, spaces → `-`.
fn slug(heading: &str) -> String {
    let mut text = String::new();
    let mut rest = heading;
    // `[text](url)` → `text`.
    while let Some(open) = rest.find('[') {
        text.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        match after.find("](").and_then(|close| after[close..].find(')').map(|end| (close, close + end))) {
            Some((close, end)) => {
                text.push_str(&after[..close]);
                rest = &after[end + 1..];
            }
            None => {
                text.push('[');
                rest = after;
            }
        }
    }
    text.push_str(rest);
    text.trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || matches!(c, ' ' | '-' | '_'))
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

/// The anchors of a markdown document: its headings' slugs (numbered when repeated) and the
/// `id="…"` / `name="…"` attributes of its HTML.
fn anchors(text: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut fence = false;
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with("```") || t.starts_with("~~~") {
            fence = !fence;
            continue;
        }
        if fence {
            continue;
        }
        let hashes = t.chars().take_while(|&c| c == '#').count();
        if (1..=6).contains(&hashes) && t[hashes..].starts_with(' ') {
            let base = slug(t[hashes..].trim().trim_end_matches('#'));
            let mut anchor = base.clone();
            let mut k = 0;
            while out.contains(&anchor) {
                k += 1;
                anchor = format!("{base}-{k}");
            }
            out.push(anchor);
        }
        for attr in ["id=\"", "name=\""] {
            let mut rest = line;
            while let Some(i) = rest.find(attr) {
                let after = &rest[i + attr.len()..];
                if let Some(end) = after.find('"') {
                    out.push(after[..end].to_string());
                }
                rest = after;
            }
        }
    }
    out
}

/// Every broken relative link of the repository's markdown, as `file:line: target` (a missing
/// file) or `file:line: target (no such anchor)`.
fn broken_links(root: &Path) -> Vec<String> {
    let mut broken = Vec::new();
    for file in markdown_files(root) {
        let text = std::fs::read_to_string(&file).expect("a readable markdown file");
        let dir = file.parent().expect("a file has a parent");
        let shown = file.strip_prefix(root).unwrap_or(&file).display().to_string();
        for (line, target) in link_targets(&text) {
            let (path, anchor) = match target.split_once('#') {
                Some((p, a)) => (p, Some(a)),
                None => (target.as_str(), None),
            };
            let resolved = if path.is_empty() && anchor.is_some() {
                file.clone()
            } else if is_relative(&target) {
                let path = path.split('?').next().unwrap_or("").replace("%20", " ");
                if let Some(abs) = path.strip_prefix('/') { root.join(abs) } else { dir.join(&path) }
            } else {
                continue;
            };
            if !resolved.exists() {
                broken.push(format!("{shown}:{line}: {target}"));
                continue;
            }
            let checked = anchor.filter(|a| !a.is_empty() && resolved.extension().is_some_and(|e| e == "md"));
            if let Some(anchor) = checked {
                let doc = std::fs::read_to_string(&resolved).expect("a readable markdown file");
                if !anchors(&doc).iter().any(|a| a == anchor) {
                    broken.push(format!("{shown}:{line}: {target} (no such anchor)"));
                }
            }
        }
    }
    broken
}

#[test]
fn the_link_parser_finds_what_markdown_links_to() {
    let doc = "# T\n\
               see [a](a.md) and ![fig](img/f.png \"title\") and [b](<with space.md>)\n\
               `[not](code.md)` and [url](https://example.org) and [anchor](#t)\n\
               [ref]: ref/target.md\n\
               ```\n\
               [in](fence.md)\n\
               ```\n\
               [paren](dir/x_(1).md#part) ``[two](ticks.md)``\n";
    let got: Vec<(usize, String)> = link_targets(doc);
    let targets: Vec<&str> = got.iter().map(|(_, t)| t.as_str()).collect();
    assert_eq!(
        targets,
        ["a.md", "img/f.png", "with space.md", "https://example.org", "#t", "ref/target.md", "dir/x_(1).md#part"]
    );
    assert_eq!(got[5].0, 4);
    let relative: Vec<&str> = targets.iter().copied().filter(|t| is_relative(t)).collect();
    assert_eq!(relative, ["a.md", "img/f.png", "with space.md", "ref/target.md", "dir/x_(1).md#part"]);
}

#[test]
fn headings_slug_as_github_does() {
    assert_eq!(slug("The other ablations (the paper's budgets)"), "the-other-ablations-the-papers-budgets");
    assert_eq!(slug("`local` — L = previous action"), "local--l--previous-action");
    assert_eq!(
        slug("Reproducing the paper: the study (`grl reproduce`)"),
        "reproducing-the-paper-the-study-grl-reproduce"
    );
    assert_eq!(slug("See [geometry](geometry.md) σ₀_x"), "see-geometry-σ₀_x");
    let doc = "# A\n## A\n```\n# not a heading\n```\n<a id=\"here\"></a>\n#hashtag\n";
    assert_eq!(anchors(doc), ["a", "a-1", "here"]);
}

#[test]
fn a_missing_file_or_anchor_is_reported_with_its_line() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    std::fs::create_dir_all(dir.path().join("docs/sub")).expect("mkdir");
    std::fs::write(dir.path().join("README.md"), "# Top\n[ok](docs/sub/b.md)\n[gone](docs/missing.md)\n[self](#top)\n")
        .expect("write");
    std::fs::write(
        dir.path().join("docs/sub/b.md"),
        "[up](../../README.md#top) [no](c.png) [bad](../../README.md#x)\n",
    )
    .expect("write");
    assert_eq!(
        broken_links(dir.path()),
        [
            "README.md:3: docs/missing.md",
            "docs/sub/b.md:1: c.png",
            "docs/sub/b.md:1: ../../README.md#x (no such anchor)"
        ]
    );
}

#[test]
fn every_relative_link_of_readme_and_docs_points_at_a_file() {
    let root = repo_root();
    let files = markdown_files(&root);
    assert!(files.len() > 10, "found only {} markdown files under {}", files.len(), root.display());
    let broken = broken_links(&root);
    assert!(broken.is_empty(), "{} broken link(s):\n{}", broken.len(), broken.join("\n"));
}

//! Turning a TOML parse error into a message naming the file, line, column and field path.

use std::fmt::Write as _;

use super::*;

pub(super) fn render_parse(
    origin: &str,
    location: Option<(usize, usize)>,
    field: Option<&str>,
    message: &str,
    excerpt: Option<&str>,
) -> String {
    let mut s = origin.to_string();
    if let Some((line, col)) = location {
        let _ = write!(s, ":{line}:{col}");
    }
    s.push_str(": ");
    if let Some(field) = field {
        let _ = write!(s, "{field}: ");
    }
    s.push_str(message.trim_end());
    if let Some(excerpt) = excerpt {
        s.push('\n');
        s.push_str(excerpt);
    }
    s
}

pub(super) fn parse_error(src: &str, origin: &str, e: &toml::de::Error) -> ConfigError {
    let span = e.span();
    let (location, excerpt) = match &span {
        Some(span) => {
            let (line, col, text) = line_of(src, span.start);
            let width = span
                .end
                .saturating_sub(span.start)
                .clamp(1, text.len().saturating_sub(col - 1).max(1));
            let gutter = line.to_string().len();
            let excerpt = format!(
                "{:>gutter$} | {text}\n{:>gutter$} | {}{}",
                line,
                "",
                " ".repeat(col - 1),
                "^".repeat(width)
            );
            (Some((line, col)), Some(excerpt))
        }
        None => (None, None),
    };
    let field = span.and_then(|span| field_at(src, span.start));
    ConfigError::Parse {
        origin: origin.to_string(),
        location,
        field,
        message: e.message().to_string(),
        excerpt,
    }
}

/// 1-based line and column (in chars) of byte offset `pos`, and that line's text.
pub(super) fn line_of(src: &str, pos: usize) -> (usize, usize, &str) {
    let pos = pos.min(src.len());
    let before = src.get(..pos).unwrap_or(src);
    let line = before.matches('\n').count() + 1;
    let start = before.rfind('\n').map_or(0, |i| i + 1);
    let end = src[start..].find('\n').map_or(src.len(), |i| start + i);
    let col = src.get(start..pos).map_or(1, |s| s.chars().count() + 1);
    (line, col, src[start..end].trim_end_matches('\r'))
}

/// The dotted path of the deepest key or value whose span contains byte `pos`.
pub(super) fn field_at(src: &str, pos: usize) -> Option<String> {
    let (doc, _errors) = toml::de::DeTable::parse_recoverable(src);
    let mut best: Option<Vec<String>> = None;
    let mut path = Vec::new();
    walk_table(doc.get_ref(), pos, &mut path, &mut best);
    best.map(|segments| {
        let mut s = String::new();
        for seg in segments {
            if !seg.starts_with('[') && !s.is_empty() {
                s.push('.');
            }
            s.push_str(&seg);
        }
        s
    })
}

pub(super) fn consider(path: &[String], best: &mut Option<Vec<String>>) {
    if best.as_ref().is_none_or(|b| path.len() > b.len()) {
        *best = Some(path.to_vec());
    }
}

pub(super) fn walk_table(
    t: &toml::de::DeTable<'_>,
    pos: usize,
    path: &mut Vec<String>,
    best: &mut Option<Vec<String>>,
) {
    for (k, v) in t.iter() {
        path.push(k.get_ref().to_string());
        if k.span().contains(&pos) || v.span().contains(&pos) {
            consider(path, best);
        }
        walk_value(v.get_ref(), pos, path, best);
        path.pop();
    }
}

pub(super) fn walk_value(
    v: &toml::de::DeValue<'_>,
    pos: usize,
    path: &mut Vec<String>,
    best: &mut Option<Vec<String>>,
) {
    match v {
        toml::de::DeValue::Table(t) => walk_table(t, pos, path, best),
        toml::de::DeValue::Array(a) => {
            for (i, item) in a.iter().enumerate() {
                path.push(format!("[{i}]"));
                if item.span().contains(&pos) {
                    consider(path, best);
                }
                walk_value(item.get_ref(), pos, path, best);
                path.pop();
            }
        }
        _ => {}
    }
}

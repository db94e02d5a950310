//! One way to report a TOML error: the parser's message, the real line and column when the
//! error points into the text, and at most [`MAX_QUOTED_CHARS`] characters of the offending
//! line (a file of one 200 MB line must not give a 200 MB message).

/// At most this many characters of the input are quoted in a message.
pub const MAX_QUOTED_CHARS: usize = 200;

/// `text` cut to at most `max` characters, with `…` when something was left out.
pub fn truncate_chars(text: &str, max: usize) -> String {
    match text.char_indices().nth(max) {
        None => text.to_string(),
        Some((end, _)) => format!("{}…", &text[..end]),
    }
}

/// The 1-based line and column (in characters) of byte `offset` of `text`.
pub fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let offset = floor_char_boundary(text, offset.min(text.len()));
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let column = text[line_start..offset].chars().count() + 1;
    (line, column)
}

fn floor_char_boundary(text: &str, mut i: usize) -> usize {
    while i > 0 && !text.is_char_boundary(i) {
        i -= 1;
    }
    i
}

/// A short excerpt of the line holding byte `offset`: up to 60 characters before it and the
/// rest up to [`MAX_QUOTED_CHARS`] in all, `…` marking what was cut.
fn excerpt(text: &str, offset: usize) -> String {
    let offset = floor_char_boundary(text, offset.min(text.len()));
    let line_start = text[..offset].rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[offset..].find('\n').map_or(text.len(), |i| offset + i);
    let line = text[line_start..line_end].trim_end_matches('\r');
    let column = text[line_start..offset].chars().count();
    const BEFORE: usize = 60;
    let skip = column.saturating_sub(BEFORE);
    let start = line.char_indices().nth(skip).map_or(line.len(), |(i, _)| i);
    let shown = truncate_chars(&line[start..], MAX_QUOTED_CHARS - 2);
    if skip > 0 {
        format!("…{shown}")
    } else {
        shown
    }
}

/// Whether `span` stands for the whole document rather than a place in it: it covers it, or
/// (as toml gives for a missing top-level field) it is empty at its start.
fn whole_document(span: &std::ops::Range<usize>, text: &str, message: &str) -> bool {
    span.start == 0
        && (span.end >= text.trim_end().len()
            || span.is_empty()
            || message.starts_with("missing field"))
}

/// The message for a TOML parse or shape error in `text`: `message` alone when the error has
/// no useful position (a missing field of the whole document), otherwise
/// `line L, column C: message: `excerpt``.
pub fn describe(error: &toml::de::Error, text: &str) -> String {
    let message = error.message().lines().next().unwrap_or("").trim();
    let message = truncate_chars(message, MAX_QUOTED_CHARS);
    match error.span() {
        // A span over the whole document says nothing about where (e.g. a missing top-level
        // field): no position, which would always read "line 1, column 1".
        Some(span) if !whole_document(&span, text, message.as_str()) => {
            let (line, column) = line_column(text, span.start);
            format!(
                "line {line}, column {column}: {message}: `{}`",
                excerpt(text, span.start)
            )
        }
        _ => message,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Doc {
        name: String,
        count: u32,
    }

    fn error_of(text: &str) -> String {
        let e = toml::from_str::<Doc>(text).unwrap_err();
        describe(&e, text)
    }

    #[test]
    fn a_missing_field_has_no_bogus_position() {
        let m = error_of("name = \"a\"\n");
        assert_eq!(m, "missing field `count`");
    }

    #[test]
    fn a_syntax_error_names_the_real_line_and_column() {
        let m = error_of("name = \"a\"\n\ncount = = 3\n");
        assert!(m.starts_with("line 3, column "), "{m}");
        assert!(m.contains("`count = = 3`"), "{m}");
        let m = error_of("name = \"a\"\ncount = \"x\"\n");
        assert!(m.starts_with("line 2, column 9"), "{m}");
    }

    #[test]
    fn a_huge_line_is_quoted_briefly() {
        let mut text = String::from("name = \"a\"\ncount = 3\nx = [");
        text.push_str(&"1, ".repeat(1_000_000));
        text.push_str("oops]");
        let m = error_of(&text);
        assert!(
            m.len() < 600,
            "{} bytes: {}",
            m.len(),
            &m[..600.min(m.len())]
        );
        assert!(m.starts_with("line 3, column "), "{m}");
    }

    #[test]
    fn truncation_respects_characters() {
        assert_eq!(truncate_chars("ééé", 2), "éé…");
        assert_eq!(truncate_chars("ab", 2), "ab");
        assert_eq!(line_column("a\nbé\nc", 6), (3, 1));
        assert_eq!(line_column("a\nbé\nc", 5), (2, 3));
    }
}

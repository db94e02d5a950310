//! One line of a CSV file split into its cells by `csv-core` (the `csv` crate's tokeniser):
//! RFC 4180 quoting, so a spreadsheet's `"s01_x","s01_y"` header or a quoted cell reads as
//! the bare text (SPEC §10, interchange with other tools).
//!
//! Line by line on purpose: every row of the captures CSV and of the journal is one line
//! (SPEC §10), so a stray quote in one damaged line (a torn append, a disk error) cannot
//! swallow the lines after it, and a session's repair can still set aside that line alone.

/// Splits lines into cells; holds the tokeniser and its buffers so that reading a large file
/// allocates once, not once per line.
pub struct LineSplitter {
    reader: csv_core::Reader,
    out: Vec<u8>,
    /// Where each cell ends in `out`.
    ends: Vec<usize>,
}

impl Default for LineSplitter {
    fn default() -> Self {
        Self::new()
    }
}

impl LineSplitter {
    pub fn new() -> LineSplitter {
        LineSplitter {
            reader: csv_core::Reader::new(),
            out: Vec::new(),
            ends: Vec::new(),
        }
    }

    /// The cells of `line` (one line, without its newline), unquoted and trimmed. A line
    /// without text gives one empty cell. A line ending (`\r`, `\n`) inside it that is not
    /// quoted separates cells as a comma does (no row of these files has one).
    pub fn split<'a>(&'a mut self, line: &'a str) -> Vec<&'a str> {
        // A line without quotes, line endings or a byte-order mark (every row magcal writes)
        // is its text cut at the commas: the tokeniser would give the same cells, at several
        // times the cost (the bulk of reading a large captures file).
        let bytes = line.as_bytes();
        if !bytes
            .iter()
            .any(|b| matches!(b, b'"' | b'\r' | b'\n' | 0xEF))
        {
            let mut cells = Vec::with_capacity(bytes.iter().filter(|&&b| b == b',').count() + 1);
            let mut start = 0;
            for (i, &b) in bytes.iter().enumerate() {
                if b == b',' {
                    // A comma is ASCII: both sides of it are on character boundaries.
                    cells.push(line[start..i].trim());
                    start = i + 1;
                }
            }
            cells.push(line[start..].trim());
            return cells;
        }
        self.reader.reset();
        self.ends.clear();
        // Unquoting only removes bytes: the cells never need more room than the line.
        self.out.clear();
        self.out.resize(line.len() + 1, 0);
        let mut input = line.as_bytes();
        let mut written = 0;
        loop {
            let (result, read, wrote) = self.reader.read_field(input, &mut self.out[written..]);
            input = &input[read..];
            written += wrote;
            match result {
                csv_core::ReadFieldResult::InputEmpty => {}
                csv_core::ReadFieldResult::OutputFull => {
                    let grown = self.out.len() * 2;
                    self.out.resize(grown, 0);
                }
                csv_core::ReadFieldResult::Field { record_end } => {
                    self.ends.push(written);
                    if record_end && input.is_empty() {
                        break;
                    }
                }
                csv_core::ReadFieldResult::End => break,
            }
        }
        if self.ends.is_empty() {
            self.ends.push(0);
        }
        let mut start = 0;
        let mut cells = Vec::with_capacity(self.ends.len());
        for &end in &self.ends {
            // Quotes are ASCII: removing them from UTF-8 text leaves UTF-8 text, cut only
            // where a quote or a comma was.
            let cell = std::str::from_utf8(&self.out[start..end]).unwrap_or("\u{fffd}");
            cells.push(cell.trim());
            start = end;
        }
        cells
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoted_and_bare_cells_read_as_their_text() {
        let mut s = LineSplitter::new();
        assert_eq!(s.split("kind, x_m ,n_frames"), ["kind", "x_m", "n_frames"]);
        assert_eq!(s.split(r#""kind","x_m","s01_x""#), ["kind", "x_m", "s01_x"]);
        assert_eq!(
            s.split(r#"pose,"a,b","say ""hi""",,"#),
            ["pose", "a,b", r#"say "hi""#, "", ""]
        );
        // A byte-order mark before a spreadsheet's header is not part of its first name.
        assert_eq!(s.split("\u{feff}\"kind\",t_s"), ["kind", "t_s"]);
        assert_eq!(s.split(""), [""]);
        assert_eq!(s.split("   "), [""]);
        assert_eq!(s.split("é,ü"), ["é", "ü"]);
    }

    /// The shortcut for lines without quotes gives the tokeniser's cells.
    #[test]
    fn plain_lines_split_as_the_tokeniser_splits_them() {
        let mut s = LineSplitter::new();
        for line in ["pose,0.1, -2e-3 ,,7,\t8\t", ",", "a", "é , ü,", "  ,  ,  "] {
            let fast = s
                .split(line)
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>();
            // The same line through the tokeniser (a quoted first cell forces it).
            let quoted = format!("\"\"{line}");
            let slow = s
                .split(&quoted)
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>();
            assert_eq!(fast, slow, "{line:?}");
        }
        // Line endings and a byte-order mark still go through the tokeniser.
        assert_eq!(s.split("a\rb,c"), ["a", "b", "c"]);
        assert_eq!(s.split("\u{feff}kind,t_s"), ["kind", "t_s"]);
    }

    #[test]
    fn an_unclosed_quote_ends_with_its_line() {
        let mut s = LineSplitter::new();
        assert_eq!(s.split(r#"pose,"1.5,2"#), ["pose", "1.5,2"]);
        // The next line is not part of it.
        assert_eq!(s.split("test,3"), ["test", "3"]);
    }
}

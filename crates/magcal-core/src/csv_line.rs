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
    pub fn split(&mut self, line: &str) -> Vec<&str> {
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

    #[test]
    fn an_unclosed_quote_ends_with_its_line() {
        let mut s = LineSplitter::new();
        assert_eq!(s.split(r#"pose,"1.5,2"#), ["pose", "1.5,2"]);
        // The next line is not part of it.
        assert_eq!(s.split("test,3"), ["test", "3"]);
    }
}

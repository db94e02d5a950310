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
    /// Cells of the last plain line: room for the next one (the rows of a file are alike).
    last_cell_count: usize,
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
            last_cell_count: 0,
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
        // Without an early exit the scan is a plain loop over the bytes (vectorised).
        let special = bytes.iter().fold(false, |any, b| {
            any | matches!(b, b'"' | b'\r' | b'\n' | 0xEF)
        });
        if !special {
            let mut cells = Vec::with_capacity(self.last_cell_count);
            let mut start = 0;
            for (i, &b) in bytes.iter().enumerate() {
                if b == b',' {
                    // A comma is ASCII: both sides of it are on character boundaries.
                    cells.push(trim_cell(&line[start..i]));
                    start = i + 1;
                }
            }
            cells.push(trim_cell(&line[start..]));
            self.last_cell_count = cells.len();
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

/// `cell.trim()`, without its search when the cell starts and ends with a visible ASCII
/// character (a number's text), which is never whitespace.
fn trim_cell(cell: &str) -> &str {
    match cell.as_bytes() {
        [first, .., last] if first.is_ascii_graphic() && last.is_ascii_graphic() => cell,
        [only] if only.is_ascii_graphic() => cell,
        _ => cell.trim(),
    }
}

/// The number a cell's text reads as, the same double and the same error as `str::parse`.
/// A plain decimal (`-36560.0500`: an optional minus, at most 15 digits, at most one point
/// with digits on both sides) is its digits as an integer divided by a power of ten: both are
/// exact doubles (below 2^53 and at most 10^15), so the one correctly rounded division gives
/// the correctly rounded value `str::parse` gives (its own fast path for such numbers).
/// Anything else goes through `str::parse`.
pub fn parse_f64(cell: &str) -> Result<f64, std::num::ParseFloatError> {
    const POW10: [f64; 16] = [
        1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
    ];
    let bytes = cell.as_bytes();
    let (negative, digits) = match bytes {
        [b'-', rest @ ..] => (true, rest),
        _ => (false, bytes),
    };
    if digits.is_empty() || digits.len() > 16 {
        return cell.parse();
    }
    let mut mantissa: u64 = 0;
    let mut point: Option<usize> = None;
    for (i, &b) in digits.iter().enumerate() {
        let digit = b.wrapping_sub(b'0');
        if digit < 10 {
            mantissa = mantissa * 10 + u64::from(digit);
        } else if b == b'.' && point.is_none() {
            point = Some(i);
        } else {
            return cell.parse();
        }
    }
    let count = digits.len() - usize::from(point.is_some());
    if count > 15 || point.is_some_and(|p| p == 0 || p + 1 == digits.len()) {
        return cell.parse();
    }
    let fraction_digits = point.map_or(0, |p| digits.len() - p - 1);
    let magnitude = mantissa as f64 / POW10[fraction_digits];
    Ok(if negative { -magnitude } else { magnitude })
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

    /// Cells that a number's text is cut to (trimmed or not) read as `str::trim` leaves them.
    #[test]
    fn trimming_a_cell_is_str_trim() {
        for cell in [
            "", "1", " ", "a", " 1", "1 ", "\t8\t", "1.5", "é", " é", "é ", "\u{a0}1",
        ] {
            assert_eq!(trim_cell(cell), cell.trim(), "{cell:?}");
        }
    }

    /// The plain-decimal path gives `str::parse`'s double to the bit, and its errors.
    #[test]
    fn parsing_a_number_is_str_parse() {
        let mut cells: Vec<String> = [
            "0",
            "-0",
            "-0.0",
            "36560.0500",
            "1.4521",
            "930.000",
            "100",
            "-2e-3",
            "1e308",
            "0.09925185578470638",
            "123456789012345",
            "1234567890123456",
            "0.123456789012345",
            "9007199254740993",
            "1.",
            ".5",
            "-",
            "",
            "+1.5",
            "1..2",
            "1.2.3",
            "nan",
            "inf",
            "-.5",
            "00012.50",
            "0.1",
            "0.3",
            "x",
            "1,5",
            " 1",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        // Decimals of every length the plain path takes, from a fixed sequence.
        let mut state: u64 = 0x9e37_79b9_7f4a_7c15;
        for _ in 0..20_000 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let digits = (state % 10u64.pow(15)).to_string();
            let cut = (state >> 50) as usize % (digits.len() + 1);
            let sign = if state & 1 == 0 { "" } else { "-" };
            cells.push(match cut {
                0 => format!("{sign}{digits}"),
                _ if cut == digits.len() => format!("{sign}0.{digits}"),
                _ => format!("{sign}{}.{}", &digits[..cut], &digits[cut..]),
            });
        }
        for cell in &cells {
            match (parse_f64(cell), cell.parse::<f64>()) {
                (Ok(a), Ok(b)) => assert_eq!(a.to_bits(), b.to_bits(), "{cell:?}"),
                (Err(a), Err(b)) => assert_eq!(a, b, "{cell:?}"),
                (a, b) => panic!("{cell:?}: {a:?} against {b:?}"),
            }
        }
    }

    #[test]
    fn an_unclosed_quote_ends_with_its_line() {
        let mut s = LineSplitter::new();
        assert_eq!(s.split(r#"pose,"1.5,2"#), ["pose", "1.5,2"]);
        // The next line is not part of it.
        assert_eq!(s.split("test,3"), ["test", "3"]);
    }
}

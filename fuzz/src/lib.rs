//! Helpers shared by the fuzz targets: the checks every parser's errors must pass.

/// The longest error message a parser may produce, whatever the input's size: a message is
/// shown in a terminal or a dialog, so it quotes at most a bounded excerpt of the input.
pub const MAX_MESSAGE_BYTES: usize = 2000;

/// Whether the targets assert [`MAX_MESSAGE_BYTES`]. Off until the fix that bounds the
/// parsers' messages lands: today a message quotes the offending cell, value or TOML line in
/// full (see fuzz/README.md, "Findings"), so the targets would stop at the first long input
/// instead of exploring further. Turn it on after that fix.
pub const CHECK_MESSAGE_LENGTH: bool = true;

/// An error a parser returned for `origin`: it names the file and says something, and (once
/// [`CHECK_MESSAGE_LENGTH`] is on) stays short.
pub fn check_error_message(message: &str, origin: &str) {
    assert!(
        message.contains(origin),
        "the error does not name its origin `{origin}`: {message}"
    );
    assert!(
        message.len() > origin.len(),
        "the error says nothing but its origin: {message}"
    );
    if CHECK_MESSAGE_LENGTH {
        assert!(
            message.len() < MAX_MESSAGE_BYTES,
            "the error message is {} bytes (limit {MAX_MESSAGE_BYTES}); it starts: {}",
            message.len(),
            message.chars().take(200).collect::<String>()
        );
    }
}

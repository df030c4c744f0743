//! Line-oriented reading for the text formats (XYZ, OFF, OBJ, PLY/PCD headers and ascii
//! bodies): 1-based line numbers for error messages, `\n` or `\r\n` endings, byte positions
//! so a binary body can follow a text header.

/// Splits a byte buffer into lines, tracking line numbers and byte offsets.
pub(crate) struct Lines<'a> {
    data: &'a [u8],
    pos: usize,
    line: usize,
}

impl<'a> Lines<'a> {
    /// Lines of `data` from its start.
    pub(crate) fn new(data: &'a [u8]) -> Self {
        Lines {
            data,
            pos: 0,
            line: 0,
        }
    }

    /// The next line (without its ending) and its 1-based number; `Err(line)` when the line is
    /// not valid UTF-8. `None` at the end of the data.
    pub(crate) fn next_line(&mut self) -> Option<Result<(usize, &'a str), usize>> {
        if self.pos >= self.data.len() {
            return None;
        }
        let rest = &self.data[self.pos..];
        let (raw, advance) = match memchr_newline(rest) {
            Some(i) => (&rest[..i], i + 1),
            None => (rest, rest.len()),
        };
        self.pos += advance;
        self.line += 1;
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        Some(
            std::str::from_utf8(raw)
                .map(|s| (self.line, s))
                .map_err(|_| self.line),
        )
    }

    /// The next line that is neither blank nor (after stripping a `comment` suffix) empty,
    /// with the comment removed and surrounding whitespace trimmed.
    pub(crate) fn next_content(&mut self, comment: u8) -> Option<Result<(usize, &'a str), usize>> {
        loop {
            match self.next_line()? {
                Err(l) => return Some(Err(l)),
                Ok((n, s)) => {
                    let s = strip_comment(s, comment).trim();
                    if !s.is_empty() {
                        return Some(Ok((n, s)));
                    }
                }
            }
        }
    }

    /// Byte offset of the next unread line.
    pub(crate) fn byte_pos(&self) -> usize {
        self.pos
    }

    /// Number of the last line returned (0 before the first).
    pub(crate) fn line_no(&self) -> usize {
        self.line
    }

    /// Bytes not yet read.
    pub(crate) fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }
}

fn memchr_newline(b: &[u8]) -> Option<usize> {
    b.iter().position(|&c| c == b'\n')
}

/// `s` up to (not including) the first `comment` character.
pub(crate) fn strip_comment(s: &str, comment: u8) -> &str {
    match s.as_bytes().iter().position(|&c| c == comment) {
        Some(i) => &s[..i],
        None => s,
    }
}

/// An upper bound on how many more records a text body can hold: every record needs at least
/// `min_bytes` bytes (e.g. 2 for a one-token line). Used to cap preallocation when a header
/// declares an absurd count.
pub(crate) fn max_records(remaining_bytes: usize, min_bytes: usize) -> usize {
    remaining_bytes / min_bytes.max(1) + 1
}

/// A short, printable excerpt of a token for error messages.
pub(crate) fn show(tok: &str) -> String {
    let t: String = tok.chars().take(40).collect();
    if t.len() < tok.len() {
        format!("{t:?}…")
    } else {
        format!("{t:?}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_numbers_comments_and_crlf() {
        let mut l = Lines::new(b"a b\r\n\n# only comment\n  c # tail\nd");
        assert_eq!(l.next_content(b'#'), Some(Ok((1, "a b"))));
        assert_eq!(l.next_content(b'#'), Some(Ok((4, "c"))));
        assert_eq!(l.byte_pos(), 32);
        assert_eq!(l.next_content(b'#'), Some(Ok((5, "d"))));
        assert_eq!(l.next_content(b'#'), None);
        let mut bad = Lines::new(b"ok\n\xff\xfe\n");
        assert!(bad.next_line().unwrap().is_ok());
        assert_eq!(bad.next_line(), Some(Err(2)));
    }
}

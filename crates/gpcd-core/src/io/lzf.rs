//! LZF decompression (the liblzf format PCD's `binary_compressed` uses).
//!
//! A stream of chunks, each starting with a control byte `c`:
//! - `c < 32`: a literal run, the next `c + 1` bytes are copied;
//! - otherwise a back-reference: length `c >> 5` (7 means "7 + next byte"), plus 2; offset
//!   `((c & 31) << 8) + next byte + 1` bytes back into the output. Copies may overlap.

/// The largest output one input byte can produce: a 3-byte back-reference copies at most
/// 7 + 255 + 2 = 264 bytes.
pub const MAX_RATIO: usize = 88;

/// Decompresses `input` into exactly `out_len` bytes; the error names the input byte offset
/// where the stream went wrong.
pub fn decompress(input: &[u8], out_len: usize) -> Result<Vec<u8>, String> {
    if out_len > input.len().saturating_mul(MAX_RATIO) {
        return Err(format!(
            "{out_len} bytes cannot come from {} compressed bytes",
            input.len()
        ));
    }
    let mut out: Vec<u8> = Vec::with_capacity(out_len);
    let mut ip = 0usize;
    while ip < input.len() {
        let start = ip;
        let ctrl = input[ip] as usize;
        ip += 1;
        if ctrl < 32 {
            let n = ctrl + 1;
            let lit = input.get(ip..ip + n).ok_or_else(|| {
                format!("byte {start}: literal run of {n} past the end of the data")
            })?;
            if out.len() + n > out_len {
                return Err(format!(
                    "byte {start}: output exceeds the declared {out_len} bytes"
                ));
            }
            out.extend_from_slice(lit);
            ip += n;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                len += *input
                    .get(ip)
                    .ok_or_else(|| format!("byte {start}: back-reference cut off"))?
                    as usize;
                ip += 1;
            }
            len += 2;
            let lo = *input
                .get(ip)
                .ok_or_else(|| format!("byte {start}: back-reference cut off"))?
                as usize;
            ip += 1;
            let dist = ((ctrl & 0x1f) << 8) + lo + 1;
            if dist > out.len() {
                return Err(format!(
                    "byte {start}: back-reference {dist} bytes back with only {} decoded",
                    out.len()
                ));
            }
            if out.len() + len > out_len {
                return Err(format!(
                    "byte {start}: output exceeds the declared {out_len} bytes"
                ));
            }
            let from = out.len() - dist;
            if dist >= len {
                out.extend_from_within(from..from + len);
            } else {
                // Overlapping copy: byte by byte repeats the pattern.
                for k in 0..len {
                    let b = out[from + k];
                    out.push(b);
                }
            }
        }
    }
    if out.len() != out_len {
        return Err(format!(
            "decompressed {} bytes, header declares {out_len}",
            out.len()
        ));
    }
    Ok(out)
}

/// A simple LZF compressor (greedy, hash of 3 bytes). Used by tests to make
/// `binary_compressed` fixtures; the output is valid liblzf input.
#[cfg(test)]
pub fn compress(input: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut table = vec![usize::MAX; 1 << 14];
    let mut lit: Vec<u8> = Vec::new();
    let flush = |lit: &mut Vec<u8>, out: &mut Vec<u8>| {
        for chunk in lit.chunks(32) {
            out.push((chunk.len() - 1) as u8);
            out.extend_from_slice(chunk);
        }
        lit.clear();
    };
    let mut i = 0;
    while i < input.len() {
        let mut best = None;
        if i + 2 < input.len() {
            let h =
                ((input[i] as usize) << 6 ^ (input[i + 1] as usize) << 3 ^ input[i + 2] as usize)
                    & ((1 << 14) - 1);
            let cand = table[h];
            table[h] = i;
            if cand != usize::MAX && i - cand <= 8192 && input[cand..cand + 3] == input[i..i + 3] {
                let max = (input.len() - i).min(264);
                let mut l = 3;
                while l < max && input[cand + l] == input[i + l] {
                    l += 1;
                }
                best = Some((i - cand, l));
            }
        }
        match best {
            Some((dist, len)) => {
                flush(&mut lit, &mut out);
                let (d, l) = (dist - 1, len - 2);
                if l < 7 {
                    out.push(((l << 5) | (d >> 8)) as u8);
                } else {
                    out.push(((7 << 5) | (d >> 8)) as u8);
                    out.push((l - 7) as u8);
                }
                out.push((d & 0xff) as u8);
                i += len;
            }
            None => {
                lit.push(input[i]);
                i += 1;
            }
        }
    }
    flush(&mut lit, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_encoded_stream() {
        // "abc" as a literal, then a 9-byte overlapping back-reference 3 back ("abcabcabc"),
        // then a long back-reference (7 + 3 + 2 = 12 bytes) 1 back, then literal "!".
        let stream = [2, b'a', b'b', b'c', 7 << 5, 0, 2, 7 << 5, 3, 0, 0, b'!'];
        let out = decompress(&stream, 3 + 9 + 12 + 1).unwrap();
        assert_eq!(&out[..12], b"abcabcabcabc");
        assert_eq!(&out[12..24], b"cccccccccccc");
        assert_eq!(out[24], b'!');
    }

    #[test]
    fn corrupt_streams_are_errors_not_panics() {
        assert!(
            decompress(&[5, 1, 2], 6)
                .unwrap_err()
                .contains("past the end")
        );
        assert!(
            decompress(&[0, 1, 0x20, 5], 4)
                .unwrap_err()
                .contains("back")
        );
        assert!(decompress(&[0, 1], 2).unwrap_err().contains("declares 2"));
        assert!(decompress(&[1, 1, 2], 1).unwrap_err().contains("exceeds"));
        assert!(
            decompress(&[0, 1], 1 << 40)
                .unwrap_err()
                .contains("cannot come")
        );
        assert!(
            decompress(&[0, 1, 0xe0], 10)
                .unwrap_err()
                .contains("cut off")
        );
    }

    #[test]
    fn compress_decompress_round_trip() {
        let mut data = Vec::new();
        let mut x = 12345u32;
        for i in 0..20000u32 {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12345);
            // Mix of repeats and noise.
            data.push(if i % 7 < 4 {
                (i % 13) as u8
            } else {
                (x >> 24) as u8
            });
        }
        let c = compress(&data);
        assert!(c.len() < data.len());
        assert_eq!(decompress(&c, data.len()).unwrap(), data);
        assert_eq!(decompress(&compress(b""), 0).unwrap(), b"");
    }
}

//! Allocations whose size comes from a file or frame header.
//!
//! Every decoder first bounds a header's count by the bytes that follow it (a constant
//! factor of the input's size); these helpers then allocate with `try_reserve_exact`, so a
//! request the allocator refuses (a host short of memory, or a bound that still admits more
//! than fits) is a decode error naming the header field instead of an abort.

/// An empty `Vec` with room for `n` values of `T`; `what` names the header field `n` comes
/// from. The error reads "`what`: cannot allocate `n` × `size` bytes (…)".
pub fn vec_for<T>(n: usize, what: &str) -> Result<Vec<T>, String> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|e| {
        format!(
            "{what}: cannot allocate {n} × {} bytes ({e})",
            std::mem::size_of::<T>()
        )
    })?;
    Ok(v)
}

/// `n` zero bytes, to read a header-sized record or padding into.
pub fn zeroed(n: usize, what: &str) -> Result<Vec<u8>, String> {
    let mut v = vec_for(n, what)?;
    v.resize(n, 0);
    Ok(v)
}

/// An owned copy of `bytes` (a payload whose length a header declared).
pub fn copy(bytes: &[u8], what: &str) -> Result<Vec<u8>, String> {
    let mut v = vec_for(bytes.len(), what)?;
    v.extend_from_slice(bytes);
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refused_allocations_are_errors_naming_the_field() {
        let e = vec_for::<f64>(usize::MAX / 4, "POINTS").unwrap_err();
        assert!(e.starts_with("POINTS: cannot allocate"), "{e}");
        assert!(zeroed(usize::MAX, "VLR padding").is_err());
        let v: Vec<u32> = vec_for(5, "n").unwrap();
        assert!(v.is_empty() && v.capacity() == 5);
        assert_eq!(zeroed(3, "n").unwrap(), vec![0; 3]);
        assert_eq!(copy(b"abc", "n").unwrap(), b"abc");
    }
}

//! The checksum of shard files: XXH64 with seed 0 (detects corruption, not tampering).

/// XXH64 (seed 0) of `data`.
pub fn checksum64(data: &[u8]) -> u64 {
    xxhash_rust::xxh64::xxh64(data, 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// XXH64's published check values, and a changed byte or length changing the checksum.
    #[test]
    fn is_xxh64() {
        assert_eq!(checksum64(b""), 0xef46_db37_51d8_e999);
        assert_eq!(checksum64(b"abc"), 0x44bc_2cf5_ad77_0999);
        assert_ne!(checksum64(&[0]), checksum64(&[0, 0]));
        assert_ne!(checksum64(b"abd"), checksum64(b"abc"));
    }
}

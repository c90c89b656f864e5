//! The two checksums the learner's formats use: XXH64 (the trajectory-chunk trailer: fast, 64
//! bits; from `xxhash-rust`, as the checkpoints' checksum) and CRC-32C with TensorFlow's masking
//! (the framing of TensorBoard's tfrecord event files, hand-written: one small table).

/// XXH64 of `data` with `seed` (Yann Collet's xxHash, 64-bit variant).
pub use xxhash_rust::xxh64::xxh64;

const CRC32C_POLY: u32 = 0x82F6_3B78;

const CRC32C_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { (c >> 1) ^ CRC32C_POLY } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

/// CRC-32C (Castagnoli) of `data`.
pub fn crc32c(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c = CRC32C_TABLE[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

/// TensorFlow's masked CRC-32C (tfrecord framing): rotate right by 15, add a constant.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xA282_EAD8)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference digests from the `xxhash` Python package (the C library).
    #[test]
    fn xxh64_matches_reference_vectors() {
        assert_eq!(xxh64(b"", 0), 0xef46_db37_51d8_e999);
        assert_eq!(xxh64(b"a", 0), 0xd24e_c4f1_a98c_6e5b);
        assert_eq!(xxh64(b"abc", 0), 0x44bc_2cf5_ad77_0999);
        assert_eq!(xxh64(b"cogmap chunk checksum test vector, more than 32 bytes long!", 0), 0xb975_f204_6aa3_951b);
    }

    /// The check value of CRC-32C and the iSCSI test vector of RFC 3720 (32 zero bytes).
    #[test]
    fn crc32c_matches_reference_vectors() {
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        let c = crc32c(b"123456789");
        assert_eq!(masked_crc32c(b"123456789"), c.rotate_right(15).wrapping_add(0xa282_ead8));
    }
}

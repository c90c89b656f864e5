//! TensorFlow's masked CRC-32C, the checksum of tfrecord framing (TensorBoard's event files).

/// CRC-32C (Castagnoli), as `crc`'s catalogue names it.
const CRC32C: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

/// TensorFlow's masked CRC-32C: the CRC rotated right by 15 plus a constant, so that a CRC stored
/// inside checksummed data does not checksum to a fixed value.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    CRC32C.checksum(data).rotate_right(15).wrapping_add(0xA282_EAD8)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The check value of CRC-32C, the iSCSI test vector of RFC 3720 (32 zero bytes), and the
    /// masked CRC of a tfrecord length field as TensorFlow writes it.
    #[test]
    fn matches_reference_vectors() {
        assert_eq!(CRC32C.checksum(b"123456789"), 0xE306_9283);
        assert_eq!(CRC32C.checksum(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(masked_crc32c(b"123456789"), 0xE306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8));
        assert_eq!(masked_crc32c(&24u64.to_le_bytes()), 0x224b_7fa3);
    }
}

//! A fast 64-bit checksum of shard files (xxHash64-style rounds over 4 lanes; detects corruption,
//! not tampering).

const P1: u64 = 0x9E37_79B1_85EB_CA87;
const P2: u64 = 0xC2B2_AE3D_27D4_EB4F;
const P3: u64 = 0x1656_67B1_9E37_79F9;
const P4: u64 = 0x85EB_CA77_C2B2_AE63;

#[inline]
fn round(acc: u64, word: u64) -> u64 {
    acc.wrapping_add(word.wrapping_mul(P2)).rotate_left(31).wrapping_mul(P1)
}

#[inline]
fn word(b: &[u8]) -> u64 {
    let mut w = [0u8; 8];
    w[..b.len().min(8)].copy_from_slice(&b[..b.len().min(8)]);
    u64::from_le_bytes(w)
}

/// The checksum of a byte string: 4 independent lanes of 8-byte rounds, the tail bytes, the length,
/// and a final avalanche. Any changed, added or removed byte changes it (with overwhelming odds).
pub fn checksum64(data: &[u8]) -> u64 {
    let mut lanes = [P1.wrapping_add(P2), P2, 0, 0u64.wrapping_sub(P1)];
    let mut blocks = data.chunks_exact(32);
    for block in &mut blocks {
        for (lane, w) in lanes.iter_mut().zip(block.chunks_exact(8)) {
            *lane = round(*lane, word(w));
        }
    }
    let mut h = lanes[0]
        .rotate_left(1)
        .wrapping_add(lanes[1].rotate_left(7))
        .wrapping_add(lanes[2].rotate_left(12))
        .wrapping_add(lanes[3].rotate_left(18));
    for lane in lanes {
        h = (h ^ round(0, lane)).wrapping_mul(P1).wrapping_add(P4);
    }
    h = h.wrapping_add(data.len() as u64);
    for w in blocks.remainder().chunks(8) {
        h = (h ^ round(0, word(w) ^ (w.len() as u64) << 59)).rotate_left(27).wrapping_mul(P1).wrapping_add(P4);
    }
    h ^= h >> 33;
    h = h.wrapping_mul(P2);
    h ^= h >> 29;
    h = h.wrapping_mul(P3);
    h ^ (h >> 32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_single_byte_change_and_length_change_is_detected() {
        let data: Vec<u8> = (0..301u32).map(|i| (i * 7 % 251) as u8).collect();
        let base = checksum64(&data);
        assert_eq!(base, checksum64(&data.clone()));
        let mut seen = std::collections::HashSet::new();
        seen.insert(base);
        for i in 0..data.len() {
            for flip in [1u8, 0x80] {
                let mut d = data.clone();
                d[i] ^= flip;
                assert!(seen.insert(checksum64(&d)), "collision flipping byte {i} by {flip}");
            }
        }
        for len in 0..data.len() {
            assert!(seen.insert(checksum64(&data[..len])), "collision at prefix {len}");
        }
        // trailing zeros matter
        let mut z = data.clone();
        z.push(0);
        assert_ne!(checksum64(&z), base);
        assert_ne!(checksum64(&[0]), checksum64(&[]));
        assert_ne!(checksum64(&[0]), checksum64(&[0, 0]));
    }
}

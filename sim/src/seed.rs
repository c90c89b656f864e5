//! Seed derivation with SplitMix64 (Steele, Lea and Flood; Vigna's constants): every seeded
//! generator in cogmap starts from a seed derived here, so that derived seeds are independent of
//! each other and the same base seed always gives the same ones.

/// SplitMix64's increment: 2^64 divided by the golden ratio, odd.
pub const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output function (Stafford's Mix13): a bijection of 64 bits in which every input bit
/// affects every output bit.
pub const fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The first output of SplitMix64 seeded with `x`.
pub const fn splitmix64(x: u64) -> u64 {
    mix64(x.wrapping_add(GOLDEN_GAMMA))
}

/// The seed of stream `i` of `seed`: `mix64(seed ^ (i + 1) * GOLDEN_GAMMA)`, distinct for every
/// `i` of one seed.
pub const fn stream(seed: u64, i: u64) -> u64 {
    mix64(seed ^ i.wrapping_add(1).wrapping_mul(GOLDEN_GAMMA))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The first outputs of the reference `splitmix64.c` seeded with 1234567.
    #[test]
    fn splitmix64_matches_the_reference_generator() {
        assert_eq!(splitmix64(1_234_567), 6_457_827_717_110_365_317);
        assert_eq!(splitmix64(1_234_567u64.wrapping_add(GOLDEN_GAMMA)), 3_203_168_211_198_807_973);
        assert_eq!(splitmix64(0), 0xe220_a839_7b1d_cdaf);
    }

    #[test]
    fn streams_are_pinned_and_distinct() {
        assert_eq!(
            [stream(42, 0), stream(42, 1), stream(42, 2)],
            [0xbdd7_3226_2feb_6e95, 0xd963_9a00_6c85_adb0, 0x5fd3_0d2f_cbef_75e3]
        );
        assert_eq!(stream(7, 1000), 0x0d40_234e_cb0b_7f56);
        let seeds: std::collections::BTreeSet<u64> = (0..1000).map(|i| stream(3, i)).collect();
        assert_eq!(seeds.len(), 1000);
    }

    #[test]
    fn mix64_is_a_bijection_on_a_sample() {
        let outs: std::collections::BTreeSet<u64> = (0..4096u64).map(|x| mix64(x << 52)).collect();
        assert_eq!(outs.len(), 4096);
        assert_eq!(mix64(0), 0);
    }
}

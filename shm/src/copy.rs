//! Large copies into memory that another core reads next: trajectory chunks and weights in
//! shared memory, the learner intake's pooled buffers, the env-server's observation responses.
//!
//! Such a copy writes cache lines that the other core last read, so every line costs a
//! read-for-ownership that has to invalidate the other core's copy. On the reference host (two
//! vCPUs of a VM on AMD EPYC) that is cheap for a while and then 5x dearer for seconds on end,
//! whatever the process does: a plain C ring of 1 MiB slots between two processes moves 28 GB/s or
//! 5 GB/s depending on when it runs. Non-temporal ("streaming") stores skip the ownership request
//! and write whole lines to memory; they hold 10-13 GB/s in both states, below cached stores in the
//! good one. [`HandoffCopier`] therefore times both kinds and uses the faster one per size class,
//! trying the other one again every [`EXPLORE_EVERY`] copies so that it follows the host.
//!
//! Setting `COGMAP_HANDOFF` to `cached` or `streaming` fixes the kind instead, for comparisons.
//!
//! Streaming stores are SSE2, which every x86-64 processor has, so no feature detection is needed;
//! elsewhere every copy is a plain one.

use std::mem::MaybeUninit;
use std::time::Instant;

/// Environment variable that fixes the copy kind (`cached` or `streaming`; anything else adapts).
pub const KIND_ENV: &str = "COGMAP_HANDOFF";

/// Copies below this many bytes stay in the caches and always use plain stores.
pub const MIN_STREAMING_BYTES: usize = 64 << 10;
/// Every this many copies of a size class, the kind that is not in use is timed again.
pub const EXPLORE_EVERY: u64 = 64;
/// Weight of the newest timing in a kind's running mean.
const ALPHA: f64 = 0.3;
/// A timing counts as at most this many times the running mean (a copy the scheduler interrupted
/// must not flip the choice).
const CLIP: f64 = 3.0;
/// Streaming must be this much faster to be chosen: a cached copy also leaves the data in the
/// caches, which the reader and the next copy may profit from, and a near tie flips on noise.
const MARGIN: f64 = 1.25;
/// Parts of a [`Parts`] copy up to this many bytes (headers, single fields) use plain stores.
const SMALL_PART: usize = 256;
/// Size classes by powers of two from [`MIN_STREAMING_BYTES`]; the last one holds every larger size.
const CLASSES: usize = 8;

/// How a copy writes its destination.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CopyKind {
    /// Ordinary stores through the caches (`memcpy`).
    Cached,
    /// Non-temporal stores that bypass the caches (on x86-64; a plain copy elsewhere).
    Streaming,
}

impl CopyKind {
    fn index(self) -> usize {
        match self {
            CopyKind::Cached => 0,
            CopyKind::Streaming => 1,
        }
    }

    fn other(self) -> CopyKind {
        match self {
            CopyKind::Cached => CopyKind::Streaming,
            CopyKind::Streaming => CopyKind::Cached,
        }
    }
}

/// Running timings of one size class.
#[derive(Clone, Copy, Debug, Default)]
struct Class {
    /// Mean nanoseconds per byte of each kind, once timed.
    ns_per_byte: [Option<f64>; 2],
    copies: u64,
}

/// Picks the copy kind per size class from the timings it is given (the decision part of
/// [`HandoffCopier`], separate so that it is tested without a clock).
#[derive(Clone, Debug, Default)]
pub struct KindChooser {
    classes: [Class; CLASSES],
}

fn class_of(len: usize) -> Option<usize> {
    if len < MIN_STREAMING_BYTES {
        return None;
    }
    let steps = (len / MIN_STREAMING_BYTES).ilog2() as usize;
    Some(steps.min(CLASSES - 1))
}

impl KindChooser {
    /// The kind to use for a copy of `len` bytes.
    pub fn choose(&self, len: usize) -> CopyKind {
        if !cfg!(target_arch = "x86_64") {
            return CopyKind::Cached;
        }
        let Some(c) = class_of(len) else { return CopyKind::Cached };
        let class = &self.classes[c];
        match class.ns_per_byte {
            [None, _] => CopyKind::Cached,
            [_, None] => CopyKind::Streaming,
            [Some(cached), Some(streaming)] => {
                let best = if streaming * MARGIN < cached { CopyKind::Streaming } else { CopyKind::Cached };
                if class.copies % EXPLORE_EVERY == EXPLORE_EVERY - 1 { best.other() } else { best }
            }
        }
    }

    /// Records that a copy of `len` bytes of `kind` took `nanos`.
    pub fn record(&mut self, kind: CopyKind, len: usize, nanos: u64) {
        let Some(c) = class_of(len) else { return };
        let class = &mut self.classes[c];
        let sample = nanos as f64 / len as f64;
        let mean = &mut class.ns_per_byte[kind.index()];
        *mean = Some(mean.map_or(sample, |m| m + ALPHA * (sample.min(CLIP * m) - m)));
        class.copies += 1;
    }
}

/// Copies into hand-off memory with whichever kind of store is faster on this host right now.
#[derive(Clone, Debug, Default)]
pub struct HandoffCopier {
    chooser: KindChooser,
    fixed: Option<CopyKind>,
    streamed: u64,
    timed: u64,
}

impl HandoffCopier {
    /// A copier that has timed nothing yet, or one of a fixed kind if [`KIND_ENV`] says so.
    pub fn new() -> HandoffCopier {
        let fixed = match std::env::var(KIND_ENV).as_deref() {
            Ok("cached") => Some(CopyKind::Cached),
            Ok("streaming") => Some(CopyKind::Streaming),
            Ok("" | "adaptive") | Err(_) => None,
            Ok(other) => {
                tracing::warn!("{KIND_ENV}={other:?} is neither cached nor streaming; timing both");
                None
            }
        };
        HandoffCopier { fixed, ..HandoffCopier::default() }
    }

    /// Copies `src` into `dst`, initialising all of it.
    ///
    /// # Panics
    /// If the two lengths differ (as `copy_from_slice` does).
    pub fn copy(&mut self, dst: &mut [MaybeUninit<u8>], src: &[u8]) {
        self.parts(src.len()).copy(dst, src);
    }

    /// Starts a copy of `total` bytes written in several parts (a response written field by
    /// field), decided and timed as one copy of that size. Below [`MIN_STREAMING_BYTES`] it is a
    /// plain, untimed copy whatever the kind.
    pub fn parts(&mut self, total: usize) -> Parts<'_> {
        let (kind, start) = match class_of(total) {
            None => (CopyKind::Cached, None),
            Some(_) => (self.fixed.unwrap_or_else(|| self.chooser.choose(total)), Some(Instant::now())),
        };
        Parts { copier: self, kind, total, start }
    }

    fn recorded(&mut self, kind: CopyKind, len: usize, nanos: u64) {
        self.chooser.record(kind, len, nanos);
        self.timed += 1;
        if kind == CopyKind::Streaming {
            self.streamed += 1;
        }
    }

    /// The share of timed copies (those of at least [`MIN_STREAMING_BYTES`]) that streamed, for
    /// reports; 0 before the first.
    pub fn streamed_share(&self) -> f64 {
        if self.timed == 0 { 0.0 } else { self.streamed as f64 / self.timed as f64 }
    }
}

fn nanos_since(start: Instant) -> u64 {
    u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX)
}

/// A copy in parts (see [`HandoffCopier::parts`]). It must be finished (or dropped) before the
/// memory is handed to the other side: that orders streaming stores before later stores.
pub struct Parts<'a> {
    copier: &'a mut HandoffCopier,
    kind: CopyKind,
    total: usize,
    start: Option<Instant>,
}

impl std::fmt::Debug for Parts<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Parts").field("kind", &self.kind).field("total", &self.total).finish()
    }
}

impl Parts<'_> {
    /// Copies one part.
    ///
    /// # Panics
    /// If the two lengths differ.
    pub fn copy(&mut self, dst: &mut [MaybeUninit<u8>], src: &[u8]) {
        assert_eq!(dst.len(), src.len(), "a hand-off copy needs equal lengths");
        if self.kind == CopyKind::Streaming && src.len() > SMALL_PART {
            stream_unfenced(dst, src);
        } else {
            dst.write_copy_of_slice(src);
        }
    }

    /// Makes every part visible to other cores (before the stores that follow) and records the
    /// copy's time; the same as dropping it, said where it matters.
    pub fn finish(self) {}
}

impl Drop for Parts<'_> {
    fn drop(&mut self) {
        if self.kind == CopyKind::Streaming {
            fence();
        }
        if let Some(start) = self.start {
            let nanos = nanos_since(start);
            self.copier.recorded(self.kind, self.total, nanos);
        }
    }
}

/// Copies `src` into `dst` (equal lengths) with stores of `kind`.
///
/// # Panics
/// If the two lengths differ.
pub fn copy_with(kind: CopyKind, dst: &mut [MaybeUninit<u8>], src: &[u8]) {
    assert_eq!(dst.len(), src.len(), "a hand-off copy needs equal lengths");
    match kind {
        CopyKind::Cached => {
            dst.write_copy_of_slice(src);
        }
        CopyKind::Streaming => {
            stream_unfenced(dst, src);
            fence();
        }
    }
}

/// Streams `src` into `dst` (equal lengths); the stores are not ordered until a [`fence`].
#[cfg(target_arch = "x86_64")]
fn stream_unfenced(dst: &mut [MaybeUninit<u8>], src: &[u8]) {
    use std::arch::x86_64::{__m128i, _mm_loadu_si128, _mm_stream_si128};
    let len = src.len();
    // plain stores up to the first cache-line boundary, whole lines streamed, plain stores after
    let head = dst.as_ptr().align_offset(64).min(len);
    let body_end = head + (len - head) / 64 * 64;
    dst[..head].write_copy_of_slice(&src[..head]);
    let d = dst.as_mut_ptr().cast::<u8>();
    let s = src.as_ptr();
    let mut i = head;
    while i < body_end {
        // SAFETY: i + 64 <= body_end <= len, so the 64 bytes read from `src` and written to `dst`
        // are inside both slices; `d + i` is 64-byte aligned (i starts at the alignment offset and
        // moves in steps of 64), as the streaming store needs 16; SSE2 is part of x86-64.
        unsafe {
            let a = _mm_loadu_si128(s.add(i).cast::<__m128i>());
            let b = _mm_loadu_si128(s.add(i + 16).cast::<__m128i>());
            let c = _mm_loadu_si128(s.add(i + 32).cast::<__m128i>());
            let e = _mm_loadu_si128(s.add(i + 48).cast::<__m128i>());
            _mm_stream_si128(d.add(i).cast::<__m128i>(), a);
            _mm_stream_si128(d.add(i + 16).cast::<__m128i>(), b);
            _mm_stream_si128(d.add(i + 32).cast::<__m128i>(), c);
            _mm_stream_si128(d.add(i + 48).cast::<__m128i>(), e);
        }
        i += 64;
    }
    dst[body_end..].write_copy_of_slice(&src[body_end..]);
}

/// Orders earlier streaming stores before later stores: they are weakly ordered, and the store
/// that publishes the buffer to the other core must not overtake them.
#[cfg(target_arch = "x86_64")]
fn fence() {
    // SAFETY: SSE2 is part of x86-64.
    unsafe { std::arch::x86_64::_mm_sfence() };
}

#[cfg(not(target_arch = "x86_64"))]
fn stream_unfenced(dst: &mut [MaybeUninit<u8>], src: &[u8]) {
    dst.write_copy_of_slice(src);
}

#[cfg(not(target_arch = "x86_64"))]
fn fence() {}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn pattern(len: usize, seed: u8) -> Vec<u8> {
        (0..len).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)).collect()
    }

    #[test]
    fn both_kinds_copy_every_byte_at_any_alignment_and_length() {
        let src = pattern(300_000, 7);
        let fill = MaybeUninit::new(0xAAu8);
        // SAFETY (of every `assume_init` below): all of `dst` starts initialised and the copies
        // write initialised bytes only.
        let bytes = |d: &[MaybeUninit<u8>]| d.iter().map(|b| unsafe { b.assume_init() }).collect::<Vec<u8>>();
        for kind in [CopyKind::Cached, CopyKind::Streaming] {
            for (offset, len) in [(0, 0), (1, 1), (3, 63), (5, 64), (17, 65), (63, 1000), (0, 4096), (9, 262_145)] {
                let mut dst = vec![fill; 300_200];
                let s = &src[offset..offset + len];
                copy_with(kind, &mut dst[offset + 1..offset + 1 + len], s);
                let got = bytes(&dst);
                assert_eq!(&got[offset + 1..offset + 1 + len], s, "{kind:?} offset {offset} len {len}");
                assert!(got[..offset + 1].iter().all(|&b| b == 0xAA), "{kind:?} wrote before the range");
                assert!(got[offset + 1 + len..].iter().all(|&b| b == 0xAA), "{kind:?} wrote past the range");
            }
        }
    }

    #[test]
    fn the_copier_copies_small_and_large_payloads() {
        let mut copier = HandoffCopier::new();
        for len in [0, 10, MIN_STREAMING_BYTES - 1, MIN_STREAMING_BYTES, 3 * MIN_STREAMING_BYTES + 5] {
            for round in 0..3u8 {
                let src = pattern(len, round);
                let mut dst = Vec::with_capacity(len);
                copier.copy(&mut dst.spare_capacity_mut()[..len], &src);
                // SAFETY: `copy` initialised the first `len` bytes.
                unsafe { dst.set_len(len) };
                assert_eq!(dst, src);
            }
        }
    }

    #[test]
    fn a_copy_in_parts_writes_every_part_and_counts_as_one_copy() {
        let mut copier = HandoffCopier::new();
        let src = pattern(3 * MIN_STREAMING_BYTES, 3);
        // a field, a large part, a small part, a large part: the same bytes for either kind
        let cuts = [0, 4, 100_000, 100_010, src.len()];
        for _ in 0..4 {
            let mut dst = Vec::with_capacity(src.len());
            let mut parts = copier.parts(src.len());
            let out = &mut dst.spare_capacity_mut()[..src.len()];
            for w in cuts.windows(2) {
                parts.copy(&mut out[w[0]..w[1]], &src[w[0]..w[1]]);
            }
            parts.finish();
            // SAFETY: the parts initialised every byte.
            unsafe { dst.set_len(src.len()) };
            assert_eq!(dst, src);
        }
        assert_eq!(copier.timed, 4);
        if cfg!(target_arch = "x86_64") && std::env::var_os(KIND_ENV).is_none() {
            assert!(copier.streamed >= 1, "the first two copies try both kinds");
        }
    }

    #[test]
    fn small_copies_are_never_streamed_nor_timed() {
        let mut chooser = KindChooser::default();
        chooser.record(CopyKind::Cached, 1000, 1_000_000);
        assert_eq!(chooser.choose(1000), CopyKind::Cached);
        assert_eq!(chooser.choose(MIN_STREAMING_BYTES - 1), CopyKind::Cached);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_chooser_tries_both_then_keeps_the_faster_and_still_explores() {
        let mut chooser = KindChooser::default();
        let len = 1 << 20;
        // streaming is 4x faster: both get tried first, then streaming wins
        let cost = |k: CopyKind| if k == CopyKind::Cached { 200_000 } else { 50_000 };
        let mut used = Vec::new();
        for _ in 0..200 {
            let k = chooser.choose(len);
            chooser.record(k, len, cost(k));
            used.push(k);
        }
        assert_eq!(&used[..2], &[CopyKind::Cached, CopyKind::Streaming]);
        let cached_later = used[2..].iter().filter(|&&k| k == CopyKind::Cached).count();
        // one exploration every EXPLORE_EVERY copies, and nothing else
        assert!((2..=4).contains(&cached_later), "cached used {cached_later} times");
        // a class of another size is timed on its own
        assert_eq!(chooser.choose(4 << 20), CopyKind::Cached);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_chooser_follows_the_host_when_costs_flip() {
        let mut chooser = KindChooser::default();
        let len = 1 << 20;
        let run = |chooser: &mut KindChooser, cached: u64, streaming: u64, n: usize| {
            let mut last = Vec::new();
            for _ in 0..n {
                let k = chooser.choose(len);
                chooser.record(k, len, if k == CopyKind::Cached { cached } else { streaming });
                last.push(k);
            }
            last[n - 20..].iter().filter(|&&k| k == CopyKind::Streaming).count()
        };
        // the good state: cached stores win
        assert!(run(&mut chooser, 35_000, 60_000, 100) <= 1);
        // the bad state: the cached kind's own timings move the choice within a few copies
        assert!(run(&mut chooser, 190_000, 60_000, 40) >= 19);
        // and back: the explorations of the cached kind bring it back
        assert!(run(&mut chooser, 35_000, 60_000, 800) <= 1);
    }
}

//! Seeded random streams: one independent stream per purpose and per frame, so any frame
//! can be rendered alone and the scene does not change when noise options do.

use rand::SeedableRng;
use rand::rngs::StdRng;

pub(crate) const STREAM_GRAIN: u64 = 1;
pub(crate) const STREAM_SUBSTRATE: u64 = 2;
pub(crate) const STREAM_SPECKS: u64 = 3;
pub(crate) const STREAM_DUST: u64 = 4;
pub(crate) const STREAM_PRNU: u64 = 5;
pub(crate) const STREAM_BACKGROUND: u64 = 6;
/// Frame `i`'s temporal noise uses stream `STREAM_FRAME0 + i`.
pub(crate) const STREAM_FRAME0: u64 = 1 << 32;
/// Frame `i`'s strobe pulse energy uses stream `STREAM_STROBE0 + i`.
pub(crate) const STREAM_STROBE0: u64 = 2 << 32;

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The random stream `id` of recording seed `seed` (ChaCha12 via `StdRng`: reproducible
/// for a given `rand` version, which Cargo.lock pins).
pub(crate) fn stream(seed: u64, id: u64) -> StdRng {
    StdRng::seed_from_u64(splitmix64(splitmix64(seed) ^ id))
}

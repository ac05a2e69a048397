//! Reproducible seeds: every random choice of an experiment takes a seed derived from the user's
//! `--seed`, the trial index and a named stream, so the same seed gives the same output and
//! independent streams never share a generator.

use rand::SeedableRng;
use rand_pcg::Pcg64;

/// SplitMix64's finaliser: a bijective mix of 64 bits.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed derived from `seed` for stream `stream` (distinct streams give unrelated seeds).
pub fn derive(seed: u64, stream: u64) -> u64 {
    mix64(mix64(seed) ^ mix64(stream.wrapping_mul(0xD6E8_FEB8_6659_FD93)))
}

/// Seed of trial `trial` of an experiment run with `--seed seed`.
pub fn trial_seed(seed: u64, trial: u64) -> u64 {
    derive(seed, trial.wrapping_add(0x7472_6961_6C00_0000))
}

/// A PCG64 generator for stream `stream` of `seed`.
pub fn rng(seed: u64, stream: u64) -> Pcg64 {
    Pcg64::seed_from_u64(derive(seed, stream))
}

/// Named streams used inside one run.
pub mod streams {
    /// The learner and its environment.
    pub const RUN: u64 = 1;
    /// Random tie-breaking of the grand teacher's vote.
    pub const TIES: u64 = 2;
    /// The posterior draws of a sampling learner (TSDE).
    pub const POSTERIOR: u64 = 3;
    /// Teacher policies drawn at random (teacher i uses `TEACHERS + i`).
    pub const TEACHERS: u64 = 1000;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_differ_and_are_stable() {
        assert_ne!(derive(0, 1), derive(0, 2));
        assert_ne!(derive(1, 1), derive(0, 1));
        assert_ne!(trial_seed(5, 0), trial_seed(5, 1));
        assert_eq!(derive(42, 7), derive(42, 7));
    }
}

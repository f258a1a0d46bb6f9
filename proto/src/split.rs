//! The data-set splits and the simulator's seed convention, named once.
//!
//! Why here: the simulator chooses a run's split by its seed, the dataset exporter reads the
//! split back from a recording's metadata (or from that seed), and the command line parses it;
//! a second list of split names or a second seed layout would let train and test runs meet.
//!
//! **Seed space.** A run's seed is `split_code << 56 | index` (train 0, val 1, test 2), so the
//! three splits can never share a run however many are made; any seed below 2^56 is a train
//! seed.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A data-set split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training.
    Train,
    /// Validation (early stopping).
    Val,
    /// Held out.
    Test,
}

/// Bits of the seed that hold the run index.
pub const INDEX_BITS: u32 = 56;

impl Split {
    /// Every split, in code order.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// `train`, `val` or `test`.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    /// The split's code in the top bits of a seed: train 0, val 1, test 2.
    pub fn code(self) -> u64 {
        match self {
            Split::Train => 0,
            Split::Val => 1,
            Split::Test => 2,
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A split name that is not `train`, `val` or `test`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not a split: expected train, val or test")]
pub struct ParseSplitError(pub String);

impl FromStr for Split {
    type Err = ParseSplitError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Split::ALL.into_iter().find(|x| x.as_str() == s).ok_or_else(|| ParseSplitError(s.into()))
    }
}

/// The seed of run `index` of `split` (the index is cut to [`INDEX_BITS`] bits).
pub fn split_seed(split: Split, index: u64) -> u64 {
    (split.code() << INDEX_BITS) | (index & ((1u64 << INDEX_BITS) - 1))
}

/// The split a seed belongs to; `None` for a seed outside the three ranges.
pub fn seed_split(seed: u64) -> Option<Split> {
    Split::ALL.into_iter().find(|x| x.code() == seed >> INDEX_BITS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_disjoint() {
        for i in [0u64, 1, 12345, (1 << 40) + 7] {
            for s in Split::ALL {
                assert_eq!(seed_split(split_seed(s, i)), Some(s));
            }
            assert_ne!(split_seed(Split::Train, i), split_seed(Split::Val, i));
        }
        // the convention itself: these values are in recordings and manifests
        assert_eq!(split_seed(Split::Train, 7), 7);
        assert_eq!(split_seed(Split::Val, 7), (1 << 56) | 7);
        assert_eq!(split_seed(Split::Test, 0), 2 << 56);
        assert_eq!(split_seed(Split::Val, 1 << 56), 1 << 56, "the index wraps into its bits");
        assert_eq!(seed_split(3 << 56), None);
    }

    #[test]
    fn names_parse_and_print() {
        for s in Split::ALL {
            assert_eq!(s.as_str().parse::<Split>(), Ok(s));
            assert_eq!(s.to_string(), s.as_str());
        }
        let e = "Train".parse::<Split>().unwrap_err().to_string();
        assert!(e.contains("\"Train\"") && e.contains("train, val or test"), "{e}");
        assert!("".parse::<Split>().is_err());
        // serde spells them as the CLI does (manifests, metadata)
        assert_eq!(serde_json::to_string(&Split::Val).unwrap(), "\"val\"");
        assert_eq!(serde_json::from_str::<Split>("\"test\"").unwrap(), Split::Test);
    }
}

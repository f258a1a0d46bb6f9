//! Timestamps as text: decimal seconds (TUM files, CSV logs) to u64 nanoseconds; and the
//! sample of a time series nearest a time ([`nearest_index`]).
//!
//! Why here: the TUM reader (piggyback-eval) and the CSV IMU reader (the stage SDK) both read
//! seconds columns, and a timestamp must come out the same, to the nanosecond, whichever file
//! it came from; both crates depend on this one and not on each other.

/// `"123.456"` seconds → ns, exactly (no float rounding for up to 9 decimals). Other forms a
/// float parser accepts (`1e9`, more than 9 decimals) go through f64, rounded to the nearest
/// ns; `None` for a negative, non-finite or out-of-range (past year 2540) value.
pub fn parse_seconds_ns(s: &str) -> Option<u64> {
    parse_time_ns(s, TimeUnit::S)
}

/// The unit of a time column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TimeUnit {
    #[default]
    S,
    Ms,
    Us,
    Ns,
}

impl TimeUnit {
    /// Decimal digits from this unit down to a nanosecond.
    fn digits(self) -> u32 {
        match self {
            TimeUnit::S => 9,
            TimeUnit::Ms => 6,
            TimeUnit::Us => 3,
            TimeUnit::Ns => 0,
        }
    }
}

impl std::str::FromStr for TimeUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "s" => Ok(TimeUnit::S),
            "ms" => Ok(TimeUnit::Ms),
            "us" | "µs" => Ok(TimeUnit::Us),
            "ns" => Ok(TimeUnit::Ns),
            other => Err(format!("time unit {other:?}: use s, ms, us or ns")),
        }
    }
}

/// A decimal time in `unit` → ns, exactly where the decimals allow (see [`parse_seconds_ns`]).
pub fn parse_time_ns(s: &str, unit: TimeUnit) -> Option<u64> {
    let digits = unit.digits() as usize;
    let scale = 10u64.pow(unit.digits());
    let exact = || {
        let (int, frac) = s.split_once('.').unwrap_or((s, ""));
        if frac.len() > digits || !frac.chars().all(|c| c.is_ascii_digit()) {
            return None;
        }
        let int: u64 = int.parse().ok()?;
        let frac_ns: u64 =
            if frac.is_empty() { 0 } else { format!("{frac:0<digits$}").parse().ok()? };
        int.checked_mul(scale)?.checked_add(frac_ns)
    };
    exact().or_else(|| {
        s.parse::<f64>()
            .ok()
            .map(|v| v * scale as f64)
            .filter(|v| v.is_finite() && *v >= 0.0 && *v < 1.8e19)
            .map(|v| v.round() as u64)
    })
}

/// The index of the element of `items` (sorted by `time`) nearest `t_ns`, if it is within
/// `max_gap_ns` of it; of two equally near, the earlier.
pub fn nearest_index<T>(
    items: &[T],
    t_ns: u64,
    max_gap_ns: u64,
    time: impl Fn(&T) -> u64,
) -> Option<usize> {
    let i = items.partition_point(|x| time(x) < t_ns);
    [i.checked_sub(1), (i < items.len()).then_some(i)]
        .into_iter()
        .flatten()
        .min_by_key(|&j| time(&items[j]).abs_diff(t_ns))
        .filter(|&j| time(&items[j]).abs_diff(t_ns) <= max_gap_ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_sample_within_the_gap() {
        let t = [100u64, 200, 300];
        let at = |t_ns, gap| nearest_index(&t, t_ns, gap, |&x| x);
        assert_eq!(at(140, 50), Some(0));
        assert_eq!(at(160, 50), Some(1));
        assert_eq!(at(150, 50), Some(0)); // a tie: the earlier
        assert_eq!(at(300, 0), Some(2));
        assert_eq!(at(351, 50), None);
        assert_eq!(at(49, 50), None);
        assert_eq!(at(50, 50), Some(0));
        assert_eq!(nearest_index(&[] as &[u64], 5, 10, |&x| x), None);
    }

    #[test]
    fn seconds_to_ns() {
        assert_eq!(parse_seconds_ns("1700000000.000000001"), Some(1_700_000_000_000_000_001));
        assert_eq!(parse_seconds_ns("2.5"), Some(2_500_000_000));
        assert_eq!(parse_seconds_ns("3"), Some(3_000_000_000));
        assert_eq!(parse_seconds_ns("1e3"), Some(1_000_000_000_000));
        assert_eq!(parse_seconds_ns("0.0000000015"), Some(2), "10 decimals: via f64");
        assert_eq!(parse_seconds_ns("-1"), None);
        assert_eq!(parse_seconds_ns("nan"), None);
        assert_eq!(parse_seconds_ns("x"), None);
        assert_eq!(parse_seconds_ns("1.2.3"), None);
    }

    #[test]
    fn other_units_to_ns() {
        assert_eq!(parse_time_ns("1700000000123", TimeUnit::Ms), Some(1_700_000_000_123_000_000));
        assert_eq!(parse_time_ns("1700000000123.5", TimeUnit::Ms), Some(1_700_000_000_123_500_000));
        assert_eq!(
            parse_time_ns("1700000000123456789", TimeUnit::Ns),
            Some(1_700_000_000_123_456_789)
        );
        assert_eq!(parse_time_ns("12.5", TimeUnit::Us), Some(12_500));
        assert_eq!(parse_time_ns("1.5", TimeUnit::Ns), Some(2), "a fraction of a ns: via f64");
        assert_eq!("ms".parse::<TimeUnit>(), Ok(TimeUnit::Ms));
        assert!("h".parse::<TimeUnit>().is_err());
    }
}

//! Timestamps as text: decimal seconds (TUM files, CSV logs) to u64 nanoseconds.
//!
//! Why here: the TUM reader (piggyback-eval) and the CSV IMU reader (the stage SDK) both read
//! seconds columns, and a timestamp must come out the same, to the nanosecond, whichever file
//! it came from; both crates depend on this one and not on each other.

/// `"123.456"` seconds → ns, exactly (no float rounding for up to 9 decimals). Other forms a
/// float parser accepts (`1e9`, more than 9 decimals) go through f64, rounded to the nearest
/// ns; `None` for a negative, non-finite or out-of-range (past year 2540) value.
pub fn parse_seconds_ns(s: &str) -> Option<u64> {
    let exact = || {
        let (int, frac) = s.split_once('.').unwrap_or((s, ""));
        if frac.len() > 9 || !frac.chars().all(|c| c.is_ascii_digit()) {
            return None;
        }
        let int: u64 = int.parse().ok()?;
        let frac_ns: u64 = if frac.is_empty() { 0 } else { format!("{frac:0<9}").parse().ok()? };
        int.checked_mul(1_000_000_000)?.checked_add(frac_ns)
    };
    exact().or_else(|| {
        s.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v >= 0.0 && *v < 1.8e10)
            .map(|v| (v * 1e9).round() as u64)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
}

//! UTC timestamps: RFC 3339 with milliseconds (humantime), and the compact
//! form used in generated job ids.

use std::time::SystemTime;

/// The current time as RFC 3339 UTC with milliseconds:
/// `2026-03-01T14:05:09.042Z`.
pub(crate) fn now_rfc3339() -> String {
    rfc3339(SystemTime::now())
}

/// The current time in the compact form of job ids: `20260301-140509`.
pub(crate) fn now_compact() -> String {
    compact(&now_rfc3339())
}

/// `t` as RFC 3339 UTC with milliseconds (times before 1970 are the epoch).
fn rfc3339(t: SystemTime) -> String {
    let t = t.max(SystemTime::UNIX_EPOCH);
    humantime::format_rfc3339_millis(t).to_string()
}

/// `2026-03-01T14:05:09.042Z` → `20260301-140509`: the date and the time of
/// day to the second, digits only.
fn compact(rfc3339: &str) -> String {
    let (date, time) = rfc3339.split_once('T').unwrap_or((rfc3339, ""));
    let digits = |s: &str| s.chars().filter(char::is_ascii_digit).collect::<String>();
    let time: String = digits(time).chars().take(6).collect();
    format!("{}-{time}", digits(date))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, UNIX_EPOCH};

    fn at(ms: u64) -> String {
        rfc3339(UNIX_EPOCH + Duration::from_millis(ms))
    }

    #[test]
    fn known_instants() {
        assert_eq!(at(0), "1970-01-01T00:00:00.000Z");
        // 2000-02-29 (leap day of a century leap year) 12:34:56.789.
        assert_eq!(at(951_827_696_789), "2000-02-29T12:34:56.789Z");
        // 2024-12-31T23:59:59.999Z and the millisecond after it.
        assert_eq!(at(1_735_689_599_999), "2024-12-31T23:59:59.999Z");
        assert_eq!(at(1_735_689_600_000), "2025-01-01T00:00:00.000Z");
        assert_eq!(compact(&at(1_735_689_600_000)), "20250101-000000");
        assert_eq!(compact("2026-03-01T14:05:09.042Z"), "20260301-140509");
        // 2100 is not a leap year: 2100-02-28 is followed by 2100-03-01.
        let feb28 = 4_107_456_000_000; // 2100-02-28T00:00:00Z
        assert_eq!(at(feb28), "2100-02-28T00:00:00.000Z");
        assert_eq!(at(feb28 + 86_400_000), "2100-03-01T00:00:00.000Z");
    }

    #[test]
    fn now_is_well_formed() {
        let s = now_rfc3339();
        assert_eq!(s.len(), 24, "{s}");
        assert!(s.ends_with('Z') && s.as_bytes()[10] == b'T', "{s}");
        assert!(s.as_str() > "2025-01-01", "{s}");
        let c = now_compact();
        assert_eq!(c.len(), 15, "{c}");
        assert_eq!(c.as_bytes()[8], b'-', "{c}");
    }
}

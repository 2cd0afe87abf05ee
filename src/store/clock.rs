//! UTC timestamps from the std clock: RFC 3339 with milliseconds, and the
//! compact form used in generated job ids. No calendar crate needed.

use std::time::{SystemTime, UNIX_EPOCH};

/// A broken-down UTC time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Utc {
    pub year: i64,
    pub month: u32,
    pub day: u32,
    pub hour: u32,
    pub minute: u32,
    pub second: u32,
    pub millis: u32,
}

impl Utc {
    /// The current time (times before 1970 are clamped to the epoch).
    pub fn now() -> Self {
        let d = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        Self::from_unix_millis(d.as_millis() as i64)
    }

    /// The UTC time `ms` milliseconds after 1970-01-01T00:00:00Z.
    pub fn from_unix_millis(ms: i64) -> Self {
        let secs = ms.div_euclid(1000);
        let millis = ms.rem_euclid(1000) as u32;
        let days = secs.div_euclid(86_400);
        let sod = secs.rem_euclid(86_400) as u32;
        let (year, month, day) = civil_from_days(days);
        Self {
            year,
            month,
            day,
            hour: sod / 3600,
            minute: sod / 60 % 60,
            second: sod % 60,
            millis,
        }
    }

    /// RFC 3339, UTC, milliseconds: `2026-03-01T14:05:09.042Z`.
    pub fn rfc3339(&self) -> String {
        format!(
            "{:04}-{:02}-{:02}T{:02}:{:02}:{:02}.{:03}Z",
            self.year, self.month, self.day, self.hour, self.minute, self.second, self.millis
        )
    }

    /// Compact form for ids: `20260301-140509`.
    pub fn compact(&self) -> String {
        format!(
            "{:04}{:02}{:02}-{:02}{:02}{:02}",
            self.year, self.month, self.day, self.hour, self.minute, self.second
        )
    }
}

/// The current time as RFC 3339 UTC with milliseconds.
pub(crate) fn now_rfc3339() -> String {
    Utc::now().rfc3339()
}

/// (year, month 1..=12, day 1..=31) of a day count since 1970-01-01, in the
/// proleptic Gregorian calendar (Howard Hinnant's `civil_from_days`).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097); // [0, 146096]
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365; // [0, 399]
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100); // [0, 365]
    let mp = (5 * doy + 2) / 153; // [0, 11], March-based
    let day = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let month = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let year = yoe + era * 400 + i64::from(month <= 2);
    (year, month, day)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_instants() {
        assert_eq!(
            Utc::from_unix_millis(0).rfc3339(),
            "1970-01-01T00:00:00.000Z"
        );
        // 2000-02-29 (leap day of a century leap year) 12:34:56.789.
        assert_eq!(
            Utc::from_unix_millis(951_827_696_789).rfc3339(),
            "2000-02-29T12:34:56.789Z"
        );
        // 2024-12-31T23:59:59.999Z and the millisecond after it.
        assert_eq!(
            Utc::from_unix_millis(1_735_689_599_999).rfc3339(),
            "2024-12-31T23:59:59.999Z"
        );
        assert_eq!(
            Utc::from_unix_millis(1_735_689_600_000).rfc3339(),
            "2025-01-01T00:00:00.000Z"
        );
        assert_eq!(
            Utc::from_unix_millis(1_735_689_600_000).compact(),
            "20250101-000000"
        );
        // 2100 is not a leap year: 2100-02-28 is followed by 2100-03-01.
        let feb28 = 4_107_456_000_000; // 2100-02-28T00:00:00Z
        assert_eq!(
            Utc::from_unix_millis(feb28).rfc3339(),
            "2100-02-28T00:00:00.000Z"
        );
        assert_eq!(
            Utc::from_unix_millis(feb28 + 86_400_000).rfc3339(),
            "2100-03-01T00:00:00.000Z"
        );
    }

    #[test]
    fn now_is_well_formed() {
        let s = now_rfc3339();
        assert_eq!(s.len(), 24, "{s}");
        assert!(s.ends_with('Z') && s.as_bytes()[10] == b'T', "{s}");
        assert!(s.as_str() > "2025-01-01", "{s}");
    }
}

//! Where a result came from: the commit the binary was built from, the date and the machine.
//!
//! Every results table the project publishes carries this line, so that a reader can tell which
//! code on which hardware produced it. The commit is recorded at build time (`build.rs`); a
//! build from modified sources says so (`-modified`).

use std::time::{SystemTime, UNIX_EPOCH};

/// The commit this binary was built from (`unknown` outside a git checkout).
pub const COMMIT: &str = env!("ADVEX_COMMIT");

/// Today's date in UTC, `YYYY-MM-DD`.
pub fn today() -> String {
    let secs = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (y, m, d) = civil_from_days(i64::try_from(secs / 86_400).unwrap_or(i64::MAX));
    format!("{y:04}-{m:02}-{d:02}")
}

/// The proleptic Gregorian date of a day count since 1970-01-01 (H. Hinnant's algorithm).
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, u32::try_from(m).unwrap_or(0), u32::try_from(d).unwrap_or(0))
}

/// The machine: CPU model (from `/proc/cpuinfo` where there is one) and the cores available.
pub fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    let model = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|info| {
        info.lines().find_map(|l| {
            l.strip_prefix("model name").and_then(|rest| rest.split_once(':')).map(|(_, v)| v.trim().to_owned())
        })
    });
    match model {
        Some(model) => format!("{model}, {cores} cores available"),
        None => format!("{} {}, {cores} cores available", std::env::consts::OS, std::env::consts::ARCH),
    }
}

/// One line for a report: `commit C, DATE, MACHINE`.
pub fn line() -> String {
    format!("commit {COMMIT}, {}, {}", today(), machine())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_dates_match_known_days() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        assert_eq!(civil_from_days(20_437), (2025, 12, 15));
        assert_eq!(civil_from_days(-1), (1969, 12, 31));
    }
}

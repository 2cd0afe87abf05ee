//! The subcommands: offline ones (simulate, solve, reproduce, demo, bench),
//! the daemon (serve) and its configuration check.

pub mod bench;
pub mod bench_capture;
pub mod bench_scan;
pub mod calibrate;
pub mod capture;
pub mod config;
pub mod demo;
pub mod devices;
#[cfg(feature = "dlp-usb")]
pub mod dlp;
pub mod reproduce;
pub mod scan;
pub mod serve;
pub mod simulate;
pub mod solve;

use anyhow::{Context, Result, bail};

/// Parse `WxH`.
pub fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("size '{s}' is not WxH, e.g. 256x256"))?;
    let w: usize = w
        .trim()
        .parse()
        .with_context(|| format!("width in '{s}' is not a number"))?;
    let h: usize = h
        .trim()
        .parse()
        .with_context(|| format!("height in '{s}' is not a number"))?;
    if w < 8 || h < 8 || w > 16384 || h > 16384 {
        bail!("size {w}x{h} is outside 8x8 ..= 16384x16384");
    }
    Ok((w, h))
}

/// Parse a comma-separated list of pitches, or a range `A-B`.
pub fn parse_pitches(s: &str) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    for part in s.split(',') {
        let part = part.trim();
        if let Some((a, b)) = part.split_once('-') {
            let (a, b): (u32, u32) = (a.trim().parse()?, b.trim().parse()?);
            if a > b {
                bail!("pitch range '{part}' is empty");
            }
            out.extend(a..=b);
        } else {
            out.push(
                part.parse()
                    .with_context(|| format!("pitch '{part}' is not a whole number"))?,
            );
        }
    }
    if let Some(p) = out.iter().find(|&&p| !(2..=512).contains(&p)) {
        bail!("pitch {p} px is outside 2..=512");
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_pitches_parse() {
        assert_eq!(parse_size("320x240").unwrap(), (320, 240));
        assert!(parse_size("320").is_err());
        assert!(parse_size("2x2").is_err());
        assert_eq!(parse_pitches("3-5,9").unwrap(), vec![3, 4, 5, 9]);
        assert!(parse_pitches("1").is_err());
        assert!(parse_pitches("x").is_err());
    }
}

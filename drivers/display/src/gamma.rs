//! Identity gamma ramps. Both backends put the CRTC's ramp to identity
//! before projecting, so a pattern's level 255 leaves the connector as 255
//! and 0 as 0 (the projector itself must not apply a gamma either; see the
//! crate docs).

/// The identity ramp of `size` entries, in the 16-bit units DRM and RandR
/// use: entry `i` is `round(i · 65535 / (size − 1))`, so an 8-bit level
/// `v` of a 256-entry ramp maps to `v · 257` (`0xvvvv`), which the output
/// truncates back to `v`.
pub fn identity_ramp(size: usize) -> Vec<u16> {
    match size {
        0 => Vec::new(),
        1 => vec![u16::MAX],
        n => (0..n)
            .map(|i| ((i as u64 * 65535 + (n as u64 - 1) / 2) / (n as u64 - 1)) as u16)
            .collect(),
    }
}

/// Whether every 8-bit level passes through `ramp` unchanged: the entry a
/// level `v` selects (`v · (size − 1) / 255`, rounded — the index the
/// hardware uses for an 8-bit framebuffer) is, scaled back to 8 bits and
/// rounded, `v`. An empty ramp (no gamma hardware) passes.
pub fn passes_8bit_levels(ramp: &[u16]) -> bool {
    if ramp.is_empty() {
        return true;
    }
    let n = ramp.len();
    (0..=255u32).all(|v| {
        let i = (v as usize * (n - 1) + 127) / 255;
        let back = (f64::from(ramp[i]) * 255.0 / 65535.0).round();
        back == f64::from(v)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_ramps_pass_every_level() {
        let r = identity_ramp(256);
        assert_eq!((r[0], r[1], r[128], r[255]), (0, 257, 128 * 257, 65535));
        for n in [256, 1024, 4096] {
            assert!(passes_8bit_levels(&identity_ramp(n)), "{n}");
        }
    }

    #[test]
    fn a_gamma_curve_is_detected() {
        let curve: Vec<u16> = (0..256)
            .map(|i| ((i as f64 / 255.0).powf(2.2) * 65535.0) as u16)
            .collect();
        assert!(!passes_8bit_levels(&curve));
        let mut dimmed = identity_ramp(256);
        dimmed[255] = 0xFE00;
        // xrandr's own ramp for gamma 1.0 truncates instead of rounding:
        // still identity at 8 bits.
        let truncated: Vec<u16> = (0..256u32).map(|i| (i * 65535 / 255) as u16).collect();
        assert!(passes_8bit_levels(&truncated));
        assert!(!passes_8bit_levels(&dimmed));
    }
}

//! The projector clock: `CLOCK_MONOTONIC` in nanoseconds, the clock DRM
//! page-flip events and the X Present extension's `ust` are stamped with.

/// Now on `CLOCK_MONOTONIC`, in nanoseconds (the domain of
/// [`Shown::at_ns`](lamina_drivers::Shown::at_ns) for these backends).
pub fn monotonic_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    #[test]
    fn monotonic_clock_does_not_go_back() {
        let a = super::monotonic_ns();
        let b = super::monotonic_ns();
        assert!(a > 0 && b >= a);
    }
}

//! Run-time selection of vector instructions, with no `unsafe` in this crate: [`vectorized`]
//! runs a closure compiled for the widest instruction set the CPU has, picked by `pulp`
//! (AVX-512 or AVX2 on x86-64, else the SSE2 baseline). The code paths give identical
//! results: Rust never fuses or reorders floating-point operations on its own, so only the
//! number of lanes changes.
//!
//! `FSFNET_SIMD=baseline|avx2|avx512` caps the instruction set (read once per process), to
//! compare speeds or rule the vector paths out when hunting a bug.

/// Runs `f`, which should be marked `#[inline(always)]` so that it is compiled inside the
/// dispatched function, with the chosen instruction set; its loops are auto-vectorised 4 or
/// 8 `f64` lanes wide instead of 2. Calls out of `f` to functions that are not inlined run
/// with the baseline set.
#[inline(always)]
pub fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(test)]
    if let Some(arch) = tests::FORCED.get() {
        return arch.dispatch(f);
    }
    chosen().dispatch(f)
}

/// Name of the instruction set [`vectorized`] uses: `"avx512"`, `"avx2"` or `"baseline"`
/// (`"native"` off x86-64, where `pulp` picks).
pub fn level() -> &'static str {
    name(chosen())
}

#[cfg(target_arch = "x86_64")]
fn name(arch: pulp::Arch) -> &'static str {
    match arch {
        pulp::Arch::V4(_) => "avx512",
        pulp::Arch::V3(_) => "avx2",
        _ => "baseline",
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn name(_: pulp::Arch) -> &'static str {
    "native"
}

/// The best instruction set of the CPU at or below the cap of `FSFNET_SIMD`.
fn chosen() -> pulp::Arch {
    static CHOSEN: std::sync::OnceLock<pulp::Arch> = std::sync::OnceLock::new();
    *CHOSEN.get_or_init(|| capped(std::env::var("FSFNET_SIMD").ok().as_deref()))
}

/// The best instruction set at or below `cap` (`None` or an unknown name: no cap).
#[cfg(target_arch = "x86_64")]
fn capped(cap: Option<&str>) -> pulp::Arch {
    use pulp::x86::{V3, V4};
    let rank = match cap.map(str::trim).map(str::to_ascii_lowercase).as_deref() {
        Some("baseline") => 0,
        Some("avx2") => 1,
        _ => 2,
    };
    if rank >= 2 {
        if let Some(simd) = V4::try_new() {
            return pulp::Arch::V4(simd);
        }
    }
    if rank >= 1 {
        if let Some(simd) = V3::try_new() {
            return pulp::Arch::V3(simd);
        }
    }
    pulp::Arch::Scalar
}

#[cfg(not(target_arch = "x86_64"))]
fn capped(_: Option<&str>) -> pulp::Arch {
    pulp::Arch::new()
}

#[cfg(test)]
pub(crate) mod tests {
    use std::cell::Cell;

    thread_local! {
        /// The instruction set forced on this test thread by [`every_level`].
        pub(crate) static FORCED: Cell<Option<pulp::Arch>> = const { Cell::new(None) };
    }

    /// `f()` run once with every instruction set this CPU has, as `(name, result)`. The level
    /// is forced on the calling thread only: `f` must not hand its work to rayon.
    pub(crate) fn every_level<R>(f: impl Fn() -> R) -> Vec<(&'static str, R)> {
        #[cfg(target_arch = "x86_64")]
        let levels = [Some("baseline"), Some("avx2"), None].map(super::capped);
        #[cfg(not(target_arch = "x86_64"))]
        let levels = [pulp::Arch::new()];
        levels
            .into_iter()
            .map(|arch| {
                debug_assert!(rayon::current_thread_index().is_none());
                FORCED.set(Some(arch));
                let out = f();
                FORCED.set(None);
                (super::name(arch), out)
            })
            .collect()
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn caps_never_exceed_the_cpu_or_the_request() {
        assert_eq!(super::name(super::capped(Some("baseline"))), "baseline");
        assert_ne!(super::name(super::capped(Some("avx2"))), "avx512");
        assert_eq!(
            super::name(super::capped(Some("AVX512 "))),
            super::name(super::capped(None))
        );
    }
}

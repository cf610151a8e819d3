//! [`prefetch`]: ask the CPU to start loading memory that will be read soon.

/// Hints that the cache lines of `*value` will be read soon, into all cache levels. Has no
/// effect on program state and never faults, whatever the address; on targets without a
/// prefetch instruction it does nothing.
#[inline(always)]
pub fn prefetch<T>(value: &T) {
    let p = (value as *const T).cast::<i8>();
    let lines = size_of::<T>().div_ceil(64).max(1);
    for i in 0..lines {
        prefetch_line(p.wrapping_add(i * 64));
    }
}

#[inline(always)]
fn prefetch_line(p: *const i8) {
    #[cfg(all(target_arch = "x86_64", target_feature = "sse"))]
    // SAFETY: PREFETCHT0 is a hint: it reads no architectural state, writes none, and does not
    // fault even for an invalid address (here it is always inside or just past a live value).
    unsafe {
        core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>(p)
    };
    #[cfg(not(all(target_arch = "x86_64", target_feature = "sse")))]
    let _ = p;
}

//! Large arrays backed by transparent huge pages where the OS offers them.
//!
//! Traversal reads nodes and triangle packs at random across tens of megabytes. With 4 KiB
//! pages every such read is also a TLB miss (the second-level TLB of a current x86 core covers
//! about 12 MiB of 4 KiB pages); with 2 MiB pages the same arrays need a few dozen entries.
//! Measured on the 1M-triangle sphere with incoherent rays, BVH8: 0.85 → 1.09 Mrays/s on one
//! thread when the arrays sit on huge pages (Embree advises huge pages for its allocations
//! too). Linux maps huge pages into a region only if asked (`MADV_HUGEPAGE`, when
//! `/sys/kernel/mm/transparent_hugepage/enabled` is `madvise`, the usual default) and only at
//! first touch, so the advice is given on a fresh, untouched allocation, before it is filled.
//! Elsewhere, or where the kernel declines, the arrays are ordinary memory.

/// Bytes of memory `v` holds (its capacity), for [`crate::TriangleBvh::held_bytes`].
pub(crate) fn capacity_bytes<T>(v: &Vec<T>) -> usize {
    v.capacity() * size_of::<T>()
}

/// Bytes below which advice is not worth a system call (one huge page).
const HUGE_PAGE: usize = 2 << 20;

/// An empty `Vec` with room for `capacity` elements, its memory advised to use huge pages.
/// Fill it without reallocating (`push` within capacity, `extend`, `collect_into_vec`): the
/// advice covers this allocation only. Unused capacity costs address space, not memory.
pub(crate) fn huge_vec<T>(capacity: usize) -> Vec<T> {
    let v: Vec<T> = Vec::with_capacity(capacity);
    advise_huge_pages(v.as_ptr().cast(), capacity.saturating_mul(size_of::<T>()));
    v
}

/// Makes `v` empty with room for `capacity` elements on huge pages: keeps its allocation when
/// it is already large enough (memory reused from an earlier build), else replaces it with a
/// fresh advised one.
pub(crate) fn reserve_huge<T>(v: &mut Vec<T>, capacity: usize) {
    v.clear();
    if v.capacity() < capacity {
        *v = huge_vec(capacity);
    }
}

/// Makes `v` `n` entries long, for a buffer whose contents the caller overwrites: entries past
/// the old length are `value`, written in parallel (fresh pages are then cleared by all
/// threads, not one), and a buffer too small for `n` is first replaced by a fresh one on huge
/// pages ([`huge_vec`]), its old contents dropped.
pub(crate) fn par_resize<T: Clone + Send + Sync>(v: &mut Vec<T>, n: usize, value: T) {
    use rayon::prelude::*;
    if v.len() < n {
        if v.capacity() < n {
            *v = huge_vec(n);
        }
        let more = n - v.len();
        v.par_extend(rayon::iter::repeat_n(value, more).with_min_len(1 << 16));
    } else {
        v.truncate(n);
    }
}

/// Replaces the contents of `v` with `n` entries made in parallel: the entries are cut into
/// chunks of `chunk`, each chunk starts a state from `init`, entry `i` is `item(i, &mut state)`,
/// and the chunks' states are combined with `reduce` (which must be associative) into the
/// result.
///
/// The entries are written straight into `v`'s memory, once: a fresh buffer is not filled
/// with placeholders first (a serial pass over memory that the kernel must also clear page
/// by page on one thread). A buffer with room for `n` is reused; otherwise
/// it is replaced by a fresh one on huge pages ([`huge_vec`]).
pub(crate) fn par_fill<T, A>(
    v: &mut Vec<T>,
    n: usize,
    chunk: usize,
    init: impl Fn() -> A + Sync + Send,
    item: impl Fn(usize, &mut A) -> T + Sync + Send,
    reduce: impl Fn(A, A) -> A + Sync + Send,
) -> A
where
    T: Send,
    A: Send,
{
    par_fill_groups::<T, A, 1>(v, n, chunk, init, |i, _, acc| [item(i, acc)], reduce)
}

/// [`par_fill`], `G` entries at a time: `items(i, k, &mut state)` makes entries
/// `i .. i + k` as the first `k` of the array it returns (`k = G` except for the last group,
/// whose other entries are dropped). Chunks are rounded up to whole groups.
pub(crate) fn par_fill_groups<T, A, const G: usize>(
    v: &mut Vec<T>,
    n: usize,
    chunk: usize,
    init: impl Fn() -> A + Sync + Send,
    items: impl Fn(usize, usize, &mut A) -> [T; G] + Sync + Send,
    reduce: impl Fn(A, A) -> A + Sync + Send,
) -> A
where
    T: Send,
    A: Send,
{
    use rayon::prelude::*;
    const { assert!(G > 0, "groups of at least one entry") };
    let chunk = chunk.max(1).next_multiple_of(G);
    v.clear();
    if v.capacity() < n {
        *v = huge_vec(n);
    }
    let acc = v.spare_capacity_mut()[..n]
        .par_chunks_mut(chunk)
        .enumerate()
        .map(|(c, slots)| {
            let mut acc = init();
            for (g, group) in slots.chunks_mut(G).enumerate() {
                let made = items(c * chunk + g * G, group.len(), &mut acc);
                for (slot, item) in group.iter_mut().zip(made) {
                    slot.write(item);
                }
            }
            acc
        })
        .reduce(&init, &reduce);
    // SAFETY: `par_chunks_mut` splits the first `n` spare slots into disjoint chunks that
    // together cover all of them, and each chunk's loop wrote every slot of every group of it
    // (`zip` stops at the group's length, at most `G`), so entries `0..n` are initialised.
    // (Had `items` panicked, the panic would have left this function before here, with `v`
    // empty.)
    unsafe { v.set_len(n) };
    acc
}

#[cfg(target_os = "linux")]
fn advise_huge_pages(ptr: *const u8, bytes: usize) {
    if bytes < HUGE_PAGE {
        return;
    }
    // madvise wants a page-aligned start; advise the whole pages inside the allocation.
    const PAGE: usize = 4096;
    let start = (ptr as usize).next_multiple_of(PAGE);
    let end = (ptr as usize + bytes) & !(PAGE - 1);
    if end <= start {
        return;
    }
    // SAFETY: `start..end` lies inside one live allocation owned by the caller's `Vec`
    // (rounded inwards to page boundaries). MADV_HUGEPAGE only changes how the kernel backs
    // those pages; it never changes their contents or validity, and a failure (e.g. a kernel
    // without THP) leaves the memory as it was, so the result is ignored.
    unsafe {
        libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages(_ptr: *const u8, _bytes: usize) {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn advised_vectors_behave_like_vectors() {
        for n in [0, 1, 1000, 3 << 20] {
            let mut v: Vec<u64> = huge_vec(n);
            assert!(v.capacity() >= n);
            v.extend(0..n as u64);
            assert!(v.iter().enumerate().all(|(i, &x)| x == i as u64));
            reserve_huge(&mut v, n / 2);
            assert!(v.is_empty() && v.capacity() >= n);
            reserve_huge(&mut v, n + 10);
            assert!(v.capacity() >= n + 10);
        }
    }

    #[test]
    fn par_resize_grows_and_shrinks_like_resize() {
        let mut v: Vec<u32> = Vec::new();
        par_resize(&mut v, 200_000, 7);
        assert_eq!(v.len(), 200_000);
        assert!(v.iter().all(|&x| x == 7));
        v[0] = 1;
        par_resize(&mut v, 100, 9);
        assert_eq!((v.len(), v[0], v[99]), (100, 1, 7));
        // Within its capacity the prefix is kept; past it the buffer is fresh.
        par_resize(&mut v, 150_000, 9);
        assert_eq!((v[0], v[99], v[100], v[149_999]), (1, 7, 9, 9));
        par_resize(&mut v, 300_000, 5);
        assert_eq!(v.len(), 300_000);
        assert!(v.iter().all(|&x| x == 5));
    }

    #[test]
    fn par_fill_writes_every_entry_and_reduces_every_chunk() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            let mut v: Vec<u64> = vec![7; 5];
            // Fresh (too small), shorter (reused), empty, and one chunk longer than the rest.
            for (n, chunk) in [(10_000, 64), (333, 1000), (0, 8), (4097, 4096), (17, 0)] {
                let (count, sum) = par_fill(
                    &mut v,
                    n,
                    chunk,
                    || (0usize, 0u64),
                    |i, (c, s)| {
                        *c += 1;
                        *s += i as u64;
                        3 * i as u64
                    },
                    |a, b| (a.0 + b.0, a.1 + b.1),
                );
                assert_eq!(v.len(), n);
                assert!(v.iter().enumerate().all(|(i, &x)| x == 3 * i as u64));
                assert_eq!(count, n);
                assert_eq!(sum, (n as u64) * (n as u64).saturating_sub(1) / 2);
            }
        });
    }

    #[test]
    fn par_fill_leaves_the_vector_empty_when_an_entry_panics() {
        let mut v: Vec<String> = vec!["old".into()];
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            par_fill(
                &mut v,
                1000,
                10,
                || (),
                |i, _| {
                    assert!(i != 500, "entry 500");
                    i.to_string()
                },
                |_, _| (),
            )
        }));
        assert!(r.is_err());
        assert!(v.is_empty());
    }
}

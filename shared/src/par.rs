//! Work shared by the base station's two cores.

use std::sync::atomic::{AtomicUsize, Ordering};

/// `f(0), …, f(n - 1)` in index order, computed on this thread and one more: each takes
/// the next index not taken yet, so a long job on one thread does not leave the other
/// idle. The second thread first runs `first` (work of another kind, done meanwhile),
/// then joins in; its result comes back beside the values. `Err` when the second thread
/// panicked.
pub fn map_on_two<R: Send, T: Send>(
    n: usize,
    f: impl Fn(usize) -> R + Sync,
    first: impl FnOnce() -> T + Send,
) -> std::thread::Result<(Vec<R>, T)> {
    let next = AtomicUsize::new(0);
    let work = || {
        let mut done = Vec::new();
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= n {
                return done;
            }
            done.push((i, f(i)));
        }
    };
    let (mut mine, theirs) = std::thread::scope(|s| {
        let other = s.spawn(|| {
            let t = first();
            (t, work())
        });
        (work(), other.join())
    });
    let (t, theirs) = theirs?;
    mine.extend(theirs);
    mine.sort_unstable_by_key(|(i, _)| *i);
    Ok((mine.into_iter().map(|(_, r)| r).collect(), t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_index_once_in_order_and_the_first_job_done() {
        for n in [0, 1, 2, 7, 100] {
            let (v, t) = map_on_two(n, |i| i * i, || "first").unwrap();
            assert_eq!(v, (0..n).map(|i| i * i).collect::<Vec<_>>());
            assert_eq!(t, "first");
        }
    }

    #[test]
    fn a_panic_on_the_second_thread_is_an_error() {
        let r = map_on_two(4, |i| i, || -> () { panic!("second thread") });
        assert!(r.is_err());
    }
}

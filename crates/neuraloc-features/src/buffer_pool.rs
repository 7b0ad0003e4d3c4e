//! Feature-map buffers kept from one forward pass to the next.
//!
//! A network's intermediate maps are megabytes each. Allocated anew, every one is mapped,
//! page-faulted in and zeroed by the kernel on every frame, and more so in the localizing
//! commands, which have the allocator give every block of 1 MiB or more back to the system at
//! once (`neuraloc_util::process::return_large_frees_promptly`): measured on a redkitchen
//! query, DeepLab at half resolution took twice its CPU time that way. A pool hands the same
//! buffers out again. It is bounded by a count, and the caller decides how long it lives: a
//! localizer keeps one for its queries, mapping passes none and keeps nothing after a frame.

use std::sync::Mutex;

/// Buffers of `f32` handed out and taken back; safe to share between threads (each take and
/// give holds a lock for a moment, never during the work).
#[derive(Debug)]
pub struct BufferPool {
    kept: Mutex<Vec<Vec<f32>>>,
    max: usize,
}

impl BufferPool {
    /// A pool that keeps up to `max` buffers; 0 keeps none (every take allocates).
    pub fn new(max: usize) -> Self {
        Self {
            kept: Mutex::new(Vec::new()),
            max,
        }
    }

    /// A pool that keeps nothing, for callers that run a network once.
    pub fn none() -> Self {
        Self::new(0)
    }

    /// A buffer with room for `n` values, contents unspecified: among the kept ones large
    /// enough, the smallest that already holds `n` values (a kernel that writes every value
    /// then clears none, see `conv::Hwc::sized_in`), else the smallest; else a new empty one.
    /// (Growing a kept one instead would let every kept buffer grow to the largest size asked
    /// for.)
    pub fn take(&self, n: usize) -> Vec<f32> {
        let mut kept = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        let fit = (0..kept.len())
            .filter(|&i| kept[i].capacity() >= n)
            .min_by_key(|&i| (kept[i].len() < n, kept[i].capacity()));
        fit.map(|i| kept.swap_remove(i)).unwrap_or_default()
    }

    /// Gives a buffer back. When the pool is full it replaces the smallest kept buffer if it
    /// is larger (the large ones are those worth keeping), and is dropped otherwise.
    pub fn give(&self, buf: Vec<f32>) {
        if buf.capacity() == 0 || self.max == 0 {
            return;
        }
        let mut kept = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        if kept.len() < self.max {
            kept.push(buf);
            return;
        }
        let smallest = (0..kept.len())
            .min_by_key(|&i| kept[i].capacity())
            .expect("a full pool keeps at least one buffer");
        if kept[smallest].capacity() < buf.capacity() {
            kept[smallest] = buf;
        }
    }

    /// Bytes held by the kept buffers.
    pub fn kept_bytes(&self) -> usize {
        let kept = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        kept.iter().map(|b| b.capacity() * size_of::<f32>()).sum()
    }
}

impl Clone for BufferPool {
    /// A clone has the same bound and starts with no buffers of its own.
    fn clone(&self) -> Self {
        Self::new(self.max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn takes_the_smallest_buffer_that_fits() {
        let pool = BufferPool::new(4);
        pool.give(Vec::with_capacity(100));
        pool.give(Vec::with_capacity(10));
        pool.give(Vec::with_capacity(50));
        assert_eq!(pool.take(40).capacity(), 50);
        assert_eq!(pool.take(5).capacity(), 10);
        // Nothing fits: a new buffer, the kept one stays for a later take.
        assert_eq!(pool.take(1000).capacity(), 0);
        assert_eq!(pool.take(1).capacity(), 100);
        assert_eq!(pool.take(1).capacity(), 0);
    }

    #[test]
    fn keeps_at_most_its_bound_and_the_largest_buffers() {
        let pool = BufferPool::new(2);
        for _ in 0..5 {
            pool.give(vec![0.0; 8]);
        }
        assert_eq!(pool.kept_bytes(), 2 * 8 * 4);
        pool.give(vec![0.0; 100]);
        pool.give(vec![0.0; 4]);
        assert_eq!(pool.kept_bytes(), (100 + 8) * 4);
        let none = BufferPool::none();
        none.give(vec![0.0; 8]);
        assert_eq!(none.kept_bytes(), 0);
    }
}

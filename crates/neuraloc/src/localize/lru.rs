//! A cache of values keyed by an index, filled on first use, within a memory budget: when a new
//! value does not fit, the least recently used ones are dropped (and computed again if they are
//! needed again). It holds the keyframes' rendered candidates and a building's resident
//! submaps. The newest entry is always kept, so a budget smaller than one value degrades to no
//! reuse, not to failure. Concurrent callers may compute the same value twice; the first one
//! stored wins (the results are identical).
//!
//! Written here rather than taken from the `lru` crate: that one bounds the number of entries,
//! not their bytes, and entries here differ in size by orders of magnitude.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// What a cached value costs in memory.
pub trait Weighed {
    /// Bytes held on the heap (what the budget counts).
    fn heap_bytes(&self) -> usize;
}

/// See the module doc.
pub struct LruCache<V> {
    budget_bytes: usize,
    state: Mutex<CacheState<V>>,
}

struct CacheState<V> {
    slots: HashMap<usize, CacheSlot<V>>,
    bytes: usize,
    /// Advances on every hit and insertion; a slot's `last_used` is the clock at its last use.
    clock: u64,
}

impl<V> Default for CacheState<V> {
    fn default() -> Self {
        Self {
            slots: HashMap::new(),
            bytes: 0,
            clock: 0,
        }
    }
}

impl<V> CacheState<V> {
    /// Advances the clock; the value, marked as just used, if held.
    fn touch(&mut self, key: usize) -> Option<Arc<V>> {
        self.clock += 1;
        let now = self.clock;
        let slot = self.slots.get_mut(&key)?;
        slot.last_used = now;
        Some(slot.value.clone())
    }
}

struct CacheSlot<V> {
    value: Arc<V>,
    bytes: usize,
    last_used: u64,
}

impl<V: Weighed> LruCache<V> {
    /// An empty cache that holds at most `budget_bytes` of values (and always the newest).
    pub fn with_budget(budget_bytes: usize) -> Self {
        Self {
            budget_bytes,
            state: Mutex::default(),
        }
    }

    /// The value of `key`, computed (outside the lock) when it is not held.
    pub fn get_or_compute(
        &self,
        key: usize,
        compute: impl FnOnce() -> Result<V, String>,
    ) -> Result<Arc<V>, String> {
        if let Some(c) = self.state.lock().expect("cache lock").touch(key) {
            return Ok(c);
        }
        // Computed outside the lock so that other keys are not blocked meanwhile.
        let value = Arc::new(compute()?);
        let mut st = self.state.lock().expect("cache lock");
        if let Some(first) = st.touch(key) {
            return Ok(first);
        }
        let now = st.clock;
        let bytes = value.heap_bytes();
        st.bytes += bytes;
        st.slots.insert(
            key,
            CacheSlot {
                value: value.clone(),
                bytes,
                last_used: now,
            },
        );
        while st.bytes > self.budget_bytes && st.slots.len() > 1 {
            let oldest = st
                .slots
                .iter()
                .filter(|(k, _)| **k != key)
                .min_by_key(|(_, slot)| slot.last_used)
                .map(|(k, _)| *k)
                .expect("more than one slot");
            let dropped = st.slots.remove(&oldest).expect("slot present");
            st.bytes -= dropped.bytes;
        }
        Ok(value)
    }

    /// Entries held.
    pub fn len(&self) -> usize {
        self.state.lock().expect("cache lock").slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Memory held by the cached values.
    pub fn bytes(&self) -> usize {
        self.state.lock().expect("cache lock").bytes
    }

    /// The keys held, in increasing order.
    pub fn keys(&self) -> Vec<usize> {
        let mut k: Vec<usize> = self
            .state
            .lock()
            .expect("cache lock")
            .slots
            .keys()
            .copied()
            .collect();
        k.sort_unstable();
        k
    }

    pub fn budget_bytes(&self) -> usize {
        self.budget_bytes
    }
}

//! The buffers localization keeps on its threads from one query to the next (merged
//! candidates, score blocks, packed panels, the field's band-rendering workspace), and their
//! release. A service keeps them: a fresh multi-megabyte buffer is mapped and faulted in anew
//! for every query. A process that localizes in phases (mapping: each submap's keyframe
//! corrections, then the next submap's training; the look-alike pass) releases them when a
//! phase ends, or the next phase's peak memory carries them: on a 4-room building they were
//! 26 MiB of the peak of a later submap's training (heaptrack, 2026-12-25).

/// Drops the kept buffers of every rayon worker thread and of the calling thread, then hands
/// what was freed back to the system.
pub fn release_thread_spares() {
    fn release_here() {
        super::candidates::release_spare_merged();
        super::graph::release_spare_buffers();
        neuraloc_field::field::release_spare_workspace();
    }
    rayon::broadcast(|_| release_here());
    release_here();
    neuraloc_util::process::release_freed_memory();
}

#[cfg(test)]
mod tests {
    use super::release_thread_spares;
    use crate::localize::candidates::{spare_merged_bytes, AttemptCandidates, Candidates};
    use crate::localize::graph::{build_graph, spare_buffer_bytes, Side};
    use crate::localize::GraphConfig;
    use nalgebra::Point3;
    use std::sync::Arc;

    fn keyframe_candidates(first_id: u32, n: usize, dim: usize) -> Arc<Candidates> {
        let mut desc = vec![0.0f32; n * dim];
        for (i, row) in desc.chunks_mut(dim).enumerate() {
            row[i % dim] = 1.0;
        }
        Arc::new(Candidates {
            ids: (first_id..first_id + n as u32).collect(),
            points: vec![Point3::new(0.0, 0.0, 1.0); n],
            desc,
            desc_dim: dim,
            ctx: Vec::new(),
            ctx_dim: 0,
        })
    }

    #[test]
    fn released_spares_hold_nothing_on_any_thread_of_the_pool() {
        // A pool of its own: the other tests' localizations on the global pool keep spares
        // of their own meanwhile.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            let graph_bytes = || {
                rayon::broadcast(|_| spare_buffer_bytes())
                    .iter()
                    .sum::<usize>()
            };
            let dim = 8;
            let (a, b) = (
                keyframe_candidates(0, 300, dim),
                keyframe_candidates(200, 300, dim),
            );
            let merged = AttemptCandidates::of(&[a, b]);
            assert_eq!(merged.len(), 500);
            let query = keyframe_candidates(0, 40, dim);
            fn side(c: &Candidates) -> Side<'_> {
                Side {
                    desc: &c.desc,
                    desc_dim: c.desc_dim,
                    ctx: &[],
                    ctx_dim: 0,
                }
            }
            let cfg = GraphConfig {
                use_context: false,
                context_filter: false,
                ..GraphConfig::default()
            };
            build_graph(side(&query), side(&merged), &cfg).unwrap();
            drop(merged);
            assert!(
                spare_merged_bytes() > 500 * dim * 4,
                "the merge storage is kept"
            );
            assert!(graph_bytes() > 0, "the score blocks are kept");

            release_thread_spares();
            assert_eq!(spare_merged_bytes(), 0);
            assert_eq!(graph_bytes(), 0);
        });
    }
}

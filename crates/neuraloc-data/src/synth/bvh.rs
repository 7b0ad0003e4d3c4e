//! A bounding-volume hierarchy over axis-aligned boxes, so that the signed distance to a
//! scene of hundreds of boxes (the synthetic building's solids) is found without testing every
//! box. Built once by median splits along the widest axis of the box centres; a query skips
//! the nodes that cannot beat the best answer so far, so results are exactly those of testing
//! every box.

use nalgebra::Point3;

use super::geometry::Aabb;

/// Boxes per leaf: small, because a box test costs about as much as a node test.
const LEAF_SIZE: usize = 2;

#[derive(Debug, Clone, PartialEq)]
struct Node {
    bounds: Aabb,
    /// Leaf: the first of `count` items in `order`; inner node: the left child (the right one
    /// follows it).
    first: u32,
    count: u32,
}

/// The hierarchy over a fixed list of boxes (indices into that list).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

fn union(boxes: &[Aabb], items: &[u32]) -> Aabb {
    let mut b = Aabb {
        min: [f64::INFINITY; 3],
        max: [f64::NEG_INFINITY; 3],
    };
    for &i in items {
        let x = &boxes[i as usize];
        for a in 0..3 {
            b.min[a] = b.min[a].min(x.min[a]);
            b.max[a] = b.max[a].max(x.max[a]);
        }
    }
    b
}

impl Bvh {
    pub(crate) fn build(boxes: &[Aabb]) -> Self {
        let mut bvh = Bvh {
            nodes: Vec::with_capacity(2 * boxes.len().max(1)),
            order: (0..boxes.len() as u32).collect(),
        };
        bvh.nodes.push(Node {
            bounds: union(boxes, &bvh.order),
            first: 0,
            count: boxes.len() as u32,
        });
        bvh.split(boxes, 0);
        bvh
    }

    fn split(&mut self, boxes: &[Aabb], node: usize) {
        let (first, count) = (
            self.nodes[node].first as usize,
            self.nodes[node].count as usize,
        );
        if count <= LEAF_SIZE {
            return;
        }
        let centre = |i: u32, a: usize| {
            let b = &boxes[i as usize];
            b.min[a] + b.max[a]
        };
        let items = &mut self.order[first..first + count];
        let axis = (0..3)
            .max_by(|&a, &b| {
                let spread = |a: usize| {
                    let (lo, hi) = items
                        .iter()
                        .fold((f64::INFINITY, f64::NEG_INFINITY), |m, &i| {
                            (m.0.min(centre(i, a)), m.1.max(centre(i, a)))
                        });
                    hi - lo
                };
                spread(a).total_cmp(&spread(b))
            })
            .unwrap_or(0);
        let half = count / 2;
        // Ties broken by index, so that the tree (and the order of equal hits) is reproducible.
        items.select_nth_unstable_by(half, |&i, &j| {
            centre(i, axis).total_cmp(&centre(j, axis)).then(i.cmp(&j))
        });
        let left = self.nodes.len();
        for (start, n) in [(first, half), (first + half, count - half)] {
            self.nodes.push(Node {
                bounds: union(boxes, &self.order[start..start + n]),
                first: start as u32,
                count: n as u32,
            });
        }
        self.nodes[node].first = left as u32;
        self.nodes[node].count = 0;
        self.split(boxes, left);
        self.split(boxes, left + 1);
    }

    /// The minimum of `distance(item)` over all items, visiting only nodes whose box's signed
    /// distance is below the best so far: valid when `distance` is an item's box signed
    /// distance (or a quantity no smaller), because a box's signed distance is never below its
    /// enclosing box's.
    pub(crate) fn min_distance(
        &self,
        p: &Point3<f64>,
        mut distance: impl FnMut(u32) -> f64,
    ) -> f64 {
        let mut best = f64::INFINITY;
        if self.order.is_empty() {
            return best;
        }
        let mut stack = [0u32; 64];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let n = &self.nodes[stack[top] as usize];
            if n.bounds.signed_distance(p) >= best {
                continue;
            }
            if n.count > 0 {
                for &item in &self.order[n.first as usize..(n.first + n.count) as usize] {
                    best = best.min(distance(item));
                }
            } else {
                stack[top] = n.first;
                stack[top + 1] = n.first + 1;
                top += 2;
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxes() -> Vec<Aabb> {
        // A deterministic scatter of boxes of many sizes.
        (0..40)
            .map(|i| {
                let f = i as f64;
                let c = [
                    (f * 1.37).sin() * 5.0,
                    (f * 0.71).cos() * 4.0,
                    (f * 0.23).sin() * 2.0,
                ];
                let h = [
                    0.1 + 0.4 * (f * 0.5).sin().abs(),
                    0.2 + 0.3 * (f * 0.9).cos().abs(),
                    0.1 + 0.2 * (f * 1.3).sin().abs(),
                ];
                Aabb {
                    min: [c[0] - h[0], c[1] - h[1], c[2] - h[2]],
                    max: [c[0] + h[0], c[1] + h[1], c[2] + h[2]],
                }
            })
            .collect()
    }

    #[test]
    fn min_distance_agrees_with_brute_force() {
        let bs = boxes();
        let bvh = Bvh::build(&bs);
        for k in 0..300 {
            let f = k as f64;
            let p = Point3::new(
                (f * 0.37).sin() * 7.0,
                (f * 0.19).cos() * 6.0,
                3.0 * (f * 0.11).sin(),
            );
            let brute = bs
                .iter()
                .map(|b| b.signed_distance(&p))
                .fold(f64::INFINITY, f64::min);
            let fast = bvh.min_distance(&p, |i| bs[i as usize].signed_distance(&p));
            assert_eq!(brute, fast, "point {k}");
        }
    }
}

//! Reinsertion: moving subtrees to where they cost least, after Bittner, Hapala & Havran,
//! "Fast Insertion-Based Optimization of Bounding Volume Hierarchies" (CGF 2013), in the
//! parallel batched form of Meister & Bittner, "Parallel Reinsertion for Bounding Volume
//! Hierarchy Optimization" (CGF 2018) as CPU libraries do it (madmann91/bvh, obvhs).
//!
//! Taking a node `X` out of the tree removes its parent `P` (its sibling takes `P`'s place) and
//! shrinks `P`'s ancestors; putting it back next to a node `Y` adds a parent `N = X ∪ Y` in
//! `Y`'s place and grows `Y`'s ancestors. The best `Y` for `X` is found by branch and bound:
//! going up from `P`, each ancestor's other subtree is searched top-down, pruned where even the
//! unavoidable cost `SA(X)` of the new node exceeds the best gain found.
//!
//! Each round picks a batch of the nodes that seem worst placed (by Bittner et al.'s combined
//! inefficiency measure of their parent; the first round
//! [`Reinsertion::batch_fraction`] of all nodes, round `k` that divided by `2k + 1`, as obvhs
//! does), searches their best moves in parallel on the unchanged tree, and applies them
//! serially, best first. Moves found on the same tree can conflict, so each is re-checked when
//! applied: it is skipped when a node it changes was changed by an earlier move of the round,
//! or when the target now lies inside the moved subtree; it is undone when the exact change of
//! the SAH cost (summed in `f64` over the nodes it changed, the terms of
//! [`crate::bvh::Bvh2::sah_cost`]) is not negative or when the tree would get deeper than
//! [`crate::build::MAX_TREE_DEPTH`]. So every applied move lowers the cost and the tree stays
//! valid.
//!
//! Moves work in place on the flat layout (the pair of `X` and its sibling becomes the pair
//! `X`, `Y`; the sibling's record goes to `P`'s slot, `N` to `Y`'s), with a parent array made
//! once. At the end the tree is laid out depth first again and its leaves collapsed by SAH,
//! which can only lower the cost further. The result depends only on the input and the options
//! (not on the thread count), unless the time budget cuts a run short.

use crate::build::{BuildOptions, MAX_TREE_DEPTH};
use crate::bvh::{Bvh2, Bvh2Node, SahCost, node_cost};
use envoy_math::Aabb;
use rayon::prelude::*;
use std::time::{Duration, Instant};

/// Settings of the reinsertion optimizer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reinsertion {
    /// Rounds of search-then-apply.
    pub rounds: u32,
    /// Fraction of the nodes searched in the first round (later rounds taper off).
    pub batch_fraction: f32,
    /// Stop before a new round once this much time has passed since the start. A run that
    /// hits the budget depends on the machine's speed, so is no longer deterministic.
    pub time_budget: Option<Duration>,
}

impl Default for Reinsertion {
    fn default() -> Self {
        Self {
            rounds: 8,
            batch_fraction: 0.05,
            time_budget: None,
        }
    }
}

/// What one [`optimize`] run did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReinsertionReport {
    /// Rounds run.
    pub rounds: u32,
    /// Moves searched.
    pub searched: usize,
    /// Moves applied (each lowered the cost).
    pub applied: usize,
}

/// A parent index that no node has: the root's.
const NO_PARENT: u32 = u32::MAX;

/// Improves `tree` by reinsertion with `settings`, then lays it out depth first with SAH leaf
/// collapse by `options` (clamped). A valid tree stays valid, holds the same primitives and
/// never costs more (by [`Bvh2::sah_cost`] with `options.sah`).
pub fn optimize(
    tree: &mut Bvh2,
    options: &BuildOptions,
    settings: &Reinsertion,
) -> ReinsertionReport {
    let start = Instant::now();
    let mut report = ReinsertionReport::default();
    if tree.nodes.len() < 5 {
        return report;
    }
    let options = options.clamped();
    let mut state = State::new(std::mem::take(tree), options.sah);
    if state.heights[0] > MAX_TREE_DEPTH {
        // Deeper than any builder makes: left as it is.
        *tree = state.tree;
        return report;
    }
    for round in 0..settings.rounds {
        if settings.time_budget.is_some_and(|b| start.elapsed() >= b) {
            break;
        }
        let fraction = settings.batch_fraction.clamp(0.0, 1.0) / (2 * round + 1) as f32;
        let batch = ((state.tree.nodes.len() as f32 * fraction) as usize).max(1);
        let moves = state.search(batch);
        report.searched += moves.len();
        report.applied += state.apply(&moves);
        report.rounds += 1;
    }
    crate::build::leaf_collapse::collapse_into(
        &state.tree,
        &options,
        &mut Default::default(),
        tree,
    );
    report
}

/// A move found by the search: `from`'s subtree next to `to`, lowering the summed half-area of
/// the internal nodes by about `gain`.
#[derive(Clone, Copy)]
struct Move {
    from: u32,
    to: u32,
    gain: f32,
}

struct State {
    tree: Bvh2,
    parents: Vec<u32>,
    /// Height of each slot's subtree, in nodes.
    heights: Vec<u32>,
    sah: SahCost,
    /// Per slot: changed by a move of this round.
    touched: Vec<bool>,
    /// Undo logs of the move being applied: old records (with heights) and old parents.
    node_log: Vec<(u32, Bvh2Node, u32)>,
    parent_log: Vec<(u32, u32)>,
}

impl State {
    fn new(tree: Bvh2, sah: SahCost) -> Self {
        let n = tree.nodes.len();
        let mut parents = vec![NO_PARENT; n];
        let mut heights = vec![1u32; n];
        // Post-order by an explicit stack: (node, children done?).
        let mut stack = vec![(0u32, false)];
        while let Some((i, done)) = stack.pop() {
            let nd = tree.nodes[i as usize];
            if nd.is_leaf() {
                continue;
            }
            let (l, r) = (nd.first, nd.first + 1);
            if done {
                heights[i as usize] = 1 + heights[l as usize].max(heights[r as usize]);
            } else {
                parents[l as usize] = i;
                parents[r as usize] = i;
                stack.extend([(i, true), (l, false), (r, false)]);
            }
        }
        Self {
            tree,
            parents,
            heights,
            sah,
            touched: vec![false; n],
            node_log: Vec::new(),
            parent_log: Vec::new(),
        }
    }

    #[inline(always)]
    fn sibling(&self, i: u32) -> u32 {
        let first = self.tree.nodes[self.parents[i as usize] as usize].first;
        if i == first { first + 1 } else { first }
    }

    /// The best moves of the `batch` nodes that seem worst placed ([`State::misplacement`];
    /// never the root or its children), best first.
    fn search(&self, batch: usize) -> Vec<Move> {
        let nodes = &self.tree.nodes;
        let mut cands: Vec<(f32, u32)> = (1..nodes.len() as u32)
            .into_par_iter()
            .with_min_len(1 << 12)
            .filter(|&i| self.parents[i as usize] != 0)
            .map(|i| (self.misplacement(i), i))
            .collect();
        let by_area = |a: &(f32, u32), b: &(f32, u32)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        let batch = batch.min(cands.len());
        if batch == 0 {
            return Vec::new();
        }
        if batch < cands.len() {
            cands.select_nth_unstable_by(batch - 1, by_area);
            cands.truncate(batch);
        }
        let mut moves: Vec<Move> = cands
            .par_iter()
            .map_init(Vec::new, |stack, &(_, i)| self.best_move(i, stack))
            .filter(|m| m.gain > 0.0)
            .collect();
        moves.sort_unstable_by(|a, b| b.gain.total_cmp(&a.gain).then(a.from.cmp(&b.from)));
        moves
    }

    /// How badly `x` seems placed: Bittner et al.'s combined inefficiency measure
    /// `m_sum · m_min · m_area` of its parent `P`, `SA(P)³ / (½ (SA(X) + SA(S)) · min(SA(X),
    /// SA(S)))` with `S` the sibling: large when `P`'s box is much larger than its children's
    /// (they do not belong together) and `P` is large.
    fn misplacement(&self, x: u32) -> f32 {
        let nodes = &self.tree.nodes;
        let ap = nodes[self.parents[x as usize] as usize].bounds.half_area();
        let ax = nodes[x as usize].bounds.half_area();
        let as_ = nodes[self.sibling(x) as usize].bounds.half_area();
        let m = ap * ap * ap / (0.5 * (ax + as_) * ax.min(as_));
        if m.is_nan() { 0.0 } else { m }
    }

    /// Branch-and-bound search for where `x` lowers the summed internal half-area most.
    fn best_move(&self, x: u32, stack: &mut Vec<(f32, u32)>) -> Move {
        let nodes = &self.tree.nodes;
        let bx = nodes[x as usize].bounds;
        let ax = bx.half_area();
        let parent = self.parents[x as usize];
        let mut best = Move {
            from: x,
            to: 0,
            gain: 0.0,
        };
        // Gain so far: the parent's area (it is removed) plus the shrinking of the ancestors
        // above the current pivot.
        let mut removed = nodes[parent as usize].bounds.half_area();
        let mut sibling = self.sibling(x);
        let mut pivot = parent;
        let mut pivot_box = nodes[sibling as usize].bounds;
        loop {
            stack.clear();
            stack.push((removed, sibling));
            while let Some((gain_above, y)) = stack.pop() {
                // Any move in here still pays SA(N) ≥ SA(X).
                if gain_above - ax <= best.gain {
                    continue;
                }
                let ny = &nodes[y as usize];
                let merged = ny.bounds.union_finite(bx).half_area();
                let gain = gain_above - merged;
                if gain > best.gain {
                    (best.to, best.gain) = (y, gain);
                }
                if !ny.is_leaf() {
                    // Below `y`, `y` itself grows to hold X.
                    let below = gain + ny.bounds.half_area();
                    stack.push((below, ny.first + 1));
                    stack.push((below, ny.first));
                }
            }
            if pivot != parent {
                pivot_box = pivot_box.union_finite(nodes[sibling as usize].bounds);
                removed += nodes[pivot as usize].bounds.half_area() - pivot_box.half_area();
            }
            if pivot == 0 {
                break;
            }
            sibling = self.sibling(pivot);
            pivot = self.parents[pivot as usize];
        }
        if best.to == self.sibling(x) || best.to == parent {
            best.gain = 0.0;
        }
        best
    }

    /// Applies `moves` in order, skipping conflicting, invalid and unprofitable ones; returns
    /// how many were applied.
    fn apply(&mut self, moves: &[Move]) -> usize {
        self.touched.fill(false);
        let mut applied = 0;
        for m in moves {
            let (x, y) = (m.from, m.to);
            let p = self.parents[x as usize];
            if p == NO_PARENT || y == p || y == self.sibling(x) {
                continue;
            }
            let conflict = [x, self.sibling(x), p, y, self.parents[y as usize]];
            if conflict
                .iter()
                .any(|&c| c == NO_PARENT || self.touched[c as usize])
            {
                continue;
            }
            // The target must not lie inside the moved subtree; its depth bounds the new one.
            let mut depth = 1;
            let mut a = y;
            let mut inside = false;
            while a != 0 {
                a = self.parents[a as usize];
                inside |= a == x;
                depth += 1;
            }
            let h = self.heights[x as usize].max(self.heights[y as usize]);
            if inside || depth + h > MAX_TREE_DEPTH {
                continue;
            }
            let delta = self.reinsert(x, y);
            if delta < 0.0 {
                for c in conflict {
                    self.touched[c as usize] = true;
                }
                applied += 1;
            } else {
                self.undo();
            }
        }
        applied
    }

    /// Writes `rec` (with height `h`) to slot `i`, logging the old one, and returns the change
    /// of that slot's cost term.
    fn set(&mut self, i: u32, rec: Bvh2Node, h: u32) -> f64 {
        let old = self.tree.nodes[i as usize];
        self.node_log.push((i, old, self.heights[i as usize]));
        self.tree.nodes[i as usize] = rec;
        self.heights[i as usize] = h;
        node_cost(&rec, self.sah) - node_cost(&old, self.sah)
    }

    fn set_parent(&mut self, i: u32, p: u32) {
        self.parent_log.push((i, self.parents[i as usize]));
        self.parents[i as usize] = p;
    }

    /// Points the children of the record now in slot `at` back to it.
    fn relink(&mut self, at: u32) {
        let nd = self.tree.nodes[at as usize];
        if !nd.is_leaf() {
            self.set_parent(nd.first, at);
            self.set_parent(nd.first + 1, at);
        }
    }

    /// Moves `x` next to `y` (see the module documentation) and refits; returns the exact
    /// change of the summed cost terms.
    fn reinsert(&mut self, x: u32, y: u32) -> f64 {
        self.node_log.clear();
        self.parent_log.clear();
        let s = self.sibling(x);
        let p = self.parents[x as usize];
        let (rec_s, h_s) = (self.tree.nodes[s as usize], self.heights[s as usize]);
        let (rec_y, h_y) = (self.tree.nodes[y as usize], self.heights[y as usize]);
        let rec_x = self.tree.nodes[x as usize];
        let h_x = self.heights[x as usize];
        let pair = x.min(s);
        let mut delta = 0.0;
        let n = Bvh2Node::internal(rec_x.bounds.union_finite(rec_y.bounds), pair);
        delta += self.set(y, n, 1 + h_x.max(h_y));
        delta += self.set(s, rec_y, h_y);
        delta += self.set(p, rec_s, h_s);
        self.relink(s);
        self.relink(p);
        self.set_parent(s, y);
        self.set_parent(x, y);
        delta += self.refit(self.parents[y as usize]);
        delta += self.refit(self.parents[p as usize]);
        delta
    }

    /// Recomputes boxes and heights from `i` up to the root, stopping where nothing changes.
    fn refit(&mut self, mut i: u32) -> f64 {
        let mut delta = 0.0;
        while i != NO_PARENT {
            let nd = self.tree.nodes[i as usize];
            let (l, r) = (nd.first as usize, nd.first as usize + 1);
            let b: Aabb = self.tree.nodes[l]
                .bounds
                .union_finite(self.tree.nodes[r].bounds);
            let h = 1 + self.heights[l].max(self.heights[r]);
            if b == nd.bounds && h == self.heights[i as usize] {
                break;
            }
            delta += self.set(i, Bvh2Node::internal(b, nd.first), h);
            i = self.parents[i as usize];
        }
        delta
    }

    /// Restores everything the last [`State::reinsert`] changed.
    fn undo(&mut self) {
        while let Some((i, rec, h)) = self.node_log.pop() {
            self.tree.nodes[i as usize] = rec;
            self.heights[i as usize] = h;
        }
        while let Some((i, p)) = self.parent_log.pop() {
            self.parents[i as usize] = p;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::test_support::random_boxes;
    use crate::build::{Builder, build_bvh2};

    #[test]
    fn reinsertion_never_raises_the_cost_and_keeps_trees_valid() {
        for n in [0, 1, 2, 3, 5, 40, 3000, 30_000] {
            let boxes = random_boxes(n, 7 + n as u64);
            // Every builder with its tuned constants, and the LBVH with the textbook ones too.
            let textbook_lbvh = BuildOptions {
                sah: SahCost::default(),
                ..BuildOptions::with_builder(Builder::Lbvh)
            };
            let all = Builder::ALL.iter().map(|&b| BuildOptions::with_builder(b));
            for opts in all.chain([textbook_lbvh]) {
                let builder = opts.builder;
                let mut tree = build_bvh2(&boxes, &opts);
                let before = tree.sah_cost(opts.sah);
                let report = optimize(&mut tree, &opts, &Reinsertion::default());
                let mut ids = tree.prim_indices.clone();
                if builder.splits_primitives() {
                    // Leaves hold clipped parts; a primitive may be in several.
                    tree.validate_clipped(Some(&boxes)).unwrap();
                    ids.sort_unstable();
                    ids.dedup();
                } else {
                    tree.validate(Some(&boxes)).unwrap();
                    ids.sort_unstable();
                }
                assert_eq!(ids, (0..n as u32).collect::<Vec<_>>());
                let after = tree.sah_cost(opts.sah);
                assert!(
                    after <= before * (1.0 + 1e-9),
                    "{builder}: {before} → {after}"
                );
                assert!(tree.depth() <= MAX_TREE_DEPTH as usize);
                if n >= 3000 && builder == Builder::Lbvh {
                    assert!(report.applied > 0, "{report:?}");
                    // Costed per pack, leaves of up to 4 cost alike and moves gain less.
                    let gain = if opts.sah == SahCost::default() {
                        0.99
                    } else {
                        0.995
                    };
                    assert!(after < before * gain, "lbvh {before} → {after}");
                }
            }
        }
    }

    #[test]
    fn reinsertion_through_build_options_is_deterministic() {
        let boxes = random_boxes(50_000, 12);
        let opts = BuildOptions {
            optimize: Some(Reinsertion::default()),
            ..BuildOptions::with_builder(Builder::Ploc)
        };
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| build_bvh2(&boxes, &opts))
        };
        let (a, b) = (run(1), run(2));
        assert_eq!(a.nodes, b.nodes);
        assert_eq!(a.prim_indices, b.prim_indices);
        let plain = build_bvh2(&boxes, &BuildOptions::with_builder(Builder::Ploc));
        assert!(a.sah_cost(opts.sah) <= plain.sah_cost(opts.sah) * (1.0 + 1e-9));
    }
}

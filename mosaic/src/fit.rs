//! The global fit: tile positions that best agree, in the least-squares
//! sense, with every accepted pairwise offset, one tile anchored at its
//! stage position (the global optimisation of Fiji Stitching / MIST; ASHLAR
//! places tiles along a spanning tree instead). Edges whose residual after
//! the fit exceeds a limit are dropped one at a time, worst first, and the
//! fit is repeated.
//!
//! Tiles outside the anchor's connected group are placed like ASHLAR's
//! `fit_model`: an affine map from stage to fitted positions, estimated on
//! the anchor's group, predicts where they are (a group registered among
//! itself moves as one block onto the prediction).

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// One measured pairwise offset: `position[b] - position[a] ≈ offset`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Edge {
    pub a: usize,
    pub b: usize,
    pub offset: [f64; 2],
    pub weight: f64,
}

/// How a tile's final position was decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TilePlacedBy {
    /// The anchor: kept at its stage position.
    Anchor,
    /// Fitted from the accepted overlaps of the anchor's connected group.
    Registered,
    /// Registered among a group not connected to the anchor; the group was
    /// placed as a whole by the stage model.
    RegisteredGroup,
    /// No accepted overlap: placed by the stage model alone.
    StageModel,
}

/// The affine map from stage to fitted positions (pixels):
/// `fitted = offset + matrix * (stage - centre) + centre`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StageModel {
    /// `[x, y]` in pixels, the point the matrix acts around.
    pub centre_px: [f64; 2],
    /// Row-major 2 x 2: `[[xx, xy], [yx, yy]]`; the identity for a stage
    /// whose steps are exact.
    pub matrix: [[f64; 2]; 2],
    /// `[x, y]` in pixels, the translation at the centre.
    pub offset_px: [f64; 2],
    /// Which model was fitted.
    pub kind: StageModelKind,
}

/// The kind of [`StageModel`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageModelKind {
    /// A common shift only: fewer than three registered tiles, or collinear.
    Translation,
    /// Scale, shear and rotation of the stage axes too.
    Affine,
}

impl StageModel {
    fn identity() -> Self {
        Self {
            centre_px: [0.0, 0.0],
            matrix: [[1.0, 0.0], [0.0, 1.0]],
            offset_px: [0.0, 0.0],
            kind: StageModelKind::Translation,
        }
    }

    /// Where the model puts a tile the stage put at `stage_px`.
    pub fn predict(&self, stage_px: [f64; 2]) -> [f64; 2] {
        let d = [
            stage_px[0] - self.centre_px[0],
            stage_px[1] - self.centre_px[1],
        ];
        [
            self.centre_px[0]
                + self.offset_px[0]
                + self.matrix[0][0] * d[0]
                + self.matrix[0][1] * d[1],
            self.centre_px[1]
                + self.offset_px[1]
                + self.matrix[1][0] * d[0]
                + self.matrix[1][1] * d[1],
        ]
    }
}

/// The outcome of the global fit.
#[derive(Debug, Clone)]
pub(crate) struct Fit {
    pub positions: Vec<[f64; 2]>,
    pub placed_by: Vec<TilePlacedBy>,
    /// Connected group of each tile (0 = the anchor's).
    pub group: Vec<usize>,
    pub anchor: usize,
    /// Indices into the edge list of edges dropped for their residual.
    pub dropped: Vec<usize>,
    pub model: StageModel,
}

/// Fit positions for `nominal.len()` tiles from `edges`; `anchor` if given,
/// else the most central tile of the largest connected group, keeps its
/// stage position.
pub(crate) fn fit_positions(
    nominal: &[[f64; 2]],
    edges: &[Edge],
    anchor: Option<usize>,
    max_residual_px: f64,
) -> Fit {
    let n = nominal.len();
    let mut active = vec![true; edges.len()];
    let mut dropped = Vec::new();
    loop {
        let groups = connected_groups(n, edges, &active);
        let main = match anchor {
            Some(a) => groups.iter().position(|g| g.contains(&a)).unwrap_or(0),
            None => largest_group(&groups),
        };
        let anchor = anchor.unwrap_or_else(|| most_central(&groups[main], nominal));
        let mut positions = nominal.to_vec();
        for (gi, g) in groups.iter().enumerate() {
            if g.len() < 2 {
                continue;
            }
            let reference = if gi == main {
                anchor
            } else {
                most_central(g, nominal)
            };
            solve_group(g, reference, nominal, edges, &active, &mut positions);
        }
        // Worst residual among the active edges.
        let worst = edges
            .iter()
            .enumerate()
            .filter(|(i, _)| active[*i])
            .map(|(i, e)| (i, residual(e, &positions)))
            .fold(None, |acc: Option<(usize, f64)>, (i, r)| match acc {
                Some((_, best)) if best >= r => acc,
                _ => Some((i, r)),
            });
        if let Some((i, r)) = worst
            && r > max_residual_px
        {
            active[i] = false;
            dropped.push(i);
            continue;
        }
        return place_the_rest(nominal, groups, main, anchor, positions, dropped);
    }
}

/// `|position[b] - position[a] - offset|` for one edge.
pub(crate) fn residual(e: &Edge, positions: &[[f64; 2]]) -> f64 {
    let dx = positions[e.b][0] - positions[e.a][0] - e.offset[0];
    let dy = positions[e.b][1] - positions[e.a][1] - e.offset[1];
    dx.hypot(dy)
}

fn place_the_rest(
    nominal: &[[f64; 2]],
    groups: Vec<Vec<usize>>,
    main: usize,
    anchor: usize,
    mut positions: Vec<[f64; 2]>,
    dropped: Vec<usize>,
) -> Fit {
    let n = nominal.len();
    let model = fit_stage_model(&groups[main], nominal, &positions);
    let mut placed_by = vec![TilePlacedBy::StageModel; n];
    let mut group_of = vec![0; n];
    // Group 0 is the anchor's; the others keep their order.
    let order: Vec<usize> = std::iter::once(main)
        .chain((0..groups.len()).filter(|&g| g != main))
        .collect();
    for (label, &gi) in order.iter().enumerate() {
        let g = &groups[gi];
        for &t in g {
            group_of[t] = label;
        }
        if gi == main {
            for &t in g {
                placed_by[t] = TilePlacedBy::Registered;
            }
            placed_by[anchor] = TilePlacedBy::Anchor;
            continue;
        }
        // Move the group as one block onto the model's prediction.
        let mut shift = [0.0, 0.0];
        for &t in g {
            let p = model.predict(nominal[t]);
            shift[0] += p[0] - positions[t][0];
            shift[1] += p[1] - positions[t][1];
        }
        let k = g.len() as f64;
        for &t in g {
            positions[t][0] += shift[0] / k;
            positions[t][1] += shift[1] / k;
            placed_by[t] = if g.len() > 1 {
                TilePlacedBy::RegisteredGroup
            } else {
                TilePlacedBy::StageModel
            };
        }
    }
    Fit {
        positions,
        placed_by,
        group: group_of,
        anchor,
        dropped,
        model,
    }
}

/// Least squares within one connected group, `reference` fixed at its
/// stage position: the weighted graph Laplacian with the reference row
/// and column eliminated, solved by Cholesky (it is positive definite for a
/// connected group).
fn solve_group(
    group: &[usize],
    reference: usize,
    nominal: &[[f64; 2]],
    edges: &[Edge],
    active: &[bool],
    positions: &mut [[f64; 2]],
) {
    let mut slot = std::collections::HashMap::new();
    for &t in group.iter().filter(|&&t| t != reference) {
        let next = slot.len();
        slot.insert(t, next);
    }
    let k = slot.len();
    let mut normal = DMatrix::<f64>::zeros(k, k);
    let mut rhs_x = DVector::<f64>::zeros(k);
    let mut rhs_y = DVector::<f64>::zeros(k);
    let fixed = nominal[reference];
    for (e, _) in edges.iter().zip(active).filter(|(_, a)| **a) {
        if !(slot.contains_key(&e.a) || e.a == reference)
            || !(slot.contains_key(&e.b) || e.b == reference)
        {
            continue;
        }
        let w = e.weight;
        // w * (p_b - p_a - offset)^2
        match (slot.get(&e.a), slot.get(&e.b)) {
            (Some(&ia), Some(&ib)) => {
                normal[(ia, ia)] += w;
                normal[(ib, ib)] += w;
                normal[(ia, ib)] -= w;
                normal[(ib, ia)] -= w;
                rhs_x[ib] += w * e.offset[0];
                rhs_y[ib] += w * e.offset[1];
                rhs_x[ia] -= w * e.offset[0];
                rhs_y[ia] -= w * e.offset[1];
            }
            (None, Some(&ib)) => {
                normal[(ib, ib)] += w;
                rhs_x[ib] += w * (e.offset[0] + fixed[0]);
                rhs_y[ib] += w * (e.offset[1] + fixed[1]);
            }
            (Some(&ia), None) => {
                normal[(ia, ia)] += w;
                rhs_x[ia] += w * (fixed[0] - e.offset[0]);
                rhs_y[ia] += w * (fixed[1] - e.offset[1]);
            }
            (None, None) => {}
        }
    }
    let (x, y) = match normal.clone().cholesky() {
        Some(c) => (c.solve(&rhs_x), c.solve(&rhs_y)),
        None => {
            let lu = normal.lu();
            match (lu.solve(&rhs_x), lu.solve(&rhs_y)) {
                (Some(x), Some(y)) => (x, y),
                _ => return,
            }
        }
    };
    positions[reference] = fixed;
    for (&t, &i) in &slot {
        positions[t] = [x[i], y[i]];
    }
}

/// Affine stage model fitted on the group's tiles, or a translation if they
/// are fewer than three or collinear.
fn fit_stage_model(group: &[usize], nominal: &[[f64; 2]], fitted: &[[f64; 2]]) -> StageModel {
    let k = group.len() as f64;
    if group.is_empty() {
        return StageModel::identity();
    }
    let mut centre = [0.0, 0.0];
    let mut mean_shift = [0.0, 0.0];
    for &t in group {
        centre[0] += nominal[t][0] / k;
        centre[1] += nominal[t][1] / k;
        mean_shift[0] += (fitted[t][0] - nominal[t][0]) / k;
        mean_shift[1] += (fitted[t][1] - nominal[t][1]) / k;
    }
    let translation = StageModel {
        centre_px: centre,
        matrix: [[1.0, 0.0], [0.0, 1.0]],
        offset_px: mean_shift,
        kind: StageModelKind::Translation,
    };
    if group.len() < 3 {
        return translation;
    }
    let design = DMatrix::<f64>::from_fn(group.len(), 3, |r, c| match c {
        0 => 1.0,
        1 => nominal[group[r]][0] - centre[0],
        _ => nominal[group[r]][1] - centre[1],
    });
    let svd = design.clone().svd(true, true);
    let s = &svd.singular_values;
    let (smax, smin) = (s.max(), s.min());
    if !(smin > 1e-6 * smax) {
        return translation;
    }
    let target_x =
        DVector::from_iterator(group.len(), group.iter().map(|&t| fitted[t][0] - centre[0]));
    let target_y =
        DVector::from_iterator(group.len(), group.iter().map(|&t| fitted[t][1] - centre[1]));
    let (Ok(cx), Ok(cy)) = (svd.solve(&target_x, 1e-12), svd.solve(&target_y, 1e-12)) else {
        return translation;
    };
    StageModel {
        centre_px: centre,
        matrix: [[cx[1], cx[2]], [cy[1], cy[2]]],
        offset_px: [cx[0], cy[0]],
        kind: StageModelKind::Affine,
    }
}

/// Connected groups of tiles over the active edges, each sorted, in order of
/// their smallest tile.
fn connected_groups(n: usize, edges: &[Edge], active: &[bool]) -> Vec<Vec<usize>> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for (e, _) in edges.iter().zip(active).filter(|(_, a)| **a) {
        let (ra, rb) = (find(&mut parent, e.a), find(&mut parent, e.b));
        if ra != rb {
            parent[ra.max(rb)] = ra.min(rb);
        }
    }
    let mut by_root: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for i in 0..n {
        let r = find(&mut parent, i);
        by_root.entry(r).or_default().push(i);
    }
    by_root.into_values().collect()
}

fn largest_group(groups: &[Vec<usize>]) -> usize {
    groups
        .iter()
        .enumerate()
        .fold(
            (0, 0),
            |best, (i, g)| if g.len() > best.1 { (i, g.len()) } else { best },
        )
        .0
}

/// The tile of `group` nearest the group's mean stage position.
fn most_central(group: &[usize], nominal: &[[f64; 2]]) -> usize {
    let k = group.len() as f64;
    let cx = group.iter().map(|&t| nominal[t][0]).sum::<f64>() / k;
    let cy = group.iter().map(|&t| nominal[t][1]).sum::<f64>() / k;
    *group
        .iter()
        .min_by(|&&a, &&b| {
            let da = (nominal[a][0] - cx).hypot(nominal[a][1] - cy);
            let db = (nominal[b][0] - cx).hypot(nominal[b][1] - cy);
            da.total_cmp(&db)
        })
        .expect("groups are never empty")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3 x 3 grid, true positions = stage + a per-tile error.
    fn grid() -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let mut nominal = Vec::new();
        let mut truth = Vec::new();
        for r in 0..3 {
            for c in 0..3 {
                let n = [c as f64 * 100.0, r as f64 * 100.0];
                let err = [
                    ((r * 3 + c) as f64 * 0.7).sin() * 3.0,
                    ((r + c * 2) as f64).cos() * 2.0,
                ];
                nominal.push(n);
                truth.push([n[0] + err[0], n[1] + err[1]]);
            }
        }
        (nominal, truth)
    }

    fn edges_from(truth: &[[f64; 2]], pairs: &[(usize, usize)]) -> Vec<Edge> {
        pairs
            .iter()
            .map(|&(a, b)| Edge {
                a,
                b,
                offset: [truth[b][0] - truth[a][0], truth[b][1] - truth[a][1]],
                weight: 1.0,
            })
            .collect()
    }

    const GRID_PAIRS: [(usize, usize); 12] = [
        (0, 1),
        (1, 2),
        (3, 4),
        (4, 5),
        (6, 7),
        (7, 8),
        (0, 3),
        (3, 6),
        (1, 4),
        (4, 7),
        (2, 5),
        (5, 8),
    ];

    #[test]
    fn consistent_offsets_are_reproduced_exactly() {
        let (nominal, truth) = grid();
        let edges = edges_from(&truth, &GRID_PAIRS);
        let fit = fit_positions(&nominal, &edges, Some(0), 1.0);
        assert_eq!(fit.anchor, 0);
        assert_eq!(fit.placed_by[0], TilePlacedBy::Anchor);
        assert_eq!(fit.positions[0], nominal[0]);
        for (i, p) in fit.positions.iter().enumerate() {
            let want = [
                truth[i][0] - truth[0][0] + nominal[0][0],
                truth[i][1] - truth[0][1] + nominal[0][1],
            ];
            assert!(
                (p[0] - want[0]).abs() < 1e-9 && (p[1] - want[1]).abs() < 1e-9,
                "tile {i}"
            );
        }
        assert!(fit.dropped.is_empty());
    }

    #[test]
    fn default_anchor_is_the_centre_tile() {
        let (nominal, truth) = grid();
        let fit = fit_positions(&nominal, &edges_from(&truth, &GRID_PAIRS), None, 1.0);
        assert_eq!(fit.anchor, 4);
    }

    #[test]
    fn an_outlier_edge_is_dropped() {
        let (nominal, truth) = grid();
        let mut edges = edges_from(&truth, &GRID_PAIRS);
        edges[4].offset[0] += 9.0; // (6, 7) is wrong by 9 px
        let fit = fit_positions(&nominal, &edges, Some(0), 1.0);
        assert_eq!(fit.dropped, vec![4]);
        for e in edges
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != 4)
            .map(|(_, e)| e)
        {
            assert!(residual(e, &fit.positions) < 1e-6);
        }
    }

    #[test]
    fn unconnected_tiles_follow_the_stage_model() {
        let (nominal, _) = grid();
        // Every true position is the stage's plus a common (5, -3) px.
        let truth: Vec<_> = nominal.iter().map(|p| [p[0] + 5.0, p[1] - 3.0]).collect();
        // Tile 8 has no edge; tiles 2 and 5 only see each other.
        let pairs = [
            (0, 1),
            (3, 4),
            (6, 7),
            (0, 3),
            (3, 6),
            (1, 4),
            (4, 7),
            (2, 5),
        ];
        let edges = edges_from(&truth, &pairs);
        let fit = fit_positions(&nominal, &edges, Some(0), 1.0);
        assert_eq!(fit.placed_by[8], TilePlacedBy::StageModel);
        assert_eq!(fit.placed_by[2], TilePlacedBy::RegisteredGroup);
        assert_eq!(fit.placed_by[1], TilePlacedBy::Registered);
        // The anchor stays at the stage's position, so the model's
        // translation is zero here and the others sit at their stage
        // positions relative to it.
        for t in [2, 5, 8] {
            assert!(
                (fit.positions[t][0] - nominal[t][0]).abs() < 1e-9,
                "tile {t}"
            );
            assert!(
                (fit.positions[t][1] - nominal[t][1]).abs() < 1e-9,
                "tile {t}"
            );
        }
        assert_eq!(fit.group[0], 0);
        assert_ne!(fit.group[8], 0);
    }

    #[test]
    fn the_stage_model_captures_a_scale_error() {
        let (nominal, _) = grid();
        // The stage's steps are 2 % short: true = 1.02 * stage.
        let truth: Vec<_> = nominal.iter().map(|p| [p[0] * 1.02, p[1] * 1.02]).collect();
        let pairs: Vec<_> = GRID_PAIRS
            .iter()
            .copied()
            .filter(|&(a, b)| a != 8 && b != 8)
            .collect();
        let fit = fit_positions(&nominal, &edges_from(&truth, &pairs), Some(0), 1.0);
        assert_eq!(fit.model.kind, StageModelKind::Affine);
        assert!((fit.model.matrix[0][0] - 1.02).abs() < 1e-9);
        assert!(
            (fit.positions[8][0] - 204.0).abs() < 1e-6,
            "{:?}",
            fit.positions[8]
        );
    }
}

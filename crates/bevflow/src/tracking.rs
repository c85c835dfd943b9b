//! Following the objects of a bird's-eye view from frame to frame: matching components after
//! the ego motion, the step of an object between two frames (its centroid's, or the best
//! overlap of its cells where the grid's border hides part of it), its turn, and the motion
//! through a chain of steps.

use crate::components::Component;
use crate::grid::Grid;
use crate::homography::{apply, Homography};
use crate::warp::cell_of;

/// A match back in time: the index of the component in the frame before, and the step.
pub(crate) type Back = (usize, (f64, f64));

/// The slope of the least-squares line through the positions that `steps` (latest first)
/// link, one frame apart.
pub(crate) fn least_squares_step(steps: &[(f64, f64)]) -> (f64, f64) {
    // positions at t = 0, -1, ..., -k (latest first), from the steps between them
    let mut positions = vec![(0.0, 0.0)];
    for step in steps {
        let &(u, v) = positions.last().unwrap_or(&(0.0, 0.0));
        positions.push((u - step.0, v - step.1));
    }
    let k = positions.len() as f64;
    let t_mean = -(k - 1.0) / 2.0;
    let (mut num_u, mut num_v, mut den) = (0.0, 0.0, 0.0);
    let mean = positions
        .iter()
        .fold((0.0, 0.0), |a, p| (a.0 + p.0 / k, a.1 + p.1 / k));
    for (index, p) in positions.iter().enumerate() {
        let dt = -(index as f64) - t_mean;
        num_u += dt * (p.0 - mean.0);
        num_v += dt * (p.1 - mean.1);
        den += dt * dt;
    }
    (num_u / den, num_v / den)
}

/// One-to-one matches of the components `from` (mapped by `ego`) to `to`: `(distance, index
/// in to, index in from, shift)`, nearest pairs first (ties by index: deterministic), of the
/// same class, a size within a factor of 2 (unless one is [`cut_by_edge`]) and at most
/// `max_speed` apart.
pub(crate) fn matches(
    from: &[Component],
    to: &[Component],
    ego: &Homography,
    max_speed: f64,
    grid: Grid,
) -> Vec<(f64, usize, usize, (f64, f64))> {
    let mut pairs = Vec::new();
    for (j, b) in to.iter().enumerate() {
        for (i, a) in from.iter().enumerate() {
            let size_ratio = a.cells.max(b.cells) as f64 / a.cells.min(b.cells) as f64;
            let cut = cut_by_edge(a, grid) || cut_by_edge(b, grid);
            if a.class != b.class || (size_ratio > 2.0 && !cut) {
                continue;
            }
            let Some(seen) = apply(ego, a.centroid.0, a.centroid.1) else {
                continue;
            };
            let shift = (b.centroid.0 - seen.0, b.centroid.1 - seen.1);
            let squared = shift.0 * shift.0 + shift.1 * shift.1; // no libm call per pair
            if squared <= max_speed * max_speed {
                pairs.push((squared.sqrt(), j, i, shift));
            }
        }
    }
    pairs.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
    let (mut used_to, mut used_from) = (vec![false; to.len()], vec![false; from.len()]);
    pairs.retain(|&(_, j, i, _)| {
        let free = !used_to[j] && !used_from[i];
        if free {
            used_to[j] = true;
            used_from[i] = true;
        }
        free
    });
    pairs
}

/// The yaw of `b` relative to `a` once the ego's turn is taken out, from the long axes of
/// both (0 when either is too round to have one), wrapped to the nearer end of the axis and
/// clamped to `max_turn`.
pub(crate) fn turn_between(a: &Component, b: &Component, ego_turn: f64, max_turn: f64) -> f64 {
    let ((angle_a, long_a), (angle_b, long_b)) = (a.axis(), b.axis());
    if long_a < 2.0 || long_b < 2.0 {
        return 0.0;
    }
    let pi = std::f64::consts::PI;
    let mut turn = angle_b - angle_a - ego_turn;
    turn -= pi * (turn / pi).round(); // an axis has no head: angles are equal modulo pi
    turn.max(-max_turn).min(max_turn) // no panic for a bad bound, unlike clamp
}

/// Whether the component touches the border of the grid: part of the object may lie outside,
/// and its centroid moves with the part in view rather than with the object.
pub(crate) fn cut_by_edge(c: &Component, grid: Grid) -> bool {
    let (u0, u1, v0, v1) = c.bounds;
    u0 == 0 || v0 == 0 || u1 + 1 >= grid.y || v1 + 1 >= grid.x
}

/// How far, in cells, the search of [`overlap_step`] reaches beyond the steps it expects.
pub(crate) const OVERLAP_MARGIN: f64 = 2.0;

/// One side of a match for [`overlap_step`]: a frame's component ids, the component's index
/// and the component.
pub(crate) type Side<'a> = (&'a [u32], usize, &'a Component);

/// The step of an object from `a` (the frame before) to `b` (this frame) that best lays the
/// two on each other within the view. The centroids' step `guess` of an object cut by the
/// border moves with the part in view: from half the object's step (a car entering or
/// leaving the view) to all of it, so the integer steps searched lie within
/// [`OVERLAP_MARGIN`] of the segment from half of `guess` (outline noise) to twice `guess`. A step scores the cells
/// of either that it (and `ego`) carries onto the other's, less those it carries inside the
/// view but off the other object (cells carried out of view say nothing: the object may be
/// there). Ties go to the step nearer to `guess`; the best is refined to a fraction of a cell
/// by a parabola through its neighbours' scores along each axis. Works on a small raster of
/// this frame around both: `a`'s cells carried forward by `ego` to the nearest cell, `b`'s
/// cells, and which cells each frame sees.
pub(crate) fn overlap_step(
    a: Side,
    b: Side,
    ego: &Homography,
    grid: Grid,
    guess: (f64, f64),
) -> (f64, f64) {
    let Some(back) = ego.try_inverse() else {
        return guess;
    };
    let across = (grid.x + grid.y) as f64; // a step farther than this overlaps nothing
    if !(guess.0.abs() <= across && guess.1.abs() <= across) {
        return guess; // (NaN too)
    }
    let cells_of = |(ids, id, c): Side| -> Vec<(f64, f64)> {
        let (u0, u1, v0, v1) = c.bounds;
        (v0..=v1)
            .flat_map(|v| (u0..=u1).map(move |u| (u, v)))
            .filter(|&(u, v)| ids[v * grid.y + u] == id as u32)
            .map(|(u, v)| (u as f64, v as f64))
            .collect()
    };
    let limit = 4.0 * across; // far outside the grid: no overlap there
    let carried: Vec<(isize, isize)> = cells_of(a)
        .into_iter()
        .filter_map(|(u, v)| apply(ego, u, v))
        .filter(|p| p.0.abs() < limit && p.1.abs() < limit) // false for NaN too
        .map(|(u, v)| (u.round() as isize, v.round() as isize))
        .collect();
    let here: Vec<(isize, isize)> = cells_of(b)
        .into_iter()
        .map(|(u, v)| (u as isize, v as isize))
        .collect();
    // the steps searched: a box around the segment, less its corners far from the segment
    let axis = |g: f64| {
        let (lo, hi) = ((0.5 * g).min(2.0 * g), (0.5 * g).max(2.0 * g));
        (
            (lo - OVERLAP_MARGIN).floor() as isize,
            (hi + OVERLAP_MARGIN).ceil() as isize,
        )
    };
    let ((su0, su1), (sv0, sv1)) = (axis(guess.0), axis(guess.1));
    let (box_w, box_h) = (su1 - su0 + 1, sv1 - sv0 + 1);
    let from_segment = |du: isize, dv: isize| {
        // from half the guess to twice it: (0.5 + 1.5 t) guess, t in [0, 1]
        let (pu, pv) = (du as f64 - 0.5 * guess.0, dv as f64 - 0.5 * guess.1);
        let (su, sv) = (1.5 * guess.0, 1.5 * guess.1);
        let length = su * su + sv * sv;
        let t = if length > 0.0 {
            ((pu * su + pv * sv) / length).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (pu - t * su).hypot(pv - t * sv)
    };
    // a carried cell that no searched step brings into the grid votes nothing forward, and
    // backward only cells of the grid less a step are read: such a cell never counts
    let (y, x) = (grid.y as isize, grid.x as isize);
    let carried: Vec<(isize, isize)> = carried
        .into_iter()
        .filter(|&(u, v)| (-su1..y - su0).contains(&u) && (-sv1..x - sv0).contains(&v))
        .collect();
    // the raster: every cell that a searched step can carry either set to
    let range = |cells: &[(isize, isize)], pick: fn(&(isize, isize)) -> isize| {
        let lo = cells.iter().map(pick).min();
        lo.zip(cells.iter().map(pick).max())
    };
    let (Some((au0, au1)), Some((av0, av1)), Some((bu0, bu1)), Some((bv0, bv1))) = (
        range(&carried, |p| p.0),
        range(&carried, |p| p.1),
        range(&here, |p| p.0),
        range(&here, |p| p.1),
    ) else {
        return guess;
    };
    // the cells themselves, and where every searched step carries them
    let (u_lo, u_hi) = (
        au0.min(bu0).min(au0 + su0).min(bu0 - su1),
        au1.max(bu1).max(au1 + su1).max(bu1 - su0),
    );
    let (v_lo, v_hi) = (
        av0.min(bv0).min(av0 + sv0).min(bv0 - sv1),
        av1.max(bv1).max(av1 + sv1).max(bv1 - sv0),
    );
    let (width, height) = (u_hi - u_lo + 1, v_hi - v_lo + 1);
    // per cell, the vote of a cell carried onto it: +1 on the other object, -1 elsewhere in
    // the other frame's view, 0 outside it
    let index = |(u, v): (isize, isize)| (v - v_lo) * width + u - u_lo;
    let mut onto_b = vec![0i8; (width * height) as usize];
    let mut onto_a = onto_b.clone();
    for (k, (to_b, to_a)) in onto_b.iter_mut().zip(onto_a.iter_mut()).enumerate() {
        let (u, v) = (u_lo + k as isize % width, v_lo + k as isize / width);
        if u >= 0 && v >= 0 && (u as usize) < grid.y && (v as usize) < grid.x {
            *to_b = -1;
        }
        if cell_of(&back, u as f64, v as f64, grid).is_some() {
            *to_a = -1;
        }
    }
    let (carried, here) = (
        carried.iter().map(|&p| index(p)).collect::<Vec<_>>(),
        here.iter().map(|&p| index(p)).collect::<Vec<_>>(),
    );
    for &k in &carried {
        onto_a[k as usize] = 1;
    }
    for &k in &here {
        onto_b[k as usize] = 1;
    }
    let scores: Vec<Option<i64>> = (0..box_w * box_h)
        .map(|k| {
            let (du, dv) = (su0 + k % box_w, sv0 + k / box_w);
            if from_segment(du, dv) > OVERLAP_MARGIN {
                return None;
            }
            let step = dv * width + du; // a step of the object is a constant step of index
            let forward: i64 = carried
                .iter()
                .map(|&i| i64::from(onto_b[(i + step) as usize]))
                .sum();
            let backward: i64 = here
                .iter()
                .map(|&i| i64::from(onto_a[(i - step) as usize]))
                .sum();
            Some(forward + backward)
        })
        .collect();
    let step_of = |k: isize| (su0 + k % box_w, sv0 + k / box_w);
    let near = |k: isize| {
        let (du, dv) = step_of(k);
        (du as f64 - guess.0).hypot(dv as f64 - guess.1)
    };
    let Some(best) = (0..box_w * box_h)
        .filter(|&k| scores[k as usize].is_some())
        .max_by(|&x, &y| {
            scores[x as usize]
                .cmp(&scores[y as usize])
                .then(near(y).total_cmp(&near(x)))
        })
    else {
        return guess;
    };
    let (bu, bv) = step_of(best);
    let at = |du: isize, dv: isize| {
        let (u, v) = (bu + du - su0, bv + dv - sv0);
        let inside = (0..box_w).contains(&u) && (0..box_h).contains(&v);
        inside
            .then(|| scores[(v * box_w + u) as usize])
            .flatten()
            .map(|s| s as f64)
    };
    let peak = |minus: Option<f64>, centre: f64, plus: Option<f64>| match (minus, plus) {
        (Some(m), Some(p)) if m - 2.0 * centre + p < 0.0 => {
            (0.5 * (m - p) / (m - 2.0 * centre + p)).clamp(-0.5, 0.5)
        }
        _ => 0.0,
    };
    let centre = at(0, 0).unwrap_or(0.0);
    (
        bu as f64 + peak(at(-1, 0), centre, at(1, 0)),
        bv as f64 + peak(at(0, -1), centre, at(0, 1)),
    )
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::components::{components, NONE};

    /// Ids and components of a 20 x 30 map holding one car (class 4) over the columns
    /// `u0..=u1` of the rows 8 to 11.
    fn car(u0: usize, u1: usize) -> (Vec<u32>, Vec<Component>) {
        let mut map = vec![NONE; 20 * 30];
        for v in 8..=11 {
            for u in u0..=u1 {
                map[v * 30 + u] = 4;
            }
        }
        components(&map, 20, 30)
    }

    /// The [`overlap_step`] of the car over the columns `before` to the car over `now`, on
    /// a 20 x 30 grid with no ego motion.
    fn step_of(before: (usize, usize), now: (usize, usize), guess: (f64, f64)) -> (f64, f64) {
        let grid = Grid::new("map", 20, 30, 4).unwrap();
        let ((ids_a, a), (ids_b, b)) = (car(before.0, before.1), car(now.0, now.1));
        let (a, b) = ((ids_a.as_slice(), 0, &a[0]), (ids_b.as_slice(), 0, &b[0]));
        overlap_step(a, b, &Homography::identity(), grid, guess)
    }

    #[test]
    fn an_object_entering_the_grid_steps_by_what_is_in_view_not_its_centroid() {
        // a car 12 cells long, 3 cells a frame into view over the left border: 5 then 8 of
        // its columns in view; their centroid moves 1.5 cells
        let step = step_of((0, 4), (0, 7), (1.5, 0.0));
        assert!((step.0 - 3.0).abs() < 0.3 && step.1 == 0.0, "{step:?}");
        // a bus at 14 cells a frame: 7 then 21 columns in view, the centroid 7 cells on
        let step = step_of((0, 6), (0, 20), (7.0, 0.0));
        assert!((step.0 - 14.0).abs() < 0.3 && step.1 == 0.0, "{step:?}");
        // a step the object's cells agree with everywhere in view stays (a car in the middle)
        assert_eq!(step_of((10, 15), (13, 18), (3.0, 0.0)), (3.0, 0.0));
    }

    #[test]
    fn the_search_reads_inside_its_raster_for_any_objects_guess_and_ego_motion() {
        // the raster must hold both outlines and every searched step of them, whatever the
        // guess (a step of the engine once read outside it: a panic in the forecast)
        let grid = Grid::new("map", 20, 30, 4).unwrap();
        let mut seed = 7u64;
        let mut next = |n: u64| {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            ((seed >> 33) % n) as usize
        };
        for _ in 0..2000 {
            let (u0, v0) = (next(30), next(20));
            let (u1, v1) = ((u0 + next(12)).min(29), (v0 + next(6)).min(19));
            let mut map = vec![NONE; 20 * 30];
            for v in v0..=v1 {
                for u in u0..=u1 {
                    map[v * 30 + u] = 4;
                }
            }
            let (ids_a, a) = components(&map, 20, 30);
            let (w0, x0) = (next(30), next(20));
            let mut map = vec![NONE; 20 * 30];
            for v in x0..=(x0 + next(6)).min(19) {
                for u in w0..=(w0 + next(12)).min(29) {
                    map[v * 30 + u] = 4;
                }
            }
            let (ids_b, b) = components(&map, 20, 30);
            let angle = (next(200) as f64 - 100.0) / 500.0;
            let (s, c) = angle.sin_cos();
            let shift = (next(40) as f64 - 20.0, next(40) as f64 - 20.0);
            let ego = Homography::new(c, -s, shift.0, s, c, shift.1, 0.0, 0.0, 1.0);
            let guess = (next(60) as f64 / 2.0 - 15.0, next(60) as f64 / 2.0 - 15.0);
            let step = overlap_step((&ids_a, 0, &a[0]), (&ids_b, 0, &b[0]), &ego, grid, guess);
            assert!(step.0.is_finite() && step.1.is_finite());
        }
    }

    #[test]
    fn an_object_cut_by_the_border_matches_whatever_its_size_in_view() {
        let grid = Grid::new("map", 20, 30, 4).unwrap();
        let id = Homography::identity();
        let ((_, a), (_, b)) = (car(0, 2), car(0, 8)); // 3 then 9 columns in view
        assert!(cut_by_edge(&a[0], grid) && cut_by_edge(&b[0], grid));
        assert_eq!(matches(&a, &b, &id, 20.0, grid).len(), 1);
        let ((_, a), (_, b)) = (car(10, 12), car(10, 18)); // in view: a 3-fold growth is another
        assert!(!cut_by_edge(&a[0], grid));
        assert!(matches(&a, &b, &id, 20.0, grid).is_empty());
    }
}

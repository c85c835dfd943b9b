//! Per-object motion for the coarse forecast: the objects of the movable classes are found
//! in the last history frames, matched after ego compensation, and each one that moves is carried
//! by its own rigid motion (translation and yaw per frame, constant) composed with the ego
//! motion; everything else moves with the ego homography as in the plain forecast. The cells
//! an object leaves take the background of the previous frame there (warped into the last
//! one), or become free where that frame saw an object too.

use crate::components::{components, is_movable, movable_map, Component};
use crate::forecast::rigid_parameters;
use crate::grid::Grid;
use crate::homography::{apply, Homography};
use crate::tracking::{cut_by_edge, least_squares_step, matches, overlap_step, turn_between, Back};
use crate::warp::{cell_of, source_cell};
use crate::FREE;

/// Limits of the per-object motion, in grid cells and radians per frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectParams {
    /// The fastest an object may move: matches farther apart are not the same object. The
    /// default, 20 cells, is 8 m per frame at 0.4 m voxels: 16 m/s (58 km/h) at 2 Hz.
    pub max_speed: f64,
    /// Below this speed an object is parked and moves with the ego: 1 cell, 0.8 m/s at 0.4 m
    /// and 2 Hz (slower, the jitter of an outline would set it adrift).
    pub min_speed: f64,
    /// The largest turn per frame (0.5 rad at 2 Hz is a sharp turn at walking pace).
    pub max_turn: f64,
    /// The tightest turn a vehicle drives, in cells: an object turns per frame at most its
    /// step over this radius (12.5 cells, 5 m at 0.4 m: a car at full lock), so that the
    /// outline noise of a slow or parked object does not spin it.
    pub min_turn_radius: f64,
}

impl Default for ObjectParams {
    fn default() -> Self {
        Self {
            max_speed: 20.0,
            min_speed: 1.0,
            max_turn: 0.5,
            min_turn_radius: 12.5,
        }
    }
}

/// One moving object of the last frame: its component and its motion per frame, expressed
/// in the last frame's pixels (a rotation by `turn` about the centroid, then `shift`).
#[derive(Debug, Clone, PartialEq)]
pub struct Mover {
    pub id: u32,
    pub component: Component,
    pub shift: (f64, f64),
    pub turn: f64,
}

/// The movers of the last of `frames` (oldest first, at least two), given the ego homography
/// `ego` from each frame to the next (the last pair's, taken as constant over the history).
/// Components are matched frame to frame, greedily by distance after the ego motion, within
/// the same class, a size within a factor of 2 (any size for an object cut by the grid's
/// border, whose visible part grows or shrinks), and `max_speed`; a cut object's step is the
/// best overlap of its cells rather than its centroid's ([`crate::tracking`]). An object's
/// motion is the
/// least-squares line through its centroids along the chain of matches (seen in the last
/// frame's pixels), as far back as every step stays within 2 cells (or half the last step)
/// of the last one: the outline of a car changes with the viewpoint and the noise, and one
/// step's centroid shift would carry that error into every forecast step. Returns the
/// component ids of the last frame's cells beside the movers.
pub fn movers(
    frames: &[&[u8]],
    grid: Grid,
    ego: &Homography,
    params: &ObjectParams,
) -> (Vec<u32>, Vec<Mover>) {
    let n = frames.len();
    let mut labelled: Vec<(Vec<u32>, Vec<Component>)> = frames
        .iter()
        .map(|f| components(&movable_map(f, grid), grid.x, grid.y))
        .collect();
    if n < 2 {
        return (
            labelled.pop().map(|(ids, _)| ids).unwrap_or_default(),
            Vec::new(),
        );
    }
    // back[m - 1][j]: the component of frame m - 1 matched to component j of frame m, and
    // the step between them
    let back: Vec<Vec<Option<Back>>> = (1..n)
        .map(|m| {
            let ((ids_a, from), (ids_b, to)) = (&labelled[m - 1], &labelled[m]);
            let mut by_to = vec![None; to.len()];
            for (_, j, i, step) in matches(from, to, ego, params.max_speed, grid) {
                let (a, b) = (
                    (ids_a.as_slice(), i, &from[i]),
                    (ids_b.as_slice(), j, &to[j]),
                );
                let cut = cut_by_edge(a.2, grid) || cut_by_edge(b.2, grid);
                by_to[j] = Some((
                    i,
                    if cut {
                        overlap_step(a, b, ego, grid, step)
                    } else {
                        step
                    },
                ));
            }
            by_to
        })
        .collect();
    let ego_turn = rigid_parameters(ego, grid)[0];
    let (s, c) = ego_turn.sin_cos();
    let mut out = Vec::new();
    for (j, component) in labelled[n - 1].1.iter().enumerate() {
        let Some((_, last_step)) = back[n - 2][j] else {
            continue;
        };
        // steps back in time, each turned into the last frame's pixels
        let (mut steps, mut turns) = (vec![last_step], Vec::new());
        let (mut m, mut at) = (n - 1, j);
        while let Some((i, step)) = back[m - 1][at] {
            let (prev, this) = (&labelled[m - 1].1[i], &labelled[m].1[at]);
            turns.push(turn_between(prev, this, ego_turn, params.max_turn));
            if m < n - 1 {
                let mut turned = step;
                for _ in m..n - 1 {
                    turned = (c * turned.0 - s * turned.1, s * turned.0 + c * turned.1);
                }
                let gap = (turned.0 - last_step.0).hypot(turned.1 - last_step.1);
                if gap > 2.0_f64.max(0.5 * last_step.0.hypot(last_step.1)) {
                    turns.pop();
                    break;
                }
                steps.push(turned);
            }
            if m == 1 {
                break;
            }
            (m, at) = (m - 1, i);
        }
        let shift = least_squares_step(&steps);
        let speed = shift.0.hypot(shift.1);
        if speed.is_nan() || speed < params.min_speed {
            continue; // parked (or no motion at all): the ego warp carries it
        }
        let turn = turns.iter().sum::<f64>() / turns.len().max(1) as f64;
        let most = speed / params.min_turn_radius.max(f64::MIN_POSITIVE);
        let turn = turn.max(-most).min(most); // no panic for odd parameters, unlike clamp
        out.push(Mover {
            id: j as u32,
            component: component.clone(),
            shift,
            turn,
        });
    }
    let ids = labelled.pop().map(|(ids, _)| ids).unwrap_or_default();
    (ids, out)
}

/// The object motion of `mover` over `k` frames, as a homography of the last frame's pixels.
fn object_motion(mover: &Mover, k: usize) -> Homography {
    let (cu, cv) = mover.component.centroid;
    let k = k as f64;
    let (s, c) = (mover.turn * k).sin_cos();
    let (du, dv) = (mover.shift.0 * k, mover.shift.1 * k);
    // translate the centroid to the origin, rotate, translate back and shift
    let (tu, tv) = (cu + du - c * cu + s * cv, cv + dv - s * cu - c * cv);
    Homography::new(c, -s, tu, s, c, tv, 0.0, 0.0, 1.0)
}

/// The last frame with its movers lifted out: their movable voxels take the column of `prev`
/// that the ego motion `ego` (prev to last) brings there, where that column holds no movable
/// voxel, else become free.
pub fn background(
    prev: &[u8],
    last: &[u8],
    grid: Grid,
    ego: &Homography,
    ids: &[u32],
    movers: &[Mover],
) -> Vec<u8> {
    let mut out = last.to_vec();
    if movers.is_empty() {
        return out;
    }
    let Some(ego_inv) = ego.try_inverse() else {
        return out;
    };
    let z = grid.z;
    for mover in movers {
        let (u0, u1, v0, v1) = mover.component.bounds; // only its box, not the whole grid
        for cell in (v0..=v1).flat_map(|v| (u0..=u1).map(move |u| v * grid.y + u)) {
            if ids[cell] != mover.id {
                continue;
            }
            let (u, v) = ((cell % grid.y) as f64, (cell / grid.y) as f64);
            let behind = cell_of(&ego_inv, u, v, grid).map(|c| &prev[c * z..][..z]);
            let clear = behind.filter(|b| !b.iter().any(|&l| is_movable(l)));
            let column = &mut out[cell * z..][..z];
            for (k, voxel) in column.iter_mut().enumerate() {
                if is_movable(*voxel) {
                    *voxel = clear.map_or(FREE, |b| b[k]);
                }
            }
        }
    }
    out
}

/// Pastes each mover, carried `k` frames by its own motion and then by the ego homography
/// `ego_k` (last frame to frame `k`), into `frame`: the movable voxels of its source columns
/// overwrite the target columns' voxels at those levels.
pub fn paste_movers(
    last: &[u8],
    grid: Grid,
    ids: &[u32],
    movers: &[Mover],
    ego_k: &Homography,
    k: usize,
    frame: &mut [u8],
) {
    let z = grid.z;
    for mover in movers {
        let to_target = ego_k * object_motion(mover, k);
        let Some(to_source) = to_target.try_inverse() else {
            continue;
        };
        let Some((u_lo, u_hi, v_lo, v_hi)) = target_box(mover, &to_target, grid) else {
            continue;
        };
        let h = &to_source;
        for v in v_lo..=v_hi {
            // `to_source (u, v, 1)` stepped along the row: three additions per cell
            let (uf, vf) = (u_lo as f64, v as f64);
            let mut p = [0, 1, 2].map(|r| h[(r, 0)] * uf + h[(r, 1)] * vf + h[(r, 2)]);
            let step = [h[(0, 0)], h[(1, 0)], h[(2, 0)]];
            for u in u_lo..=u_hi {
                let source = source_cell(p, grid);
                p = [p[0] + step[0], p[1] + step[1], p[2] + step[2]];
                let Some(source) = source.filter(|&c| ids[c] == mover.id) else {
                    continue;
                };
                let target = v * grid.y + u;
                let (src, dst) = (&last[source * z..][..z], &mut frame[target * z..][..z]);
                for (d, &s) in dst.iter_mut().zip(src) {
                    if is_movable(s) {
                        *d = s;
                    }
                }
            }
        }
    }
}

/// The cells of the grid that the mover can reach under `to_target`: the box around the
/// images of the corners of its cells' box (one cell of margin), or `None` when that lies
/// outside the grid.
fn target_box(
    mover: &Mover,
    to_target: &Homography,
    grid: Grid,
) -> Option<(usize, usize, usize, usize)> {
    let (u0, u1, v0, v1) = mover.component.bounds;
    let (u0, u1, v0, v1) = (
        u0 as f64 - 1.0,
        u1 as f64 + 1.0,
        v0 as f64 - 1.0,
        v1 as f64 + 1.0,
    );
    let corners = [(u0, v0), (u1, v0), (u0, v1), (u1, v1)];
    let images: Vec<(f64, f64)> = corners
        .iter()
        .filter_map(|&(u, v)| apply(to_target, u, v))
        .collect();
    if images.len() < 4 {
        return None;
    }
    let lo = |f: fn(&(f64, f64)) -> f64| images.iter().map(f).fold(f64::INFINITY, f64::min);
    let hi = |f: fn(&(f64, f64)) -> f64| images.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
    let (u_lo, u_hi) = (lo(|p| p.0).floor().max(0.0), hi(|p| p.0).ceil());
    let (v_lo, v_hi) = (lo(|p| p.1).floor().max(0.0), hi(|p| p.1).ceil());
    let (u_hi, v_hi) = (u_hi.min(grid.y as f64 - 1.0), v_hi.min(grid.x as f64 - 1.0));
    if u_lo > u_hi || v_lo > v_hi || !u_hi.is_finite() || !v_hi.is_finite() {
        return None;
    }
    Some((u_lo as usize, u_hi as usize, v_lo as usize, v_hi as usize))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn grid() -> Grid {
        Grid::new("history", 40, 48, 4).unwrap()
    }

    /// Road everywhere; cars (label 4) over the cells `(v, u)` of each box, two levels tall.
    fn scene(boxes: &[(Vec<(isize, isize)>, u8)]) -> Vec<u8> {
        let g = grid();
        let mut vol = vec![FREE; g.voxels()];
        for cell in 0..g.cells() {
            vol[cell * g.z] = 11;
        }
        for (cells, class) in boxes {
            for &(v, u) in cells {
                if v < 0 || u < 0 || v >= g.x as isize || u >= g.y as isize {
                    continue;
                }
                let at = (v as usize * g.y + u as usize) * g.z;
                vol[at + 1] = *class;
                vol[at + 2] = *class;
            }
        }
        vol
    }

    /// The cells of a `rows x cols` box at `(v0, u0)`, rotated by `angle` about its centre.
    fn rect(v0: f64, u0: f64, rows: usize, cols: usize, angle: f64) -> Vec<(isize, isize)> {
        let (s, c) = angle.sin_cos();
        let (cv, cu) = (
            v0 + (rows as f64 - 1.0) / 2.0,
            u0 + (cols as f64 - 1.0) / 2.0,
        );
        let mut out = Vec::new();
        for i in 0..rows {
            for j in 0..cols {
                let (dv, du) = (v0 + i as f64 - cv, u0 + j as f64 - cu);
                let (u, v) = (cu + c * du - s * dv, cv + s * du + c * dv);
                out.push((v.round() as isize, u.round() as isize));
            }
        }
        out.sort_unstable();
        out.dedup();
        out
    }

    /// The movers of `last` against `prev`, with an identity ego motion.
    fn movers_of(prev: &[u8], last: &[u8]) -> (Vec<u32>, Vec<Mover>) {
        let params = ObjectParams::default();
        movers(&[prev, last], grid(), &Homography::identity(), &params)
    }

    fn cars(vol: &[u8]) -> Vec<usize> {
        let g = grid();
        (0..g.cells()).filter(|&c| vol[c * g.z + 1] == 4).collect()
    }

    /// Forecast `k` frames of `last` with the movers found against `prev` (identity ego).
    fn carry(prev: &[u8], last: &[u8], k: usize) -> Vec<u8> {
        let (g, id) = (grid(), Homography::identity());
        let (ids, found) = movers(&[prev, last], g, &id, &ObjectParams::default());
        let mut frame = background(prev, last, g, &id, &ids, &found);
        paste_movers(last, g, &ids, &found, &id, k, &mut frame);
        frame
    }

    #[test]
    fn a_box_moving_3_cells_keeps_moving_and_leaves_road_behind() {
        let prev = scene(&[(rect(10.0, 5.0, 4, 6, 0.0), 4)]);
        let last = scene(&[(rect(10.0, 8.0, 4, 6, 0.0), 4)]);
        let (ids, found) = movers_of(&prev, &last);
        assert_eq!(found.len(), 1);
        assert!((found[0].shift.0 - 3.0).abs() < 1e-9 && found[0].shift.1.abs() < 1e-9);
        assert_eq!(found[0].turn, 0.0);
        assert_eq!(ids.iter().filter(|&&i| i == found[0].id).count(), 24);
        for k in 1..=3 {
            let expected = scene(&[(rect(10.0, 8.0 + 3.0 * k as f64, 4, 6, 0.0), 4)]);
            assert_eq!(carry(&prev, &last, k), expected, "step {k}");
        }
    }

    #[test]
    fn a_turning_box_turns_on() {
        let turn = 0.2;
        let prev = scene(&[(rect(15.0, 15.0, 4, 10, 0.0), 4)]);
        let last = scene(&[(rect(15.0, 17.0, 4, 10, turn), 4)]);
        let (_, found) = movers_of(&prev, &last);
        assert_eq!(found.len(), 1);
        // (a raster of a turned box has its axis turned about as much)
        assert!((found[0].turn - turn).abs() < 0.1, "{:?}", found[0]);
        // two frames on: the box about 2 x 2 cells further and turned by about 3 x 0.2
        let expected = cars(&scene(&[(rect(15.0, 21.0, 4, 10, 3.0 * turn), 4)]));
        let got = cars(&carry(&prev, &last, 2));
        let common = got.iter().filter(|c| expected.contains(c)).count();
        assert!(
            common * 10 >= 7 * expected.len(),
            "{common} of {}",
            expected.len()
        );
    }

    #[test]
    fn two_boxes_passing_each_other_keep_their_own_motion() {
        let prev = scene(&[
            (rect(10.0, 10.0, 3, 5, 0.0), 4),
            (rect(16.0, 30.0, 3, 5, 0.0), 4),
        ]);
        let last = scene(&[
            (rect(10.0, 14.0, 3, 5, 0.0), 4),
            (rect(16.0, 26.0, 3, 5, 0.0), 4),
        ]);
        let (_, found) = movers_of(&prev, &last);
        let mut shifts: Vec<f64> = found.iter().map(|m| m.shift.0).collect();
        shifts.sort_by(f64::total_cmp);
        assert_eq!(shifts, vec![-4.0, 4.0]);
        let expected = scene(&[
            (rect(10.0, 22.0, 3, 5, 0.0), 4),
            (rect(16.0, 18.0, 3, 5, 0.0), 4),
        ]);
        assert_eq!(carry(&prev, &last, 2), expected);
    }

    #[test]
    fn parked_far_or_unmatched_objects_stay_with_the_ego() {
        let parked = scene(&[(rect(5.0, 5.0, 3, 5, 0.0), 4)]);
        let (id, params) = (Homography::identity(), ObjectParams::default());
        let (ids, found) = movers(&[&parked], grid(), &id, &params); // one frame: no motion
        assert!(found.is_empty() && ids.iter().filter(|&&i| i == 0).count() == 15);
        let (_, found) = movers_of(&parked, &parked);
        assert!(found.is_empty());
        // a jump of 30 cells is no car at 2 Hz; a box of another class is another object
        let far = scene(&[(rect(5.0, 35.0, 3, 5, 0.0), 4)]);
        let other = scene(&[(rect(5.0, 7.0, 3, 5, 0.0), 10)]);
        for last in [far, other] {
            let (_, found) = movers_of(&parked, &last);
            assert!(found.is_empty());
        }
    }

    #[test]
    fn a_third_frame_averages_a_jittery_step() {
        // 4 then 2 cells: the mean step, 3, where the last step alone says 2
        let older = scene(&[(rect(10.0, 4.0, 4, 6, 0.0), 4)]);
        let prev = scene(&[(rect(10.0, 8.0, 4, 6, 0.0), 4)]);
        let last = scene(&[(rect(10.0, 10.0, 4, 6, 0.0), 4)]);
        let (id, params) = (Homography::identity(), ObjectParams::default());
        let (_, found) = movers(&[&older, &prev, &last], grid(), &id, &params);
        assert!((found[0].shift.0 - 3.0).abs() < 1e-9, "{:?}", found[0]);
        // an older position that does not fit the motion (8 cells the other way) is ignored
        let older = scene(&[(rect(10.0, 16.0, 4, 6, 0.0), 4)]);
        let (_, found) = movers(&[&older, &prev, &last], grid(), &id, &params);
        assert!((found[0].shift.0 - 2.0).abs() < 1e-9, "{:?}", found[0]);
    }

    #[test]
    fn an_object_entering_the_grid_gets_the_speed_of_its_front() {
        // a car 12 cells long at 6 cells a frame: 3 then 9 of its columns in view
        let prev = scene(&[(rect(10.0, -9.0, 4, 12, 0.0), 4)]);
        let last = scene(&[(rect(10.0, -3.0, 4, 12, 0.0), 4)]);
        let (_, found) = movers_of(&prev, &last);
        assert_eq!(found.len(), 1);
        assert!((found[0].shift.0 - 6.0).abs() < 0.5, "{:?}", found[0]);
    }

    #[test]
    fn outline_noise_neither_spins_a_parked_car_nor_a_slow_one() {
        let prev = scene(&[(rect(10.0, 10.0, 4, 10, 0.0), 4)]);
        let turned = scene(&[(rect(10.0, 10.0, 4, 10, 0.12), 4)]);
        assert!(movers_of(&prev, &turned).1.is_empty());
        // 2 cells a frame turn at most 2 / 12.5 rad: a tighter turn than a car can drive
        let turned = scene(&[(rect(10.0, 12.0, 4, 10, 0.4), 4)]);
        let (_, found) = movers_of(&prev, &turned);
        assert_eq!(found.len(), 1);
        let most = found[0].shift.0.hypot(found[0].shift.1) / 12.5;
        assert!(
            found[0].turn > 0.0 && found[0].turn <= most + 1e-12,
            "{:?}",
            found[0]
        );
    }

    #[test]
    fn an_object_driving_off_the_grid_disappears() {
        let prev = scene(&[(rect(10.0, 40.0, 3, 5, 0.0), 4)]);
        let last = scene(&[(rect(10.0, 43.0, 3, 5, 0.0), 4)]);
        let frame = carry(&prev, &last, 3);
        assert!(cars(&frame).is_empty());
        assert_eq!(frame, scene(&[]));
    }
}

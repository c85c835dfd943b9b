//! The coarse forecast: the last history frame warped by `H^k`, k = 1..steps, batched over
//! sequences with rayon. `H` comes from the last pair (the paper), from a robust constant
//! motion over all pairs, or from known future ego motion; with [`Motion::Instances`] the
//! moving objects are carried by their own motion on top (see [`crate::instances`]).
//!
//! [`Forecast::new`] checks every argument, once; running the forecast then checks nothing
//! but the labels, in the pass over each sequence that makes its height maps.

use rayon::prelude::*;

use crate::error::{InputError, Result};
use crate::estimate::{estimate_checked, EstimateParams};
use crate::grid::{check_labels, Grid};
use crate::heightmap::{height_map_checked, height_map_unchecked};
use crate::homography::{check_finite, inverse_unscaled, Homography};
use crate::instances::{background, movers, paste_movers, ObjectParams};
use crate::warp::{warp_frame, Edge};

/// Where the motion of the forecast comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Motion {
    /// The homography between the last two frames (FSF-Net, Appendix A).
    LastPair,
    /// One rigid motion, the median of the rigid parts of every consecutive pair.
    ConstantVelocity,
    /// The last pair's homography for the scene, and for every object of a movable class
    /// that moved between the last two frames its own motion composed with it.
    Instances,
}

/// Options of [`forecast`].
#[derive(Debug, Clone, Copy)]
pub struct ForecastParams {
    pub steps: usize,
    pub motion: Motion,
    pub estimate: EstimateParams,
    /// Limits of the per-object motion of [`Motion::Instances`].
    pub objects: ObjectParams,
    /// What the columns entering the grid from outside hold.
    pub edge: Edge,
    /// Spread a batch over the current rayon pool; `false`: one sequence after the other on
    /// the calling thread (what one thread means, without handing the work to a pool thread
    /// whose caches are cold). A single sequence always runs on the calling thread.
    pub parallel: bool,
}

impl Default for ForecastParams {
    fn default() -> Self {
        Self {
            steps: 4,
            motion: Motion::LastPair,
            estimate: EstimateParams::default(),
            objects: ObjectParams::default(),
            edge: Edge::Free,
            parallel: true,
        }
    }
}

impl Motion {
    /// The motion named `name` as the Python API names it: `"last-pair"`,
    /// `"constant-velocity"` or `"instances"`.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "last-pair" => Ok(Motion::LastPair),
            "constant-velocity" => Ok(Motion::ConstantVelocity),
            "instances" => Ok(Motion::Instances),
            other => Err(InputError::new(
                "motion",
                format!(
                    "expected \"last-pair\", \"constant-velocity\" or \"instances\", got {other:?}"
                ),
            )),
        }
    }
}

/// The longest forecast accepted: 1000 steps is 500 s at 2 Hz, far past any use, and it keeps
/// the output size from overflowing or exhausting memory.
pub const MAX_STEPS: usize = 1000;

/// The shape of a history: one sequence `(T, X, Y, Z)` or a batch `(B, T, X, Y, Z)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HistoryShape {
    /// `Some(B)` for a batch, `None` for one sequence without a batch axis.
    pub batch: Option<usize>,
    /// `T`, the frames of each sequence.
    pub frames: usize,
    pub grid: Grid,
}

impl HistoryShape {
    /// One sequence of `frames` frames, without a batch axis.
    pub fn single(frames: usize, grid: Grid) -> Self {
        Self {
            batch: None,
            frames,
            grid,
        }
    }

    /// A batch of `batch` sequences of `frames` frames.
    pub fn batch(batch: usize, frames: usize, grid: Grid) -> Self {
        Self {
            batch: Some(batch),
            frames,
            grid,
        }
    }

    /// The history of labels of shape `(T, X, Y, Z)` or `(B, T, X, Y, Z)`.
    pub fn of(shape: &[usize]) -> Result<Self> {
        let (batch, [frames, x, y, z]) = match *shape {
            [t, x, y, z] => (None, [t, x, y, z]),
            [b, t, x, y, z] => (Some(b), [t, x, y, z]),
            _ => {
                return Err(InputError::new(
                    "history",
                    format!(
                        "expected a uint8 label array of shape (T, X, Y, Z) or (B, T, X, Y, Z), \
                         got shape {shape:?}"
                    ),
                ))
            }
        };
        let grid = Grid::new("history", x, y, z)?;
        Ok(Self {
            batch,
            frames,
            grid,
        })
    }

    /// The number of sequences: `B`, or 1 without a batch axis.
    pub fn sequences(&self) -> usize {
        self.batch.unwrap_or(1)
    }

    /// Voxels of `frames` frames of every sequence, `None` past `usize::MAX`.
    fn voxels(&self, frames: usize) -> Option<usize> {
        self.sequences()
            .checked_mul(frames)?
            .checked_mul(self.grid.voxels())
    }
}

/// Known future ego motion, used instead of the estimate: `steps` homographies, step k
/// mapping frame `T - 1 + k - 1` to `T - 1 + k`, one list for every sequence or one per
/// sequence of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoMotion {
    /// `Some(B)`: one list per sequence, sequence-major; `None`: one list for all.
    pub batch: Option<usize>,
    pub steps: usize,
    /// `B * steps` (or `steps`) homographies.
    pub homographies: Vec<Homography>,
}

impl EgoMotion {
    /// One list of homographies, for every sequence.
    pub fn shared(homographies: Vec<Homography>) -> Self {
        Self {
            batch: None,
            steps: homographies.len(),
            homographies,
        }
    }

    /// The homographies of a row-major float64 array of shape `(steps, 3, 3)` (for every
    /// sequence) or `(B, steps, 3, 3)` (one list per sequence).
    pub fn from_array(shape: &[usize], data: &[f64]) -> Result<Self> {
        let (batch, steps) = match *shape {
            [steps, 3, 3] => (None, steps),
            [b, steps, 3, 3] => (Some(b), steps),
            _ => {
                return Err(InputError::new(
                    "ego_motion",
                    format!(
                        "expected a float64 array of shape (steps, 3, 3) or (B, steps, 3, 3), \
                         got shape {shape:?}"
                    ),
                ))
            }
        };
        let count = batch.unwrap_or(1).checked_mul(steps);
        if count.and_then(|n| n.checked_mul(9)) != Some(data.len()) {
            return Err(InputError::new(
                "ego_motion",
                format!(
                    "expected 9 values per homography of shape {shape:?}, got {}",
                    data.len()
                ),
            ));
        }
        let homographies = data
            .chunks_exact(9)
            .map(Homography::from_row_slice)
            .collect();
        Ok(Self {
            batch,
            steps,
            homographies,
        })
    }

    /// Fails unless this motion fits a forecast of `steps` frames of `history`.
    fn check(&self, history: HistoryShape, steps: usize) -> Result<()> {
        if self.steps != steps {
            return Err(InputError::new(
                "ego_motion",
                format!("expected one motion per step ({steps}), got {}", self.steps),
            ));
        }
        if let Some(b) = self.batch {
            if history.batch != Some(b) {
                let of_history = history
                    .batch
                    .map_or("no batch".to_string(), |n| n.to_string());
                return Err(InputError::new(
                    "ego_motion",
                    format!("a batch axis must match history's B ({of_history}), got {b}"),
                ));
            }
        }
        if Some(self.homographies.len()) != self.batch.unwrap_or(1).checked_mul(steps) {
            return Err(InputError::new(
                "ego_motion",
                format!(
                    "expected {} lists of {steps} homographies, got {} homographies",
                    self.batch.unwrap_or(1),
                    self.homographies.len()
                ),
            ));
        }
        self.homographies
            .iter()
            .try_for_each(|h| check_finite("ego_motion", h))
    }

    /// The homographies of sequence `b` (checked to exist by [`EgoMotion::check`]).
    fn of_sequence(&self, b: usize) -> &[Homography] {
        match self.batch {
            None => &self.homographies,
            Some(_) => &self.homographies[b * self.steps..(b + 1) * self.steps],
        }
    }
}

/// A forecast whose arguments are checked, once, by [`Forecast::new`]: running it then reads
/// the labels, each sequence's checked in the pass that makes its height maps.
#[derive(Debug, Clone, Copy)]
pub struct Forecast<'a> {
    history: &'a [u8],
    shape: HistoryShape,
    params: ForecastParams,
    ego: Option<&'a EgoMotion>,
    len: usize,
}

impl<'a> Forecast<'a> {
    /// The forecast of `history` (labels of `shape`, C order) with `params`; `ego`, when
    /// given, replaces the estimate (one history frame is then enough, unless the objects
    /// move by their own motion). Fails unless the arguments are consistent (the labels are
    /// checked when it runs).
    pub fn new(
        history: &'a [u8],
        shape: HistoryShape,
        params: ForecastParams,
        ego: Option<&'a EgoMotion>,
    ) -> Result<Self> {
        let steps = params.steps;
        if steps == 0 || steps > MAX_STEPS {
            return Err(InputError::new(
                "steps",
                format!("expected an integer in 1..={MAX_STEPS}, got {steps}"),
            ));
        }
        let needed = if ego.is_some() && params.motion != Motion::Instances {
            1
        } else {
            2
        };
        if shape.frames < needed {
            return Err(InputError::new(
                "history",
                format!(
                    "expected at least {needed} frames (T) in (T, X, Y, Z), got {}",
                    shape.frames
                ),
            ));
        }
        if shape.voxels(shape.frames) != Some(history.len()) {
            return Err(InputError::new(
                "history",
                format!(
                    "expected B * T * X * Y * Z = {:?} voxels, got {}",
                    shape.voxels(shape.frames),
                    history.len()
                ),
            ));
        }
        let len = shape.voxels(steps).ok_or_else(|| {
            InputError::new(
                "steps",
                "the result needs more than usize::MAX elements, more memory than can be allocated",
            )
        })?;
        params.estimate.check()?;
        if let Some(ego) = ego {
            ego.check(shape, steps)?;
        }
        Ok(Self {
            history,
            shape,
            params,
            ego,
            len,
        })
    }

    /// The shape of the forecast: `(steps, X, Y, Z)`, or `(B, steps, X, Y, Z)` for a batch.
    pub fn shape(&self) -> Vec<usize> {
        let g = self.shape.grid;
        let mut shape: Vec<usize> = self.shape.batch.into_iter().collect();
        shape.extend([self.params.steps, g.x, g.y, g.z]);
        shape
    }

    /// The number of voxels of the forecast.
    pub fn output_len(&self) -> usize {
        self.len
    }

    /// Runs the forecast into a new vector.
    pub fn run(&self) -> Result<Vec<u8>> {
        let mut out = crate::error::filled_vec("history", Some(self.len), 0u8)?;
        self.run_into(&mut out)?;
        Ok(out)
    }

    /// Runs the forecast into `out` ([`Forecast::output_len`] voxels, any contents: on success
    /// every voxel is written), so that a caller can hand memory that was never zero-filled.
    pub fn run_into(&self, out: &mut [u8]) -> Result<()> {
        if out.len() != self.len {
            return Err(InputError::new(
                "out",
                format!("expected {} voxels, got {}", self.len, out.len()),
            ));
        }
        let Self {
            history,
            params,
            ego,
            ..
        } = *self;
        let (batch, frames, grid) = (self.shape.sequences(), self.shape.frames, self.shape.grid);
        let steps = params.steps;
        let v = grid.voxels();
        let seq_out = steps * v;
        // the homographies `H^k` of every step of sequence `b`, its labels checked, and the
        // last pair's (for the objects' motion; estimated even when the future ego is known)
        let motions = |b: usize, seq: &[u8]| -> Result<(Vec<Homography>, Option<Homography>)> {
            let fast = grid.z == 16 && params.motion != Motion::ConstantVelocity;
            let pair = match (ego, fast) {
                (None, true) => Some(checked_last_pair(seq, frames, grid, &params.estimate)?),
                _ => {
                    check_labels("history", seq)?;
                    match (ego, params.motion) {
                        (Some(_), Motion::Instances) | (None, _) => {
                            Some(estimate_motion(seq, frames, grid, &params))
                        }
                        (Some(_), _) => None,
                    }
                }
            };
            let per_step = match (ego, pair) {
                (Some(ego), _) => cumulative(ego.of_sequence(b)),
                (None, Some(h)) => powers(&h, steps),
                (None, None) => unreachable!("without ego motion the pair is estimated"),
            };
            let pair = pair.filter(|_| params.motion == Motion::Instances);
            Ok((per_step, pair))
        };
        let seq_in = frames * v;
        let one = |(b, (dst, seq)): (usize, (&mut [u8], &[u8]))| -> Result<()> {
            let last = &seq[(frames - 1) * v..];
            let (per_step, pair) = motions(b, seq).map_err(|e| in_sequence(e, b, batch))?;
            let inverses = per_step
                .iter()
                .map(|g| inverse_unscaled("ego_motion", g))
                .collect::<Result<Vec<_>>>()
                .map_err(|e| in_sequence(e, b, batch))?;
            debug_assert_eq!(inverses.len(), steps);
            let frames_out = dst.chunks_exact_mut(v).zip(&inverses);
            match pair {
                None => {
                    for (frame, inv) in frames_out {
                        warp_frame(last, grid, inv, params.edge, frame);
                    }
                }
                Some(pair) => {
                    let prev = &seq[(frames - 2) * v..(frames - 1) * v];
                    // the last three frames at most: two steps average a centroid's jitter;
                    // older ones, seen under the last pair's ego motion, added none (measured)
                    let history: Vec<&[u8]> =
                        seq.chunks_exact(v).skip(frames.saturating_sub(3)).collect();
                    let (ids, movers) = movers(&history, grid, &pair, &params.objects);
                    let scene = background(prev, last, grid, &pair, &ids, &movers);
                    for (k, (frame, inv)) in frames_out.enumerate() {
                        warp_frame(&scene, grid, inv, params.edge, frame);
                        paste_movers(last, grid, &ids, &movers, &per_step[k], k + 1, frame);
                    }
                }
            }
            Ok(())
        };
        if batch == 1 || !params.parallel {
            out.chunks_mut(seq_out)
                .zip(history.chunks(seq_in))
                .enumerate()
                .try_for_each(one)
        } else {
            // every sequence runs, so that the error returned is the first bad sequence's
            // whatever the scheduling
            let results: Vec<Result<()>> = out
                .par_chunks_mut(seq_out)
                .zip(history.par_chunks(seq_in))
                .enumerate()
                .map(one)
                .collect();
            results.into_iter().collect()
        }
    }
}

/// Forecasts `(steps, X, Y, Z)` (or `(B, steps, X, Y, Z)`) from a history of `shape`: checks
/// the arguments ([`Forecast::new`]) and runs it.
pub fn forecast(
    history: &[u8],
    shape: HistoryShape,
    params: &ForecastParams,
    ego: Option<&EgoMotion>,
) -> Result<Vec<u8>> {
    Forecast::new(history, shape, *params, ego)?.run()
}

/// `error` of sequence `b` of a batch of `batch`, which it names when there are several.
fn in_sequence(error: InputError, b: usize, batch: usize) -> InputError {
    if batch == 1 {
        return error;
    }
    InputError {
        message: format!("sequence {b}: {}", error.message),
        ..error
    }
}

/// The homography of the last pair of one sequence of 16 levels, each voxel read from memory
/// as few times as possible: the last two frames are checked while their height maps are
/// made (the older ones before), just before the warps read the last one again.
fn checked_last_pair(
    seq: &[u8],
    frames: usize,
    grid: Grid,
    params: &EstimateParams,
) -> Result<Homography> {
    let v = grid.voxels();
    check_labels("history", &seq[..(frames - 2) * v])?;
    let maps = (
        height_map_checked(&seq[(frames - 2) * v..(frames - 1) * v], grid),
        height_map_checked(&seq[(frames - 1) * v..frames * v], grid),
    );
    let (Some(h0), Some(h1)) = maps else {
        check_labels("history", seq)?;
        return Err(InputError::new("history", "expected labels 0..=17"));
    };
    Ok(estimate_checked(&h0, &h1, grid.x, grid.y, params).0)
}

/// The per-step homography of one sequence `(T, X, Y, Z)` of checked arguments and labels.
fn estimate_motion(seq: &[u8], frames: usize, grid: Grid, params: &ForecastParams) -> Homography {
    let frame = |t: usize| &seq[t * grid.voxels()..(t + 1) * grid.voxels()];
    let estimate = |t: usize| -> (Homography, f64) {
        let h0 = height_map_unchecked(frame(t), grid);
        let h1 = height_map_unchecked(frame(t + 1), grid);
        estimate_checked(&h0, &h1, grid.x, grid.y, &params.estimate)
    };
    match params.motion {
        Motion::LastPair | Motion::Instances => estimate(frames - 2).0,
        Motion::ConstantVelocity => {
            let pairs: Vec<_> = (0..frames - 1).map(estimate).collect();
            let rigid: Vec<[f64; 3]> = pairs
                .iter()
                .filter(|(_, ratio)| *ratio > 0.0)
                .map(|(h, _)| rigid_parameters(h, grid))
                .collect();
            if rigid.is_empty() {
                return Homography::identity();
            }
            let median = [0, 1, 2].map(|k| median(rigid.iter().map(|p| p[k]).collect()));
            rigid_homography(median, grid)
        }
    }
}

/// `[H, H^2, ..., H^steps]`.
fn powers(h: &Homography, steps: usize) -> Vec<Homography> {
    let mut out = Vec::with_capacity(steps);
    let mut g = Homography::identity();
    for _ in 0..steps {
        g = h * g;
        g /= g[(2, 2)];
        out.push(g);
    }
    out
}

/// `[H1, H2 H1, ..., Hn ... H1]`.
fn cumulative(hs: &[Homography]) -> Vec<Homography> {
    let mut g = Homography::identity();
    hs.iter()
        .map(|h| {
            g = h * g;
            g
        })
        .collect()
}

/// Translation moving the grid centre to the origin.
fn centring(grid: Grid) -> Homography {
    let (cu, cv) = ((grid.y as f64 - 1.0) / 2.0, (grid.x as f64 - 1.0) / 2.0);
    Homography::new(1.0, 0.0, -cu, 0.0, 1.0, -cv, 0.0, 0.0, 1.0)
}

/// `(angle, du, dv)` of the rotation-translation closest to `h`, about the grid centre.
pub fn rigid_parameters(h: &Homography, grid: Grid) -> [f64; 3] {
    let c = centring(grid);
    let c_inv = c.try_inverse().unwrap_or_else(Homography::identity);
    let hc = c * h * c_inv;
    let hc = hc / hc[(2, 2)];
    let angle = (hc[(1, 0)] - hc[(0, 1)]).atan2(hc[(0, 0)] + hc[(1, 1)]);
    [angle, hc[(0, 2)], hc[(1, 2)]]
}

/// The homography of a rotation by `angle` about the grid centre followed by `(du, dv)`.
pub fn rigid_homography([angle, du, dv]: [f64; 3], grid: Grid) -> Homography {
    let c = centring(grid);
    let c_inv = c.try_inverse().unwrap_or_else(Homography::identity);
    let (s, co) = angle.sin_cos();
    let hc = Homography::new(co, -s, du, s, co, dv, 0.0, 0.0, 1.0);
    c_inv * hc * c
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::FREE;

    fn grid() -> Grid {
        Grid::new("history", 48, 40, 4).unwrap()
    }

    /// A frame with boxes shifted by `shift` cells along u (axis 1).
    fn frame(shift: usize) -> Vec<u8> {
        let g = grid();
        let mut vol = vec![FREE; g.voxels()];
        for x in 0..g.x {
            for y in 0..g.y {
                let column = &mut vol[(x * g.y + y) * g.z..][..g.z];
                column[0] = 11;
                let yy = y as isize - shift as isize;
                let boxes = [
                    (6, 5, 8, 6, 3usize),
                    (25, 14, 6, 9, 2),
                    (12, 24, 10, 5, 4),
                    (34, 4, 5, 5, 3),
                ];
                for (x0, y0, dx, dy, h) in boxes {
                    if x >= x0 && x < x0 + dx && yy >= y0 as isize && yy < (y0 + dy) as isize {
                        column[..h].fill(15);
                    }
                }
            }
        }
        vol
    }

    #[test]
    fn forecast_continues_a_constant_shift() {
        let g = grid();
        let history: Vec<u8> = [0, 1, 2, 3].iter().flat_map(|&s| frame(s)).collect();
        let params = ForecastParams {
            steps: 2,
            ..ForecastParams::default()
        };
        let out = forecast(&history, HistoryShape::single(4, g), &params, None).unwrap();
        let expected: Vec<u8> = [4, 5].iter().flat_map(|&s| frame(s)).collect();
        // compare away from the border that enters the view (columns y < 5 become free)
        let mut wrong = 0;
        for (i, (a, b)) in out.iter().zip(&expected).enumerate() {
            let y = (i / g.z) % g.y;
            if y >= 6 && a != b {
                wrong += 1;
            }
        }
        assert!(wrong == 0, "{wrong} voxels differ");
    }

    #[test]
    fn sixteen_levels_and_every_instruction_set_forecast_alike() {
        // the same scene padded with free voxels to 16 levels takes the single-sequence
        // path of 16 levels (checked height maps, column warps), vectorised
        let g = grid();
        let history: Vec<u8> = [0, 1, 2, 3].iter().flat_map(|&s| frame(s)).collect();
        let pad = |vol: &[u8]| -> Vec<u8> {
            vol.chunks_exact(g.z)
                .flat_map(|c| c.iter().copied().chain([FREE; 12]))
                .collect()
        };
        let g16 = Grid::new("history", g.x, g.y, 16).unwrap();
        let params = ForecastParams {
            steps: 3,
            ..ForecastParams::default()
        };
        let expected = pad(&forecast(&history, HistoryShape::single(4, g), &params, None).unwrap());
        let padded = pad(&history);
        let runs = crate::simd::tests::every_level(|| {
            forecast(&padded, HistoryShape::single(4, g16), &params, None)
        });
        for (level, out) in runs {
            assert!(out.unwrap() == expected, "{level}");
        }
    }

    #[test]
    fn constant_velocity_agrees_on_a_clean_sequence() {
        let g = grid();
        let history: Vec<u8> = [0, 1, 2, 3].iter().flat_map(|&s| frame(s)).collect();
        let cv = ForecastParams {
            motion: Motion::ConstantVelocity,
            ..ForecastParams::default()
        };
        let h = estimate_motion(&history, 4, g, &cv);
        let shift = Homography::new(1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        assert!((h - shift).abs().max() < 0.05, "{h}");
    }

    #[test]
    fn ego_motion_replaces_the_estimate() {
        let g = grid();
        let history: Vec<u8> = frame(0);
        let shift = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let params = ForecastParams {
            steps: 2,
            ..ForecastParams::default()
        };
        let ego = EgoMotion::shared(vec![shift, shift]);
        let out = forecast(&history, HistoryShape::single(1, g), &params, Some(&ego)).unwrap();
        let second = &out[g.voxels()..];
        let expected = frame(4);
        for x in 0..g.x {
            for y in 4..g.y {
                let i = (x * g.y + y) * g.z;
                assert_eq!(second[i..i + g.z], expected[i..i + g.z]);
            }
        }
    }

    #[test]
    fn an_extended_edge_continues_the_border_columns() {
        let g = grid();
        let history: Vec<u8> = frame(0);
        let shift = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let ego = EgoMotion::shared(vec![shift, shift]);
        for motion in [Motion::LastPair, Motion::Instances] {
            let (params, frames) = match motion {
                Motion::Instances => (Motion::Instances, [&history[..], &history].concat()),
                _ => (Motion::LastPair, history.clone()),
            };
            let p = ForecastParams {
                steps: 2,
                motion: params,
                edge: Edge::Extend,
                ..ForecastParams::default()
            };
            let t = frames.len() / g.voxels();
            let out = forecast(&frames, HistoryShape::single(t, g), &p, Some(&ego)).unwrap();
            let second = &out[g.voxels()..];
            for x in 0..g.x {
                let border = &history[x * g.y * g.z..(x * g.y + 1) * g.z];
                for y in 0..4 {
                    let i = (x * g.y + y) * g.z;
                    assert_eq!(second[i..i + g.z], *border, "{motion:?} cell ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn rigid_parameters_round_trip() {
        let g = grid();
        let p = [0.1, 2.5, -1.0];
        let back = rigid_parameters(&rigid_homography(p, g), g);
        assert!(p.iter().zip(back).all(|(a, b)| (a - b).abs() < 1e-12));
    }

    #[test]
    fn bad_input_is_named() {
        let g = grid();
        let one = frame(0);
        let p = ForecastParams::default();
        assert_eq!(
            forecast(&one, HistoryShape::single(1, g), &p, None)
                .unwrap_err()
                .argument,
            "history"
        );
        let two: Vec<u8> = [0, 1].iter().flat_map(|&s| frame(s)).collect();
        let huge = ForecastParams {
            steps: MAX_STEPS + 1,
            ..p
        };
        assert_eq!(
            forecast(&two, HistoryShape::single(2, g), &huge, None)
                .expect_err("too many steps")
                .argument,
            "steps"
        );
        let zero = ForecastParams { steps: 0, ..p };
        assert_eq!(
            forecast(&two, HistoryShape::single(2, g), &zero, None)
                .unwrap_err()
                .argument,
            "steps"
        );
        let ego = EgoMotion::shared(vec![Homography::identity()]);
        assert_eq!(
            forecast(&two, HistoryShape::single(2, g), &p, Some(&ego))
                .unwrap_err()
                .argument,
            "ego_motion"
        );
    }

    #[test]
    fn a_bad_batch_names_its_first_bad_sequence_on_any_thread_count() {
        let g = grid();
        let good: Vec<u8> = [0, 1].iter().flat_map(|&s| frame(s)).collect();
        let mut bad = good.clone();
        bad[7] = 18;
        let batch = [&good[..], &good, &bad, &good, &bad].concat();
        for parallel in [false, true] {
            let p = ForecastParams {
                parallel,
                ..ForecastParams::default()
            };
            for _ in 0..8 {
                let error = forecast(&batch, HistoryShape::batch(5, 2, g), &p, None).unwrap_err();
                assert_eq!(error.argument, "history");
                assert!(error.message.starts_with("sequence 2: "), "{error}");
            }
        }
        let one = HistoryShape::single(2, g);
        let alone = forecast(&bad, one, &ForecastParams::default(), None).unwrap_err();
        assert!(!alone.message.contains("sequence"), "{alone}");
    }

    #[test]
    fn shapes_name_what_they_expect() {
        let g = grid();
        assert_eq!(
            HistoryShape::of(&[3, 48, 40, 4]).unwrap(),
            HistoryShape::single(3, g)
        );
        assert_eq!(
            HistoryShape::of(&[2, 3, 48, 40, 4]).unwrap(),
            HistoryShape::batch(2, 3, g)
        );
        let e = HistoryShape::of(&[48, 40, 4]).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("history: expected a uint8 label array"),
            "{e}"
        );
        assert_eq!(
            HistoryShape::of(&[2, 0, 4, 4]).unwrap_err().argument,
            "history"
        );
        let ego = EgoMotion::from_array(&[2, 1, 3, 3], &[0.0; 18]).unwrap();
        assert_eq!(
            (ego.batch, ego.steps, ego.homographies.len()),
            (Some(2), 1, 2)
        );
        for bad in [&[2, 4, 4][..], &[3, 3], &[1, 2, 1, 3, 3]] {
            let n = bad.iter().product();
            let e = EgoMotion::from_array(bad, &vec![0.0; n]).unwrap_err();
            assert_eq!(e.argument, "ego_motion");
        }
        assert!(EgoMotion::from_array(&[1, 3, 3], &[0.0; 8]).is_err());
        assert_eq!(Motion::parse("instances").unwrap(), Motion::Instances);
        assert!(Motion::parse("magic")
            .unwrap_err()
            .message
            .contains("\"instances\""));
    }

    #[test]
    fn ego_motion_must_fit_the_history() {
        let g = grid();
        let two: Vec<u8> = [0, 1].iter().flat_map(|&s| frame(s)).collect();
        let batch = [&two[..], &two].concat();
        let p = ForecastParams {
            steps: 2,
            ..ForecastParams::default()
        };
        let id = Homography::identity();
        let error = |shape, ego: &EgoMotion, history: &[u8]| {
            Forecast::new(history, shape, p, Some(ego))
                .unwrap_err()
                .to_string()
        };
        let per_sequence = |b| EgoMotion {
            batch: Some(b),
            steps: 2,
            homographies: vec![id; 2 * b],
        };
        assert_eq!(
            error(HistoryShape::single(2, g), &per_sequence(1), &two),
            "ego_motion: a batch axis must match history's B (no batch), got 1"
        );
        assert_eq!(
            error(HistoryShape::batch(2, 2, g), &per_sequence(3), &batch),
            "ego_motion: a batch axis must match history's B (2), got 3"
        );
        assert_eq!(
            error(
                HistoryShape::single(2, g),
                &EgoMotion::shared(vec![id; 3]),
                &two
            ),
            "ego_motion: expected one motion per step (2), got 3"
        );
        let nan = EgoMotion::shared(vec![id * f64::NAN; 2]);
        assert!(error(HistoryShape::single(2, g), &nan, &two).contains("finite"));
        // a list shared by a batch, or one per sequence: the same forecast here
        let shared = EgoMotion::shared(vec![id; 2]);
        let a = forecast(&batch, HistoryShape::batch(2, 2, g), &p, Some(&shared)).unwrap();
        let b = forecast(
            &batch,
            HistoryShape::batch(2, 2, g),
            &p,
            Some(&per_sequence(2)),
        );
        assert_eq!(a, b.unwrap());
        let job = Forecast::new(&batch, HistoryShape::batch(2, 2, g), p, None).unwrap();
        assert_eq!(job.shape(), vec![2, 2, g.x, g.y, g.z]);
        assert_eq!(job.output_len(), 4 * g.voxels());
        assert_eq!(job.run_into(&mut [0u8; 3]).unwrap_err().argument, "out");
    }

    #[test]
    fn options_are_checked_before_anything_runs() {
        let g = grid();
        let two: Vec<u8> = [0, 1].iter().flat_map(|&s| frame(s)).collect();
        let mut p = ForecastParams::default();
        p.estimate.ransac.threshold = -1.0;
        // even with the ego motion known, which needs no estimate
        let ego = EgoMotion::shared(vec![Homography::identity(); p.steps]);
        let e = Forecast::new(&two, HistoryShape::single(2, g), p, Some(&ego)).unwrap_err();
        assert_eq!(e.argument, "ransac_threshold");
        let e = Forecast::new(&two[1..], HistoryShape::single(2, g), p, None).unwrap_err();
        assert_eq!(e.argument, "history");
    }
}
